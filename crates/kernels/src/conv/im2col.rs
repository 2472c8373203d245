//! The training convolution: im2col (with col2im as its backward pass) and one matmul, all
//! differentiable; and the strided im2col that inference runs strided convolutions on.

use candle_core::{CpuStorage, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::cpu::{f32_slice, CResult};

/// A "same" convolution of `[N, H, W, C_in]` for training: an im2col kernel (with col2im as
/// its backward pass) and one matmul, both differentiable. Candle's CPU `conv2d` backward runs
/// a direct transposed convolution, and composing im2col from shifted views spends its time in
/// strided copies. Stride `s` keeps every `s`-th output row / column.
pub(super) fn im2col_conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
) -> CResult<Tensor> {
    let (n, h, w, ci) = x.dims4()?;
    let (co, _, k, _) = weight.dims4()?;
    let cols = x
        .contiguous()?
        .apply_op1(Im2Col {
            kernel: k,
            stride: 1,
        })?
        .reshape((n * h * w, k * k * ci))?;
    // [C_out, C_in, k, k] -> [(ky, kx, C_in), C_out], the column order of `cols`.
    let wmat = weight.permute((2, 3, 1, 0))?.reshape((k * k * ci, co))?;
    let y = cols
        .matmul(&wmat)?
        .broadcast_add(bias)?
        .reshape((n, h, w, co))?;
    if stride == 1 {
        return Ok(y);
    }
    let keep = |len: usize| -> CResult<Tensor> {
        let idx: Vec<u32> = (0..len).step_by(stride).map(|i| i as u32).collect();
        Tensor::new(idx.as_slice(), x.device())
    };
    y.index_select(&keep(h)?, 1)?.index_select(&keep(w)?, 2)
}

/// The `k x k` zero-padded neighbourhoods of every `stride`-th pixel of `[N, H, W, C]` (rows
/// and columns `0, s, 2s, ...`, those a "same" convolution of that stride centres on):
/// `[N, ceil(H / s), ceil(W / s), k*k*C]`, tap-major, channels inner. Inference only.
pub(super) fn strided_patches(x: &Tensor, kernel: usize, stride: usize) -> CResult<Tensor> {
    x.contiguous()?.apply_op1_no_bwd(&Im2Col { kernel, stride })
}

/// `[N, H, W, C]` -> `[N, H', W', k*k*C]` (`H' = ceil(H / stride)`): for each `stride`-th
/// pixel, its `k x k` zero-padded neighbourhood (tap-major, channels inner). Its backward pass
/// (col2im) is for stride 1, the only one training uses.
#[derive(Clone, Copy)]
struct Im2Col {
    kernel: usize,
    stride: usize,
}

/// The adjoint of [`Im2Col`]: sums each tap's columns back onto the pixel it was read from.
#[derive(Clone, Copy)]
struct Col2Im {
    kernel: usize,
}

impl candle_core::CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "unidwm-im2col"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
        let x = f32_slice(storage, layout, "im2col input")?;
        let (n, h, w, c) = layout.shape().dims4()?;
        let (k, s) = (self.kernel, self.stride);
        let p = (k / 2) as isize;
        let (ho, wo) = (h.div_ceil(s), w.div_ceil(s));
        let row = wo * k * k * c;
        let mut out = vec![0f32; n * ho * row];
        out.par_chunks_mut(row).enumerate().for_each(|(ny, dst)| {
            let (img, y) = (ny / ho, (ny % ho) * s);
            for dy in 0..k {
                let sy = y as isize + dy as isize - p;
                if sy < 0 || sy >= h as isize {
                    continue;
                }
                let src_row = &x[(img * h + sy as usize) * w * c..][..w * c];
                for xo in 0..wo {
                    for dx in 0..k {
                        let sx = (xo * s) as isize + dx as isize - p;
                        if sx < 0 || sx >= w as isize {
                            continue;
                        }
                        let o = (xo * k * k + dy * k + dx) * c;
                        dst[o..o + c].copy_from_slice(&src_row[sx as usize * c..][..c]);
                    }
                }
            }
        });
        Ok((
            CpuStorage::F32(out),
            Shape::from_dims(&[n, ho, wo, k * k * c]),
        ))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> CResult<Option<Tensor>> {
        if self.stride != 1 {
            candle_core::bail!("im2col: no backward pass for stride {}", self.stride);
        }
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&Col2Im {
            kernel: self.kernel,
        })?))
    }
}

impl candle_core::CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "unidwm-col2im"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
        let cols = f32_slice(storage, layout, "col2im input")?;
        let (n, h, w, kkc) = layout.shape().dims4()?;
        let k = self.kernel;
        let c = kkc / (k * k);
        let p = (k / 2) as isize;
        let mut out = vec![0f32; n * h * w * c];
        // Each output row gathers from the k input rows that read it (no write conflicts).
        out.par_chunks_mut(w * c).enumerate().for_each(|(ny, dst)| {
            let (img, sy) = (ny / h, ny % h);
            for dy in 0..k {
                let y = sy as isize - dy as isize + p;
                if y < 0 || y >= h as isize {
                    continue;
                }
                let src_row = &cols[(img * h + y as usize) * w * kkc..][..w * kkc];
                for dx in 0..k {
                    for sx in 0..w {
                        let xo = sx as isize - dx as isize + p;
                        if xo < 0 || xo >= w as isize {
                            continue;
                        }
                        let o = (xo as usize * k * k + dy * k + dx) * c;
                        for (d, s) in dst[sx * c..][..c].iter_mut().zip(&src_row[o..o + c]) {
                            *d += s;
                        }
                    }
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from_dims(&[n, h, w, c])))
    }
}
