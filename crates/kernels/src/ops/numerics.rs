//! The scalar and row primitives the f32 kernels of `ops` share: a vectorisable `exp`, sums,
//! maxima and normalisation statistics over 16 lanes, and the attention rows' softmax.

/// exp(x) for f32, branch-free so that loops over it vectorise; relative error below 2 ulp
/// over the range where the result is a normal number.
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    let x = x.clamp(-87.3, 88.3);
    let n = (x * std::f32::consts::LOG2_E).round();
    // Cody-Waite reduction: r = x - n ln2, with ln2 split in two for precision.
    let r = n.mul_add(-0.693_145_75, x);
    let r = n.mul_add(-1.428_606_8e-6, r);
    // Minimax polynomial for exp on [-ln2/2, ln2/2].
    let mut p = 1.987_569_1e-4f32;
    p = p.mul_add(r, 1.398_199_9e-3);
    p = p.mul_add(r, 8.333_452e-3);
    p = p.mul_add(r, 4.166_579_6e-2);
    p = p.mul_add(r, 1.666_666_5e-1);
    p = p.mul_add(r, 0.5);
    let p = (p * r).mul_add(r, r) + 1.0;
    // n as an integer through the float's mantissa (exact for |n| < 2^22): `n as i32`
    // saturates, which LLVM only emits lane by lane, and it kept softmax and GELU scalar.
    let n_int = (n + 12_582_912.0).to_bits() as i32 - 0x4b40_0000;
    let scale = f32::from_bits(((n_int + 127) as u32) << 23);
    p * scale
}

/// Mean and `1 / sqrt(var + eps)` of one row, the variance two-pass (centred).
#[inline(always)]
pub(super) fn row_stats(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = lane_sum(row) / n;
    // Padding the tail with the mean adds exact zeros to the lanes it falls in.
    let var_lanes = fold_lanes(row, 0.0, mean, |l, v| {
        let c = v - mean;
        c.mul_add(c, l)
    });
    let var = var_lanes.iter().sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// Folds `xs` into 16 lanes from `init`, element `i` into lane `i % 16`, with the last
/// partial chunk padded by `pad` (a value `f` leaves a lane unchanged with). The lanes stay in
/// registers: folding the tail element by element into an array kept them in memory, and the
/// vector stores and scalar reloads between them took most of a softmax row's time.
#[inline(always)]
fn fold_lanes(xs: &[f32], init: f32, pad: f32, f: impl Fn(f32, f32) -> f32) -> [f32; 16] {
    let mut lanes = [init; 16];
    let chunks = xs.chunks_exact(16);
    let mut tail = [pad; 16];
    tail[..chunks.remainder().len()].copy_from_slice(chunks.remainder());
    for chunk in chunks {
        for (l, v) in lanes.iter_mut().zip(chunk) {
            *l = f(*l, *v);
        }
    }
    for (l, v) in lanes.iter_mut().zip(&tail) {
        *l = f(*l, *v);
    }
    lanes
}

/// Sum in 16 independent lanes (vectorises, and is closer to PyTorch's pairwise-style sums
/// than a single running total).
#[inline(always)]
pub(super) fn lane_sum(xs: &[f32]) -> f32 {
    fold_lanes(xs, 0.0, 0.0, |l, v| l + v).iter().sum()
}

/// Maximum in 16 independent lanes (a single running max does not vectorise); the same value
/// as a sequential fold.
#[inline(always)]
pub(super) fn lane_max(xs: &[f32]) -> f32 {
    fold_lanes(xs, f32::NEG_INFINITY, f32::NEG_INFINITY, f32::max)
        .iter()
        .copied()
        .fold(f32::NEG_INFINITY, f32::max)
}

/// Softmax in place over the first `visible` entries of `row` (the keys a query sees), the
/// rest set to zero.
#[inline(always)]
pub(super) fn softmax_visible(row: &mut [f32], visible: usize) {
    let (kept, masked) = row.split_at_mut(visible);
    masked.iter_mut().for_each(|x| *x = 0.0);
    let max = lane_max(kept);
    kept.iter_mut().for_each(|x| *x = fast_exp(*x - max));
    let inv = 1.0 / lane_sum(kept);
    kept.iter_mut().for_each(|x| *x *= inv);
}

/// Softmax's numerators in place: `exp(x - max)` over the first `visible` entries of `row`
/// (the keys a query sees), the rest set to zero; returns `1 / sum`, the normalisation left to
/// the caller. Attention applies it to the product with v (`t x dv` values) rather than to the
/// scores (`t x s`), and sums as it exponentiates: two passes over a row where
/// [`softmax_visible`] makes four.
#[inline(always)]
pub(super) fn softmax_numerators(row: &mut [f32], visible: usize) -> f32 {
    let (kept, masked) = row.split_at_mut(visible);
    masked.iter_mut().for_each(|x| *x = 0.0);
    let max = lane_max(kept);
    // Element i into lane i % 16, as `lane_sum` adds them.
    let mut lanes = [0f32; 16];
    let mut chunks = kept.chunks_exact_mut(16);
    for chunk in &mut chunks {
        for (l, x) in lanes.iter_mut().zip(chunk.iter_mut()) {
            *x = fast_exp(*x - max);
            *l += *x;
        }
    }
    for (l, x) in lanes.iter_mut().zip(chunks.into_remainder()) {
        *x = fast_exp(*x - max);
        *l += *x;
    }
    1.0 / lanes.iter().sum::<f32>()
}
