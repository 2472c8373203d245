//! Depthwise convolution (groups == channels): each output pixel is a vectorised multiply-add
//! over all channels.

use candle_core::{CpuStorage, DType, Shape, Tensor};
use rayon::prelude::*;

use super::nchw::{nchw_to_nhwc, nhwc_to_nchw};
use crate::cpu::{fast_path, CResult, F32Inputs, F32Kernel, KernelOp};
use crate::simd::with_best_simd;

/// Depthwise convolution (groups == channels), "same" padding, on channel-last tensors.
#[derive(Debug, Clone)]
pub struct DepthwiseConv2d {
    /// `[k * k, C]`: tap-major so that each tap's weights are contiguous over channels.
    weight: Tensor,
    bias: Option<Tensor>,
    kernel: usize,
}

impl DepthwiseConv2d {
    /// From a PyTorch depthwise `Conv2d` weight `[C, 1, k, k]` (odd k, padding k / 2).
    pub fn from_torch(weight: &Tensor, bias: Option<&Tensor>) -> CResult<Self> {
        let (c, one, kh, kw) = weight.dims4()?;
        if one != 1 || kh != kw || kh % 2 == 0 {
            candle_core::bail!("depthwise conv2d: expected a [C, 1, k, k] weight with odd k");
        }
        let weight = weight.reshape((c, kh * kw))?.t()?.contiguous()?;
        Ok(Self {
            weight,
            bias: bias.cloned(),
            kernel: kh,
        })
    }

    fn channels(&self) -> usize {
        self.weight.dims()[1]
    }

    /// Candle's grouped NCHW convolution (one convolution per channel).
    pub fn forward_reference(&self, x: &Tensor) -> CResult<Tensor> {
        let (c, k) = (self.channels(), self.kernel);
        let w = self.weight.t()?.reshape((c, 1, k, k))?;
        let y = nhwc_to_nchw(x)?.conv2d(&w, k / 2, 1, 1, c)?;
        let y = match &self.bias {
            Some(b) => y.broadcast_add(&b.reshape((1, c, 1, 1))?)?,
            None => y,
        };
        nchw_to_nhwc(&y)
    }

    /// `x`: `[N, H, W, C]` -> `[N, H, W, C]`.
    pub fn forward(&self, x: &Tensor) -> CResult<Tensor> {
        let mut all = vec![x, &self.weight];
        all.extend(self.bias.as_ref());
        if !fast_path(&all) {
            return self.forward_reference(x);
        }
        let bias = match &self.bias {
            Some(b) => b.contiguous()?,
            None => Tensor::zeros(self.channels(), DType::F32, x.device())?,
        };
        x.contiguous()?.apply_op3_no_bwd(
            &self.weight,
            &bias,
            &KernelOp(DepthwiseOp {
                kernel: self.kernel,
            }),
        )
    }
}

struct DepthwiseOp {
    kernel: usize,
}

impl F32Kernel<3> for DepthwiseOp {
    const NAME: &'static str = "unidwm-depthwise-conv2d-nhwc";
    const INPUTS: [&'static str; 3] = ["depthwise input", "depthwise weight", "depthwise bias"];

    fn forward(&self, [(x, l1), (w, _), (bias, _)]: F32Inputs<3>) -> CResult<(CpuStorage, Shape)> {
        let (n, h, wd, c) = l1.shape().dims4()?;
        let k = self.kernel;
        let p = k / 2;
        let mut out = vec![0f32; n * h * wd * c];
        // One task per output row; each output pixel accumulates its k * k taps over all
        // channels (contiguous in this layout, so the inner loop is a vector FMA).
        out.par_chunks_mut(wd * c)
            .enumerate()
            .for_each(|(row_index, out_row)| {
                let (img, y) = (row_index / h, row_index % h);
                let src = &x[img * h * wd * c..(img + 1) * h * wd * c];
                with_best_simd!(for (xo, o) in out_row.chunks_exact_mut(c).enumerate() {
                    o.copy_from_slice(bias);
                    for dy in 0..k {
                        let iy = y + dy;
                        if iy < p || iy >= h + p {
                            continue;
                        }
                        let iy = iy - p;
                        for dx in 0..k {
                            let ix = xo + dx;
                            if ix < p || ix >= wd + p {
                                continue;
                            }
                            let ix = ix - p;
                            let inp = &src[(iy * wd + ix) * c..(iy * wd + ix + 1) * c];
                            let tap = &w[(dy * k + dx) * c..(dy * k + dx + 1) * c];
                            for ((o, i), t) in o.iter_mut().zip(inp).zip(tap) {
                                *o = i.mul_add(*t, *o);
                            }
                        }
                    }
                })
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}
