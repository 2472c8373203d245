//! Fast CPU kernels for the operations where Candle's generic CPU path is slow: fused
//! linear + bias, GELU / SiLU, LayerNorm and scaled-dot-product attention.
//!
//! Each public function takes the fast path for contiguous f32 tensors on the CPU that do not
//! need gradients, and otherwise composes ordinary Candle operations (GPU, other dtypes,
//! training), which also serve as the reference the fast paths are tested against.

use candle_core::{CpuStorage, DType, Layout, Tensor};

mod attention;
mod elementwise;
mod expand;
pub mod fused;
mod linear;
mod norm;
mod sana_attention;
#[cfg(test)]
mod tests;

pub use attention::{attention, packed_self_attention, rope_suffix};
pub use elementwise::{add, glu_silu, Unary};
pub use expand::expand;
pub use linear::{gemm_parallelism, linear, linear_cached, linear_residual, linear_residual_cached};
pub use norm::{channel_affine, layer_norm, rms_norm};
pub use sana_attention::{sana_attention, sana_attention_reference};

/// A raw output pointer handed to parallel tasks, each of which writes a disjoint part of one
/// live buffer.
#[derive(Clone, Copy)]
pub(crate) struct SendPtr(pub(crate) *mut f32);
// SAFETY: only used for tasks that write disjoint index sets of one live buffer.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    /// A method call, so that closures capture the whole (Send) wrapper, not its field.
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}

type CResult<T> = candle_core::Result<T>;

/// Whether the fast CPU kernels apply: every tensor on the CPU, f32, and not tracked for
/// gradients (the kernels have no backward pass).
pub(crate) fn fast_path(tensors: &[&Tensor]) -> bool {
    tensors
        .iter()
        .all(|t| t.device().is_cpu() && t.dtype() == DType::F32 && !t.track_op())
}

/// The f32 elements of a contiguous CPU storage, or an error naming `what`.
pub(crate) fn f32_slice<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    what: &str,
) -> CResult<&'a [f32]> {
    let data = storage.as_slice::<f32>()?;
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("{what} must be contiguous"),
    }
}

/// Runs `body` compiled for AVX-512 when the CPU has it (Candle's own build targets baseline
/// x86-64), so that plain loops over f32 slices vectorise 16 wide.
macro_rules! with_best_simd {
    ($body:expr) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f,avx512dq,avx512vl,avx2,fma")]
            unsafe fn avx512<R>(f: impl FnOnce() -> R) -> R {
                f()
            }
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
                f()
            }
            if std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU supports the enabled features (checked just above).
                unsafe { avx512(|| $body) }
            } else if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
            {
                // SAFETY: as above.
                unsafe { avx2(|| $body) }
            } else {
                $body
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            $body
        }
    }};
}

pub(crate) use with_best_simd;

/// Elements per parallel work item for elementwise kernels.
const CHUNK: usize = 16 * 1024;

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
fn row_stats(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = lane_sum(row) / n;
    let mut var_lanes = [0f32; 16];
    for chunk in row.chunks(16) {
        for (l, v) in var_lanes.iter_mut().zip(chunk) {
            let c = v - mean;
            *l = c.mul_add(c, *l);
        }
    }
    let var = var_lanes.iter().sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// Sum in 16 independent lanes (vectorises, and is closer to PyTorch's pairwise-style sums
/// than a single running total).
#[inline(always)]
fn lane_sum(xs: &[f32]) -> f32 {
    let mut lanes = [0f32; 16];
    for chunk in xs.chunks(16) {
        for (l, v) in lanes.iter_mut().zip(chunk) {
            *l += v;
        }
    }
    lanes.iter().sum()
}

/// Maximum in 16 independent lanes (a single running max does not vectorise); the same value
/// as a sequential fold.
#[inline(always)]
fn lane_max(xs: &[f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; 16];
    for chunk in xs.chunks(16) {
        for (l, v) in lanes.iter_mut().zip(chunk) {
            *l = l.max(*v);
        }
    }
    lanes.iter().copied().fold(f32::NEG_INFINITY, f32::max)
}

