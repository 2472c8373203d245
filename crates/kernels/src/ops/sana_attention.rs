//! Sana's multi-scale ReLU attention (DC-AE's EfficientViT blocks): the fused CPU kernel and
//! the step-by-step reference it is tested against.

use candle_core::Tensor;

use crate::bf16::StridedMatrix;
use crate::cpu::SendPtr;
use crate::precision::Compute;

type Result<T> = candle_core::Result<T>;

/// Multi-scale ReLU attention of diffusers' `SanaMultiscaleAttnProcessor2_0` on channel-last
/// `qkv` `[N, H, W, heads * 3 * d]`, where each run of `3 d` channels is one head's
/// `[q | k | v]`. Returns `[N, H, W, heads * d]`.
///
/// Linear form: `(relu(q) (relu(k)^T [v, 1])) `, divided by its last column + 1e-15.
/// Quadratic form (small maps): scores `relu(k)^T relu(q)` normalised over keys (+ 1e-15).
pub fn sana_attention(
    qkv: &Tensor,
    head_dim: usize,
    linear: bool,
    compute: Compute,
) -> Result<Tensor> {
    let (_, _, _, ctot) = qkv.dims4()?;
    if head_dim == 0 || ctot % (3 * head_dim) != 0 {
        candle_core::bail!("attention: {ctot} channels are not whole heads of 3 x {head_dim}");
    }
    let fast = qkv.device().is_cpu() && qkv.dtype() == candle_core::DType::F32 && !qkv.track_op();
    if fast {
        Ok(qkv.contiguous()?.apply_op1_no_bwd(&SanaAttentionOp {
            head_dim,
            linear,
            compute,
        })?)
    } else {
        sana_attention_reference(qkv, head_dim, linear)
    }
}

const ATTENTION_EPS: f32 = 1e-15;

/// The same computation from Candle operations, following diffusers step by step.
pub fn sana_attention_reference(qkv: &Tensor, head_dim: usize, linear: bool) -> Result<Tensor> {
    let (b, h, w, ctot) = qkv.dims4()?;
    let d = head_dim;
    let heads = ctot / (3 * d);
    let n = h * w;
    // [b, heads, 3d, n], as `reshape(batch, -1, 3 * d, H * W)` of the NCHW tensor.
    let t = qkv
        .reshape((b, n, heads, 3 * d))?
        .permute((0, 2, 3, 1))?
        .contiguous()?;
    let q = t.narrow(2, 0, d)?.relu()?;
    let k = t.narrow(2, d, d)?.relu()?;
    let v = t.narrow(2, 2 * d, d)?.contiguous()?;
    let out = if linear {
        let ones = Tensor::ones((b, heads, 1, n), v.dtype(), v.device())?;
        let v = Tensor::cat(&[&v, &ones], 2)?;
        let scores = v.matmul(&k.t()?)?;
        let hs = scores.matmul(&q)?;
        let num = hs.narrow(2, 0, d)?;
        let den = (hs.narrow(2, d, 1)? + ATTENTION_EPS as f64)?;
        num.broadcast_div(&den)?
    } else {
        let scores = k.t()?.matmul(&q)?;
        let sum = (scores.sum_keepdim(2)? + ATTENTION_EPS as f64)?;
        v.matmul(&scores.broadcast_div(&sum)?)?
    };
    // [b, heads, d, n] -> [b, h, w, heads * d]
    out.reshape((b, heads * d, n))?
        .transpose(1, 2)?
        .reshape((b, h, w, heads * d))?
        .contiguous()
}

struct SanaAttentionOp {
    head_dim: usize,
    linear: bool,
    compute: Compute,
}

impl candle_core::CustomOp1 for SanaAttentionOp {
    fn name(&self) -> &'static str {
        "unidwm-sana-attention"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let all = storage.as_slice::<f32>()?;
        let x = match layout.contiguous_offsets() {
            Some((s, e)) => &all[s..e],
            None => candle_core::bail!("attention input must be contiguous"),
        };
        let (b, h, w, ctot) = layout.shape().dims4()?;
        let d = self.head_dim;
        let heads = ctot / (3 * d);
        let n = h * w;
        let cout = heads * d;
        let mut out = vec![0f32; b * n * cout];
        let dst = SendPtr(out.as_mut_ptr());
        let linear = self.linear;
        let compute = self.compute;
        (0..b * heads).into_par_iter().for_each(|task| {
            let (bi, hi) = (task / heads, task % heads);
            let base = &x[bi * n * ctot..(bi + 1) * n * ctot];
            let head = Head::gather(base, ctot, hi * 3 * d, n, d);
            let write = |p: usize, i: usize, value: f32| {
                // SAFETY: (bi, p, hi * d + i) is written by this task only.
                unsafe { *dst.get().add((bi * n + p) * cout + hi * d + i) = value };
            };
            if linear {
                head.linear_attention(compute, write);
            } else {
                head.quadratic_attention(write);
            }
        });
        Ok((
            candle_core::CpuStorage::F32(out),
            candle_core::Shape::from_dims(&[b, h, w, cout]),
        ))
    }
}

/// One head of one image, gathered from the channel-last input: `relu(q)`, `relu(k)`
/// (`[n, d]`) and `[v, 1]` (`[n, d + 1]`, the ones column giving the normaliser).
struct Head {
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    n: usize,
    d: usize,
}

impl Head {
    /// The head whose `[q | k | v]` channels start at `col` in each of the `n` pixels of
    /// `base` (`ctot` channels per pixel).
    fn gather(base: &[f32], ctot: usize, col: usize, n: usize, d: usize) -> Self {
        // Gather this head's relu(q), relu(k) [n, d] and [v, 1] [n, d + 1].
        let mut q = vec![0f32; n * d];
        let mut k = vec![0f32; n * d];
        let mut v = vec![1f32; n * (d + 1)];
        for p in 0..n {
            let row = &base[p * ctot + col..p * ctot + col + 3 * d];
            for i in 0..d {
                q[p * d + i] = row[i].max(0.0);
                k[p * d + i] = row[d + i].max(0.0);
                v[p * (d + 1) + i] = row[2 * d + i];
            }
        }
        Self { q, k, v, n, d }
    }

    /// Linear form: `relu(q) (relu(k)^T [v, 1])`, each row divided by its last column
    /// (+ eps); `write(p, i, value)` receives output pixel `p`, channel `i`.
    fn linear_attention(&self, compute: Compute, write: impl Fn(usize, usize, f32)) {
        let Self { q, k, v, n, d } = self;
        let (n, d) = (*n, *d);
        // kv[i][j] = sum_p v[p][i] k[p][j], i in 0..=d (the last row sums k).
        let mut kv = vec![0f32; (d + 1) * d];
        let mut o = vec![0f32; n * (d + 1)];
        // SAFETY: all buffers are local, contiguous and sized as the strides imply.
        unsafe {
            crate::bf16::matmul(
                compute,
                d + 1,
                d,
                n,
                StridedMatrix::new(kv.as_mut_ptr(), 1, d as isize),
                false,
                StridedMatrix::new(v.as_ptr(), (d + 1) as isize, 1),
                StridedMatrix::new(k.as_ptr(), 1, d as isize),
                0.0,
                1.0,
                gemm::Parallelism::None,
            );
            // o[p][i] = sum_j q[p][j] kv[i][j]
            crate::bf16::matmul(
                compute,
                n,
                d + 1,
                d,
                StridedMatrix::new(o.as_mut_ptr(), 1, (d + 1) as isize),
                false,
                StridedMatrix::new(q.as_ptr(), 1, d as isize),
                StridedMatrix::new(kv.as_ptr(), d as isize, 1),
                0.0,
                1.0,
                gemm::Parallelism::None,
            );
        }
        for p in 0..n {
            let row = &o[p * (d + 1)..(p + 1) * (d + 1)];
            let den = row[d] + ATTENTION_EPS;
            for (i, value) in row[..d].iter().enumerate() {
                write(p, i, value / den);
            }
        }
    }

    /// Quadratic form (small maps): scores `relu(k)^T relu(q)` normalised over keys (+ eps),
    /// then applied to `v`; `write` as for [`Head::linear_attention`].
    fn quadratic_attention(&self, write: impl Fn(usize, usize, f32)) {
        let Self { q, k, v, n, d } = self;
        let (n, d) = (*n, *d);
        // scores[kp][qp] = k[kp] . q[qp], normalised over kp.
        let mut s = vec![0f32; n * n];
        for kp in 0..n {
            for qp in 0..n {
                let mut acc = 0f32;
                for i in 0..d {
                    acc += k[kp * d + i] * q[qp * d + i];
                }
                s[kp * n + qp] = acc;
            }
        }
        for qp in 0..n {
            let sum: f32 = (0..n).map(|kp| s[kp * n + qp]).sum::<f32>() + ATTENTION_EPS;
            for kp in 0..n {
                s[kp * n + qp] /= sum;
            }
        }
        for qp in 0..n {
            for i in 0..d {
                let mut acc = 0f32;
                for kp in 0..n {
                    acc += v[kp * (d + 1) + i] * s[kp * n + qp];
                }
                write(qp, i, acc);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::max_abs_diff;
    use candle_core::{DType, Device};

    #[test]
    fn attention_kernel_matches_reference() {
        for (h, w, linear) in [(3, 5, true), (2, 2, false), (1, 3, false)] {
            let d = 4;
            let qkv = Tensor::randn(0f32, 1.0, (2, h, w, 3 * 3 * d), &Device::Cpu).unwrap();
            let fast = sana_attention(&qkv, d, linear, Compute::F32).unwrap();
            let reference = sana_attention_reference(&qkv.to_dtype(DType::F64).unwrap(), d, linear)
                .unwrap()
                .to_dtype(DType::F32)
                .unwrap();
            let err = max_abs_diff(&fast, &reference);
            assert!(
                err < 1e-4,
                "h={h} w={w} linear={linear}: max abs error {err}"
            );
        }
    }
}
