//! 3x3 "same" convolution under bf16 by Winograd F(2, 3) down the columns and direct along
//! the rows: each pair of output rows is four GEMMs with K = 3 C_in instead of the six of
//! the kernel-row form ([`super::kernel_rows`]), 1.5x fewer multiplies.
//!
//! Why one dimension only: rounding the transformed operands to bf16 is what costs Winograd
//! its accuracy. Per transformed dimension the rounding error's variance grows by
//! (1 + 3/4 + 3/4) x 2 / 3 = 5/3 against a direct convolution's (the transformed input sums
//! two values, the middle two transformed weight rows have norm sqrt(3)/2): F(2x2, 3x3) put
//! the DC-AE decoder at 1.71x autocast's error, sqrt(5/3)^2 = 1.67x predicted, over the 1.5x
//! bar; one dimension predicts sqrt(5/3) = 1.29x.
//!
//! Down the columns rather than along the rows because in channel-last memory the three taps
//! of a kernel row are contiguous: the transformed rows are planes of padded pixels that each
//! GEMM reads in place, `3 C_in` values per output pixel starting at that pixel.

use candle_core::{CpuStorage, Shape, Tensor};
use rayon::prelude::*;

use super::kernel_rows::PANEL_ROWS;
use crate::bf16::gemm::to_bf16;
use crate::bf16::{self, PackedB};
use crate::cpu::{CResult, F32Inputs, F32Kernel, SendPtr};
use crate::packed::PackedCache;
use crate::precision::Kernel;
use crate::simd::with_best_simd;

/// The transformed positions of F(2, 3).
const POSITIONS: usize = 4;

/// `U_j = (G g)_j` down each kernel column, with G = [[1,0,0],[.5,.5,.5],[.5,-.5,.5],[0,0,1]],
/// stored `[4, 3 C_in, C_out]`: row `dx * C_in + c` of slab j is position j of
/// `w[:, c, 0..3, dx]`, so that each slab is one GEMM's rhs over three contiguous taps.
pub(super) fn row_pair_weights(weight: &Tensor) -> CResult<Tensor> {
    let (co, ci, _, _) = weight.dims4()?;
    // [dy, dx, C_in, C_out]: each kernel row's taps as one GEMM rhs.
    let w = weight.permute((2, 3, 1, 0))?.contiguous()?;
    let (g0, g1, g2) = (w.get(0)?, w.get(1)?, w.get(2)?);
    let outer = (&g0 + &g2)?;
    let u = [g0, ((&outer + &g1)? * 0.5)?, ((&outer - &g1)? * 0.5)?, g2];
    Tensor::stack(&u, 0)?.reshape((POSITIONS, 3 * ci, co))
}

/// Whether a 3x3 convolution with `ci` input channels can take this form: the GEMMs read
/// whole 32-value k blocks in place, so `3 C_in` must be a multiple of 32.
pub(super) fn fits(ci: usize) -> bool {
    ci.is_multiple_of(32)
}

pub(super) struct RowPairsOp<'a> {
    pub(super) kernel: Kernel,
    /// The four slabs `U_j` in bf16.
    pub(super) packed: &'a PackedCache,
}

/// The shapes of one convolution: the image, and its pairs of output rows. For every row
/// pair q and padded column x (`wp = W + 2`), position j holds `V_j = (B^T d)_j` over the
/// padded input rows 2q .. 2q + 3 at x, with B^T = [[1,0,-1,0],[0,1,1,0],[0,-1,1,0],
/// [0,1,0,-1]]; output pixel (2q, x) and (2q + 1, x) read the pixels x .. x + 2 of each.
#[derive(Clone, Copy)]
struct PairGrid {
    h: usize,
    wd: usize,
    ci: usize,
    co: usize,
    /// Row pairs (the last one half outside the image when H is odd).
    pairs: usize,
    wp: usize,
}

impl PairGrid {
    fn new(h: usize, wd: usize, ci: usize, co: usize) -> Self {
        let (pairs, wp) = (h.div_ceil(2), wd + 2);
        Self {
            h,
            wd,
            ci,
            co,
            pairs,
            wp,
        }
    }

    /// Output pixels of one image's row pairs, the padding columns included ("extended" rows
    /// `r = q * wp + x`; columns `x >= W` are discarded).
    fn ext_rows(&self) -> usize {
        self.pairs * self.wp
    }

    /// Extended rows per work item: a multiple of the GEMM panel's 32 rows, few enough that
    /// the block's transformed rows (bf16, 4 C_in per pixel) and its four products (f32, 4
    /// C_out per row) stay in L2 between the transform, the GEMMs and the output transform.
    fn block_rows(&self) -> usize {
        let bytes_per_row = 8 * self.ci + 16 * self.co;
        ((768 * 1024 / bytes_per_row.max(1)) / PANEL_ROWS * PANEL_ROWS).clamp(PANEL_ROWS, 512)
    }

    /// Transformed pixels a block of `rows` extended rows reads: its whole 32-row panels,
    /// and the two pixels past the last one's first tap.
    fn block_pixels(rows: usize) -> usize {
        rows.div_ceil(PANEL_ROWS) * PANEL_ROWS + 2
    }
}

impl F32Kernel<3> for RowPairsOp<'_> {
    const NAME: &'static str = "unidwm-conv3x3-row-pairs-nhwc";
    const INPUTS: [&'static str; 3] = ["conv input", "row-pair weight", "conv bias"];

    fn forward(&self, [(x, l1), (u, l2), (bias, _)]: F32Inputs<3>) -> CResult<(CpuStorage, Shape)> {
        let (n, h, wd, ci) = l1.shape().dims4()?;
        let co = bias.len();
        if l2.dims() != [POSITIONS, 3 * ci, co] || !fits(ci) {
            candle_core::bail!(
                "row-pair conv: weight {:?} for {ci} input channels",
                l2.dims()
            );
        }
        let g = PairGrid::new(h, wd, ci, co);
        let packed = self.packed_weights(u, &g);
        // Each block transforms the rows it reads itself, into a buffer that stays in L2:
        // the whole image's transformed rows (twice the input's bytes) went to memory and
        // back, a quarter of the time at 224 x 384 x 128.
        let block = g.block_rows();
        let blocks_per_img = g.ext_rows().div_ceil(block);
        let plane_len = PairGrid::block_pixels(block) * ci;
        let mut out = vec![0f32; n * h * wd * co];
        let out_ptr = SendPtr(out.as_mut_ptr());
        (0..n * blocks_per_img).into_par_iter().for_each_init(
            || {
                (
                    vec![0u16; POSITIONS * plane_len],
                    vec![0f32; POSITIONS * block * co],
                )
            },
            |(planes, m), task| {
                let (img, bi) = (task / blocks_per_img, task % blocks_per_img);
                let r0 = bi * block;
                let rows = block.min(g.ext_rows() - r0);
                let image = &x[img * h * wd * ci..(img + 1) * h * wd * ci];
                let pixels = r0..r0 + PairGrid::block_pixels(rows);
                transform_rows(&g, image, pixels, planes, plane_len);
                let m = &mut m[..POSITIONS * rows * co];
                for (j, mj) in m.chunks_exact_mut(rows * co).enumerate() {
                    // SAFETY: the block's plane j holds the `block_pixels(rows)` pixels that
                    // its whole 32-row panels read, 3 ci values from each row's pixel.
                    unsafe {
                        bf16::gemm::matmul_bf16_rows(
                            self.kernel,
                            (rows, co),
                            mj.as_mut_ptr(),
                            co as isize,
                            false,
                            planes[j * plane_len..].as_ptr(),
                            ci as isize,
                            &packed[j],
                            false,
                        );
                    }
                }
                // SAFETY: each output pixel belongs to exactly one extended row, so to one
                // block.
                unsafe { transform_output(&g, img, r0, m, bias, out_ptr) };
            },
        );
        Ok((CpuStorage::F32(out), Shape::from_dims(&[n, h, wd, co])))
    }
}

impl RowPairsOp<'_> {
    /// The four slabs packed, once, on first use.
    fn packed_weights<'p>(&'p self, u: &[f32], g: &PairGrid) -> &'p [PackedB] {
        let (k, co) = (3 * g.ci, g.co);
        self.packed.get_or_pack(|| {
            (0..POSITIONS)
                // SAFETY: slab j is the contiguous [3 ci, co] block j of `u` (its shape
                // checked in `forward`).
                .map(|j| unsafe {
                    PackedB::pack(k, co, u.as_ptr().add(j * k * co), co as isize, 1)
                })
                .collect()
        })
    }
}

/// The transformed pixels `pixels` (extended rows of one image, [`PairGrid`]) in bf16, into
/// the four planes of `planes` (`plane_len` elements apart, pixel `pixels.start` first). Each
/// value is rounded once, after the exact sum or difference of two input values; padding
/// pixels, and those past the last row pair, are zero.
fn transform_rows(
    g: &PairGrid,
    image: &[f32],
    pixels: std::ops::Range<usize>,
    planes: &mut [u16],
    plane_len: usize,
) {
    let PairGrid {
        h,
        wd,
        ci,
        pairs,
        wp,
        ..
    } = *g;
    let row_len = wd * ci;
    // Padded input row `y`: row y - 1 of the image, or none outside it.
    let padded_row = |y: usize| {
        y.checked_sub(1)
            .filter(|&r| r < h)
            .map(|r| &image[r * row_len..(r + 1) * row_len])
    };
    let mut p = pixels.start;
    while p < pixels.end {
        let (q, x0) = (p / wp, p % wp);
        let x1 = wp.min(x0 + pixels.end - p);
        let local = |x: usize| (q * wp + x - pixels.start) * ci;
        // The interior columns of this run, 1 ..= W (input columns x - 1).
        let (ia, ib) = (x0.max(1), x1.min(wd + 1));
        for j in 0..POSITIONS {
            let plane = &mut planes[j * plane_len..(j + 1) * plane_len];
            if q >= pairs || ia >= ib {
                plane[local(x0)..local(x1)].fill(0);
                continue;
            }
            plane[local(x0)..local(ia)].fill(0);
            plane[local(ib)..local(x1)].fill(0);
            let d = |i: usize| padded_row(2 * q + i).map(|row| &row[(ia - 1) * ci..(ib - 1) * ci]);
            let dst = &mut plane[local(ia)..local(ib)];
            match j {
                0 => signed_sum_rounded(dst, d(0), d(2), -1.0),
                1 => signed_sum_rounded(dst, d(1), d(2), 1.0),
                2 => signed_sum_rounded(dst, d(2), d(1), -1.0),
                _ => signed_sum_rounded(dst, d(1), d(3), -1.0),
            }
        }
        p += x1 - x0;
    }
}

/// `dst = bf16(a + sign b)`, sign = +-1 (an exact product), an absent row being zero.
fn signed_sum_rounded(dst: &mut [u16], a: Option<&[f32]>, b: Option<&[f32]>, sign: f32) {
    match (a, b) {
        (Some(a), Some(b)) => {
            with_best_simd!(for (d, (a, b)) in dst.iter_mut().zip(a.iter().zip(b)) {
                *d = to_bf16(a + sign * b);
            })
        }
        (Some(a), None) => with_best_simd!(for (d, a) in dst.iter_mut().zip(a) {
            *d = to_bf16(*a);
        }),
        (None, Some(b)) => with_best_simd!(for (d, b) in dst.iter_mut().zip(b) {
            *d = to_bf16(sign * b);
        }),
        (None, None) => dst.fill(0),
    }
}

/// Y = A^T M (+ bias) for the block's extended rows from `r0`, A^T = [[1, 1, 1, 0],
/// [0, 1, -1, -1]]: the even output row of each pair, and the odd one where it is inside the
/// image. `m` holds the four products `[4, rows, C_out]`.
///
/// # Safety
/// `out` must point at the `[N, H, W, C_out]` output, and no other thread may write the
/// pixels of this block's extended rows meanwhile.
unsafe fn transform_output(
    g: &PairGrid,
    img: usize,
    r0: usize,
    m: &[f32],
    bias: &[f32],
    out: SendPtr,
) {
    let PairGrid { h, wd, co, wp, .. } = *g;
    let rows = m.len() / (POSITIONS * co);
    let product = |j: usize, r: usize| &m[(j * rows + r) * co..(j * rows + r + 1) * co];
    for r in 0..rows {
        let (q, x) = ((r0 + r) / wp, (r0 + r) % wp);
        if x >= wd {
            continue;
        }
        let [m0, m1, m2, m3] = std::array::from_fn(|j| product(j, r));
        let pixel = |y: usize| {
            // SAFETY: (img, y, x) is inside the output, written by this block only (caller).
            unsafe {
                std::slice::from_raw_parts_mut(out.get().add(((img * h + y) * wd + x) * co), co)
            }
        };
        let even = pixel(2 * q);
        with_best_simd!(for ((o, (a, b)), (c, bias)) in even
            .iter_mut()
            .zip(m0.iter().zip(m1))
            .zip(m2.iter().zip(bias))
        {
            *o = a + b + c + bias;
        });
        if 2 * q + 1 < h {
            let odd = pixel(2 * q + 1);
            with_best_simd!(for ((o, (b, c)), (d, bias)) in odd
                .iter_mut()
                .zip(m1.iter().zip(m2))
                .zip(m3.iter().zip(bias))
            {
                *o = b - c - d + bias;
            });
        }
    }
}
