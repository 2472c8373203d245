//! k x k "same" convolution (stride 1) as k GEMMs over a padded copy of the input, one per
//! kernel row: in channel-last layout the k taps of one kernel row are contiguous in memory,
//! so each kernel row is one GEMM with K = k * C_in whose left-hand rows overlap.

use candle_core::{CpuStorage, Shape};
use rayon::prelude::*;

use crate::bf16::{self, PackedB, StridedMatrix};
use crate::cpu::{CResult, F32Inputs, F32Kernel, SendPtr};
use crate::packed::PackedCache;
use crate::precision::{Compute, Kernel};

pub(super) struct ConvSameOp<'a> {
    pub(super) kernel: usize,
    pub(super) compute: Compute,
    /// The k kernel-row slabs (`[k * C_in, C_out]`) in bf16.
    pub(super) packed: &'a PackedCache,
}

/// The shapes of one convolution: the image, the kernel, and the zero-padded input the GEMMs
/// read (`p = k / 2` on every side, `hp x wp` pixels per image, `img_len` elements apart).
#[derive(Clone, Copy)]
struct PaddedInput {
    h: usize,
    wd: usize,
    ci: usize,
    co: usize,
    k: usize,
    p: usize,
    hp: usize,
    wp: usize,
    img_len: usize,
}

impl PaddedInput {
    fn new(h: usize, wd: usize, ci: usize, co: usize, k: usize) -> Self {
        let p = k / 2;
        let (hp, wp) = (h + 2 * p, wd + 2 * p);
        // The last kernel row of the last extended output row reads k - 1 pixels past the
        // padded image.
        let img_len = (hp * wp + k - 1) * ci;
        Self {
            h,
            wd,
            ci,
            co,
            k,
            p,
            hp,
            wp,
            img_len,
        }
    }
}

/// One work item: `m` extended output rows of image `img`, from row `q0`.
#[derive(Clone, Copy)]
struct RowBlock {
    img: usize,
    q0: usize,
    m: usize,
}

impl F32Kernel<3> for ConvSameOp<'_> {
    const NAME: &'static str = "unidwm-conv2d-nhwc";
    const INPUTS: [&'static str; 3] = ["conv input", "conv weight", "conv bias"];

    fn forward(&self, [(x, l1), (w, _), (bias, _)]: F32Inputs<3>) -> CResult<(CpuStorage, Shape)> {
        let (n, h, wd, ci) = l1.shape().dims4()?;
        let co = bias.len();
        let g = PaddedInput::new(h, wd, ci, co, self.kernel);
        let packed = self.packed_weights(w, &g);
        let padded = PaddedRows::new(x, n, &g, packed.is_some());
        // The output over the padded width ("extended" rows q = y * wp + x; columns x >= W are
        // discarded), in blocks of rows small enough to stay in L2 while the k GEMMs
        // accumulate into them; one single-threaded GEMM chain per block and thread.
        let ext_rows = h * g.wp;
        let block = (128 * 1024 / co.max(1)).clamp(64, 1024);
        let blocks_per_img = ext_rows.div_ceil(block);
        let mut out = vec![0f32; n * h * wd * co];
        let out_ptr = SendPtr(out.as_mut_ptr());
        (0..n * blocks_per_img).into_par_iter().for_each_init(
            || vec![0f32; block * co],
            |acc, task| {
                let (img, bi) = (task / blocks_per_img, task % blocks_per_img);
                let q0 = bi * block;
                let rows = RowBlock {
                    img,
                    q0,
                    m: block.min(ext_rows - q0),
                };
                let acc = &mut acc[..rows.m * co];
                accumulate_kernel_rows(&g, rows, &padded, w, bias, packed, acc);
                // SAFETY: each valid (img, y, x) belongs to exactly one block.
                unsafe { store_valid_columns(&g, rows, acc, out_ptr) };
            },
        );
        Ok((CpuStorage::F32(out), Shape::from_dims(&[n, h, wd, co])))
    }
}

impl ConvSameOp<'_> {
    /// Under bf16, the kernel and the k kernel-row slabs packed (once, on first use); `None`
    /// under f32, and under int8 (which quantises linear layers only: convolutions stay f32).
    fn packed_weights(&self, w: &[f32], g: &PaddedInput) -> Option<(Kernel, &[PackedB])> {
        let PaddedInput { ci, co, k, .. } = *g;
        match self.compute {
            Compute::F32 | Compute::Int8 { .. } => None,
            Compute::Bf16(kernel) => Some((
                kernel,
                self.packed.get_or_pack(|| {
                    (0..k)
                        // SAFETY: slab dy is the contiguous [k * ci, co] block dy of `w`.
                        .map(|dy| unsafe {
                            PackedB::pack(
                                k * ci,
                                co,
                                w.as_ptr().add(dy * k * ci * co),
                                co as isize,
                                1,
                            )
                        })
                        .collect()
                }),
            )),
        }
    }
}

/// The zero-padded input the GEMMs read ([`PaddedInput`]), one buffer of `img_len` elements
/// per image.
enum PaddedRows {
    F32(Vec<f32>),
    /// Rounded to bf16 once, read in place by every kernel row's GEMM
    /// ([`bf16::gemm::matmul_bf16_rows`]): packing each kernel row's lhs instead would round
    /// every input value k * k times. Followed by `MR` rows of slack, as the kernels read
    /// whole 32-row panels.
    Bf16(Vec<u16>),
}

/// Rows of slack after the last bf16 image (a GEMM panel's height).
pub(super) const PANEL_ROWS: usize = 32;

impl PaddedRows {
    /// bf16 when the GEMMs run in bf16 and a kernel row is whole 32-value k blocks
    /// (`k * C_in` a multiple of 32), else f32.
    fn new(x: &[f32], n: usize, g: &PaddedInput, bf16: bool) -> Self {
        if bf16 && (g.k * g.ci).is_multiple_of(32) {
            PaddedRows::Bf16(pad_input(
                x,
                n,
                g,
                PANEL_ROWS * g.ci,
                bf16::gemm::round_into,
            ))
        } else {
            PaddedRows::F32(pad_input(x, n, g, 0, |s, d| d.copy_from_slice(s)))
        }
    }
}

/// `n` images of `[H, W, C_in]` written by `put` into the middle of their zero-padded buffers
/// ([`PaddedInput`]), followed by `slack` zeros.
fn pad_input<T: Copy + Default + Send>(
    x: &[f32],
    n: usize,
    g: &PaddedInput,
    slack: usize,
    put: impl Fn(&[f32], &mut [T]) + Sync,
) -> Vec<T> {
    let PaddedInput {
        h,
        wd,
        ci,
        p,
        hp,
        wp,
        img_len,
        ..
    } = *g;
    let mut padded = vec![T::default(); n * img_len + slack];
    for img in 0..n {
        let src = &x[img * h * wd * ci..(img + 1) * h * wd * ci];
        let dst = &mut padded[img * img_len..img * img_len + hp * wp * ci];
        dst.par_chunks_mut(wp * ci)
            .enumerate()
            .for_each(|(y, row)| {
                if y < p || y >= h + p {
                    return;
                }
                let s = &src[(y - p) * wd * ci..(y - p + 1) * wd * ci];
                put(s, &mut row[p * ci..(p + wd) * ci]);
            });
    }
    padded
}

/// `acc` (`[m, C_out]`) = bias + the k kernel rows' GEMMs for the block's extended rows, read
/// from the image's padded buffer.
fn accumulate_kernel_rows(
    g: &PaddedInput,
    rows: RowBlock,
    padded: &PaddedRows,
    w: &[f32],
    bias: &[f32],
    packed: Option<(Kernel, &[PackedB])>,
    acc: &mut [f32],
) {
    let PaddedInput {
        ci,
        co,
        k,
        wp,
        img_len,
        ..
    } = *g;
    let RowBlock { img, q0, m } = rows;
    acc.chunks_exact_mut(co)
        .for_each(|r| r.copy_from_slice(bias));
    for dy in 0..k {
        // The lhs rows q0..q0+m start at (q + dy * wp) * ci and span k * ci elements, all
        // within the image's padded buffer (see `img_len`); the rhs is the [k*ci, co] slab dy
        // of `w`; dst is the local [m, co] block.
        let start = img * img_len + (q0 + dy * wp) * ci;
        match (padded, packed) {
            (PaddedRows::Bf16(base), Some((kernel, packed))) => unsafe {
                // SAFETY: as above, and the rows up to the last 32-row panel's end lie within
                // the next image's buffer or the slack after the last one.
                bf16::gemm::matmul_bf16_rows(
                    kernel,
                    (m, co),
                    acc.as_mut_ptr(),
                    co as isize,
                    true,
                    base[start..].as_ptr(),
                    ci as isize,
                    &packed[dy],
                    false,
                );
            },
            (PaddedRows::F32(base), Some((kernel, packed))) => unsafe {
                bf16::gemm::matmul_packed(
                    kernel,
                    m,
                    co,
                    StridedMatrix::new(acc.as_mut_ptr(), 1, co as isize),
                    true,
                    StridedMatrix::new(base[start..].as_ptr(), 1, ci as isize),
                    &packed[dy],
                    1.0,
                    1.0,
                    false,
                );
            },
            (PaddedRows::F32(base), None) => unsafe {
                gemm::gemm(
                    m,
                    co,
                    k * ci,
                    acc.as_mut_ptr(),
                    1,
                    co as isize,
                    true,
                    base[start..].as_ptr(),
                    1,
                    ci as isize,
                    w.as_ptr().add(dy * k * ci * co),
                    1,
                    co as isize,
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
            },
            (PaddedRows::Bf16(_), None) => unreachable!("bf16 rows are made for bf16 weights"),
        }
    }
}

/// Copies the block's extended rows that are real output pixels (columns `x < W`) to `out`.
///
/// # Safety
/// `out` must point at the `[N, H, W, C_out]` output, and no other thread may write this
/// block's pixels meanwhile.
unsafe fn store_valid_columns(g: &PaddedInput, rows: RowBlock, acc: &[f32], out: SendPtr) {
    let PaddedInput { h, wd, co, wp, .. } = *g;
    let RowBlock { img, q0, .. } = rows;
    for (r, row) in acc.chunks_exact(co).enumerate() {
        let q = q0 + r;
        let (y, xx) = (q / wp, q % wp);
        if xx < wd {
            let o = ((img * h + y) * wd + xx) * co;
            // SAFETY: each valid (img, y, x) belongs to exactly one block (caller).
            unsafe { std::ptr::copy_nonoverlapping(row.as_ptr(), out.get().add(o), co) };
        }
    }
}
