//! Channel-last rearrangements (pixel shuffle / unshuffle, channel group mean and repeat) with
//! PyTorch's NCHW channel order, each its own adjoint's partner for training.

use candle_core::{CpuStorage, DType, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::cpu::{f32_slice, fast_path, CResult};

/// Channel-last rearrangements with PyTorch's NCHW channel order, for the pixel (un)shuffle
/// blocks and the channel-averaging / repeating shortcuts of DC-AE.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Rearrange {
    /// `[N, H, W, C]` -> `[N, H/f, W/f, C f^2]`, channel `c f^2 + i f + j` = pixel `(f y + i, f x + j)`.
    Unshuffle(usize),
    /// The inverse: `[N, H, W, C f^2]` -> `[N, H f, W f, C]`.
    Shuffle(usize),
    /// `[..., C]` -> `[..., C / g]`: the mean of each run of `g` consecutive channels.
    GroupMean(usize),
    /// `[..., C]` -> `[..., C r]`: every channel repeated `r` times in place.
    RepeatInterleave(usize),
}

impl Rearrange {
    fn out_dims(self, dims: &[usize]) -> CResult<Vec<usize>> {
        let mut d = dims.to_vec();
        let r = d.len();
        match self {
            Rearrange::Unshuffle(f) | Rearrange::Shuffle(f) if r != 4 || f == 0 => {
                candle_core::bail!("pixel (un)shuffle expects [N, H, W, C] and a positive factor")
            }
            Rearrange::Unshuffle(f) => {
                if !d[1].is_multiple_of(f) || !d[2].is_multiple_of(f) {
                    candle_core::bail!("pixel unshuffle: {}x{} not divisible by {f}", d[1], d[2]);
                }
                d[1] /= f;
                d[2] /= f;
                d[3] *= f * f;
            }
            Rearrange::Shuffle(f) => {
                if !d[3].is_multiple_of(f * f) {
                    candle_core::bail!(
                        "pixel shuffle: {} channels not divisible by {}",
                        d[3],
                        f * f
                    );
                }
                d[1] *= f;
                d[2] *= f;
                d[3] /= f * f;
            }
            Rearrange::GroupMean(g) => {
                if g == 0 || r == 0 || !d[r - 1].is_multiple_of(g) {
                    candle_core::bail!("group mean: channels not divisible by {g}");
                }
                d[r - 1] /= g;
            }
            Rearrange::RepeatInterleave(n) => {
                if r == 0 {
                    candle_core::bail!("repeat interleave of a scalar");
                }
                d[r - 1] *= n;
            }
        }
        Ok(d)
    }

    /// The same rearrangement from Candle operations.
    pub(super) fn reference(self, x: &Tensor) -> CResult<Tensor> {
        match self {
            Rearrange::Unshuffle(f) => {
                let (n, h, w, c) = x.dims4()?;
                x.reshape((n, h / f, f, w / f, f, c))?
                    .permute((0, 1, 3, 5, 2, 4))?
                    .contiguous()?
                    .reshape((n, h / f, w / f, c * f * f))
            }
            Rearrange::Shuffle(f) => {
                let (n, h, w, c) = x.dims4()?;
                let c = c / (f * f);
                x.reshape((n, h, w, c, f, f))?
                    .permute((0, 1, 4, 2, 5, 3))?
                    .contiguous()?
                    .reshape((n, h * f, w * f, c))
            }
            Rearrange::GroupMean(g) => {
                let mut dims = x.dims().to_vec();
                let c = dims.pop().unwrap_or(0);
                dims.extend([c / g, g]);
                x.reshape(dims)?.mean(candle_core::D::Minus1)
            }
            Rearrange::RepeatInterleave(r) => {
                let out_dims = self.out_dims(x.dims())?;
                x.unsqueeze(x.rank())?
                    .repeat(vec![1; x.rank()].into_iter().chain([r]).collect::<Vec<_>>())?
                    .reshape(out_dims)
            }
        }
    }

    pub(super) fn apply(self, x: &Tensor) -> CResult<Tensor> {
        self.out_dims(x.dims())?;
        if fast_path(&[x]) {
            x.contiguous()?.apply_op1_no_bwd(&self)
        } else if x.device().is_cpu() && x.dtype() == DType::F32 {
            // Training: the same kernel, with its adjoint as the backward pass.
            x.contiguous()?.apply_op1(self)
        } else {
            self.reference(x)
        }
    }

    /// The adjoint rearrangement: `<adjoint(g), x> = <g, self(x)>`.
    fn adjoint(self, grad: &Tensor) -> CResult<Tensor> {
        let grad = grad.contiguous()?;
        match self {
            Rearrange::Unshuffle(f) => grad.apply_op1_no_bwd(&Rearrange::Shuffle(f)),
            Rearrange::Shuffle(f) => grad.apply_op1_no_bwd(&Rearrange::Unshuffle(f)),
            Rearrange::GroupMean(g) => {
                grad.apply_op1_no_bwd(&Rearrange::RepeatInterleave(g))? / g as f64
            }
            Rearrange::RepeatInterleave(r) => {
                grad.apply_op1_no_bwd(&Rearrange::GroupMean(r))? * r as f64
            }
        }
    }
}

impl candle_core::CustomOp1 for Rearrange {
    fn name(&self) -> &'static str {
        "unidwm-channel-last-rearrange"
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> CResult<Option<Tensor>> {
        Ok(Some(self.adjoint(grad)?))
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
        let x = f32_slice(storage, layout, "rearrange input")?;
        let dims = layout.shape().dims();
        let out_dims = self.out_dims(dims)?;
        let total: usize = out_dims.iter().product();
        let mut out = vec![0f32; total];
        let c_out = *out_dims.last().unwrap_or(&1);
        match *self {
            Rearrange::Unshuffle(f) => {
                let (h, w, c) = (dims[1], dims[2], dims[3]);
                let (ho, wo) = (h / f, w / f);
                // One task per output row (image, y).
                out.par_chunks_mut(wo * c_out)
                    .enumerate()
                    .for_each(|(row, o)| {
                        let (img, y) = (row / ho, row % ho);
                        for xo in 0..wo {
                            let px = &mut o[xo * c_out..(xo + 1) * c_out];
                            for i in 0..f {
                                for j in 0..f {
                                    let src = ((img * h + f * y + i) * w + f * xo + j) * c;
                                    for (ci, v) in x[src..src + c].iter().enumerate() {
                                        px[ci * f * f + i * f + j] = *v;
                                    }
                                }
                            }
                        }
                    });
            }
            Rearrange::Shuffle(f) => {
                let (h, w, cin) = (dims[1], dims[2], dims[3]);
                let (ho, wo) = (h * f, w * f);
                out.par_chunks_mut(wo * c_out)
                    .enumerate()
                    .for_each(|(row, o)| {
                        let (img, yo) = (row / ho, row % ho);
                        let (y, i) = (yo / f, yo % f);
                        for xo in 0..wo {
                            let (xi, j) = (xo / f, xo % f);
                            let src = &x[((img * h + y) * w + xi) * cin..][..cin];
                            for (c, v) in o[xo * c_out..(xo + 1) * c_out].iter_mut().enumerate() {
                                *v = src[c * f * f + i * f + j];
                            }
                        }
                    });
            }
            Rearrange::GroupMean(g) => {
                let c_in = c_out * g;
                let rows_per_task = (16 * 1024 / c_in.max(1)).max(1);
                out.par_chunks_mut(rows_per_task * c_out)
                    .zip(x.par_chunks(rows_per_task * c_in))
                    .for_each(|(o, src)| {
                        for (v, group) in o.iter_mut().zip(src.chunks_exact(g)) {
                            *v = group.iter().sum::<f32>() / g as f32;
                        }
                    });
            }
            Rearrange::RepeatInterleave(r) => {
                let c_in = c_out / r.max(1);
                let rows_per_task = (16 * 1024 / c_out.max(1)).max(1);
                out.par_chunks_mut(rows_per_task * c_out)
                    .zip(x.par_chunks(rows_per_task * c_in))
                    .for_each(|(o, src)| {
                        for (group, v) in o.chunks_exact_mut(r).zip(src) {
                            group.iter_mut().for_each(|d| *d = *v);
                        }
                    });
            }
        }
        Ok((CpuStorage::F32(out), Shape::from_dims(&out_dims)))
    }
}

/// `F.pixel_unshuffle(x, f)` on channel-last data.
pub fn pixel_unshuffle(x: &Tensor, factor: usize) -> CResult<Tensor> {
    Rearrange::Unshuffle(factor).apply(x)
}

/// `F.pixel_shuffle(x, f)` on channel-last data.
pub fn pixel_shuffle(x: &Tensor, factor: usize) -> CResult<Tensor> {
    Rearrange::Shuffle(factor).apply(x)
}

/// `x.unflatten(channel, (-1, g)).mean(g)` on channel-last data.
pub fn channel_group_mean(x: &Tensor, group: usize) -> CResult<Tensor> {
    Rearrange::GroupMean(group).apply(x)
}

/// `x.repeat_interleave(r, dim=channel)` on channel-last data.
pub fn channel_repeat_interleave(x: &Tensor, repeats: usize) -> CResult<Tensor> {
    Rearrange::RepeatInterleave(repeats).apply(x)
}
