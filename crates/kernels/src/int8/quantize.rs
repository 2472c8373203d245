//! The two roundings of int8 compute and the packed weight layout the kernel reads.
//!
//! Activations are rounded to 7 bits (0..=127 with a zero point) and weights to 8 (-127..=127):
//! the AVX2 kernel multiplies them with `vpmaddubsw`, which sums pairs of u8 x s8 products into
//! 16 bits with saturation, and `2 * 127 * 127` is the largest pair sum that cannot saturate.
//! This is fbgemm's `reduce_range` (PyTorch's default for dynamic quantisation on x86); on the
//! parity fixtures 7-bit activations with 8-bit weights came out more accurate than the
//! reverse (8-bit activations with 7-bit weights), for the same speed.
//!
//! Weight layout: panels of [`NR`] output columns; in a panel, for each quad of k values, 64
//! bytes: columns 0..8 then 8..16, each as `w[4q..4q + 4, c]`, the operand order of
//! `vpmaddubsw` followed by `vpmaddwd` with ones (one 32-bit lane per column). k is padded to
//! whole quads and n to whole panels with zeros. Each column's sum of its int8 values is kept
//! for the zero point's correction: `sum (q - z) w = sum q w - z sum w`.

use rayon::prelude::*;

/// Output columns per weight panel (two 8-lane registers).
pub(super) const NR: usize = 16;
/// The quantised rows are padded to a multiple of this: the rows of every kernel's register
/// block divide it, so a block never reads past the padding.
pub(super) const ROW_PADDING: usize = 32;
/// The largest activation level (7 bits) and weight magnitude (8 bits).
pub(super) const ACT_MAX: f32 = 127.0;
pub(super) const WEIGHT_MAX: f32 = 127.0;
/// Largest k whose exact sums fit in i32: `k * 127 * 127 * 2 < 2^31` (the sum and the zero
/// point's correction each).
pub(super) const MAX_K: usize = (i32::MAX as usize) / (2 * 127 * 127);

/// Activations rounded to 7 bits per row.
#[derive(Debug, Clone)]
pub struct QuantizedRows {
    /// `rows.next_multiple_of(ROW_PADDING) x kq`, row-major; padding rows and columns are zero.
    pub(super) values: Vec<u8>,
    /// One scale per row (0 for a row of zeros).
    pub(super) scales: Vec<f32>,
    /// One zero point per row: the level of 0.
    pub(super) zeros: Vec<i32>,
    /// k rounded up to whole quads.
    pub(super) kq: usize,
}

/// Rounds each of `rows` rows of `x` (`rows x k`, row-major) to 128 levels spanning the row's
/// range (widened to hold 0): `scale = (max - min) / 127`, `zero = round(-min / scale)`,
/// `q = clamp(round(x / scale) + zero, 0, 127)`, ties to even.
pub fn quantize_rows(x: &[f32], rows: usize, k: usize) -> QuantizedRows {
    assert!(
        x.len() >= rows * k,
        "quantize_rows: input smaller than its shape"
    );
    let kq = k.next_multiple_of(4);
    let padded = rows.next_multiple_of(ROW_PADDING);
    let mut values = vec![0u8; padded * kq];
    let mut scales = vec![0f32; rows];
    let mut zeros = vec![0i32; rows];
    if k > 0 {
        values
            .par_chunks_mut(kq)
            .zip(scales.par_iter_mut().zip(zeros.par_iter_mut()))
            .zip(x.par_chunks(k))
            // Rows in tasks of at least 16 Ki values: one rayon task per row cost more than
            // the rounding on the small GEMMs of a world model.
            .with_min_len(((16 << 10) / k).max(1))
            .for_each(|((out, (scale, zero)), row)| {
                (*scale, *zero) = quantize_row(row, &mut out[..k]);
            });
    }
    QuantizedRows {
        values,
        scales,
        zeros,
        kq,
    }
}

/// One row's rounding (see [`quantize_rows`]); returns its scale and zero point.
fn quantize_row(row: &[f32], out: &mut [u8]) -> (f32, i32) {
    let (lo, hi) = row
        .iter()
        .fold((0f32, 0f32), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    let scale = (hi - lo) / ACT_MAX;
    if !(scale > 0.0 && scale.is_finite()) {
        out.fill(0);
        return (0.0, 0);
    }
    let inv = 1.0 / scale;
    let zero = round_small(-lo * inv).clamp(0.0, ACT_MAX);
    crate::simd::with_best_simd!(for (o, &v) in out.iter_mut().zip(row) {
        *o = (round_small(v * inv) + zero).clamp(0.0, ACT_MAX) as u8;
    });
    (scale, zero as i32)
}

/// `v` rounded to the nearest integer, ties to even, for `|v| < 2^22` (the scaled values here
/// are within 255 of zero): adding and subtracting `1.5 * 2^23` leaves no fraction bits, and
/// the default rounding mode rounds ties to even. Unlike `f32::round_ties_even`, which is a
/// call to `rintf` per value without SSE4.1 in the build's baseline (10 % of a DINOv3
/// forward), this vectorises.
#[inline(always)]
fn round_small(v: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5 * 2^23
    (v + MAGIC) - MAGIC
}

/// The activations as the int8 kernel sees them: `scale * (q - zero)` for each of `rows` rows.
pub fn dequantized_rows(x: &[f32], rows: usize, k: usize) -> Vec<f32> {
    let q = quantize_rows(x, rows, k);
    (0..rows * k)
        .map(|idx| {
            let (i, p) = (idx / k, idx % k);
            q.scales[i] * (i32::from(q.values[i * q.kq + p]) - q.zeros[i]) as f32
        })
        .collect()
}

/// A linear layer's `[n, k]` weight rounded to int8 per output channel and packed (see the
/// module docs), with each channel's scale and sum.
#[derive(Debug, Clone)]
pub struct PackedI8 {
    pub(super) panels: Vec<i8>,
    /// One scale per output column, `max |w| / 127` (0 for a column of zeros).
    pub(super) scales: Vec<f32>,
    /// One sum of int8 values per output column.
    pub(super) sums: Vec<i32>,
    pub(super) k: usize,
    pub(super) n: usize,
}

impl PackedI8 {
    /// Rounds and packs a PyTorch-layout `[n, k]` weight (row-major `w`).
    pub fn from_linear_weight(w: &[f32], n: usize, k: usize) -> Self {
        assert!(w.len() >= n * k, "weight smaller than its shape");
        let (q, scales) = quantize_columns(w, n, k);
        let sums = q
            .chunks(k.max(1))
            .map(|col| col.iter().map(|&v| i32::from(v)).sum())
            .collect();
        let quads = k.div_ceil(4);
        let mut panels = vec![0i8; n.div_ceil(NR) * quads * 4 * NR];
        panels
            .par_chunks_mut(quads * 4 * NR)
            .enumerate()
            .for_each(|(panel, dst)| {
                for c in 0..NR.min(n - panel * NR) {
                    let col = &q[(panel * NR + c) * k..][..k];
                    let lane = (c / 8) * 32 + (c % 8) * 4;
                    for (p, &v) in col.iter().enumerate() {
                        dst[(p / 4) * 4 * NR + lane + p % 4] = v;
                    }
                }
            });
        PackedI8 {
            panels,
            scales,
            sums,
            k,
            n,
        }
    }

    pub fn k(&self) -> usize {
        self.k
    }

    pub fn n(&self) -> usize {
        self.n
    }

    /// `count` panels' values from panel `panel`'s quad `quad0` on, as the kernel reads
    /// them: panel `panel + p`'s quads start [`Self::panel_stride`] values after panel
    /// `panel`'s.
    pub(super) fn panels_from(&self, panel: usize, count: usize, quad0: usize) -> &[i8] {
        let stride = self.panel_stride();
        &self.panels[panel * stride + quad0 * 4 * NR..(panel + count) * stride]
    }

    /// Values from one panel's start to the next's.
    pub(super) fn panel_stride(&self) -> usize {
        self.k.div_ceil(4) * 4 * NR
    }
}

/// Each of `n` rows of `w` (`n x k`) rounded to int8 with its own scale `max |w| / 127`.
pub(super) fn quantize_columns(w: &[f32], n: usize, k: usize) -> (Vec<i8>, Vec<f32>) {
    let mut q = vec![0i8; n * k];
    let mut scales = vec![0f32; n];
    if k > 0 {
        q.par_chunks_mut(k)
            .zip(scales.par_iter_mut())
            .zip(w.par_chunks(k))
            .for_each(|((out, scale), row)| {
                let max = row.iter().fold(0f32, |m, v| m.max(v.abs()));
                *scale = if max > 0.0 && max.is_finite() {
                    max / WEIGHT_MAX
                } else {
                    0.0
                };
                if *scale > 0.0 {
                    let s = *scale;
                    for (o, &v) in out.iter_mut().zip(row) {
                        *o = round_small(v / s).clamp(-WEIGHT_MAX, WEIGHT_MAX) as i8;
                    }
                }
            });
    }
    (q, scales)
}

/// The weight as the int8 kernel sees it: `scale * q` for each of the `n` rows of `w`.
pub fn dequantized_weight(w: &[f32], n: usize, k: usize) -> Vec<f32> {
    let (q, scales) = quantize_columns(w, n, k);
    q.iter()
        .enumerate()
        .map(|(idx, &v)| scales[idx / k.max(1)] * f32::from(v))
        .collect()
}
