//! Broadcasting with a fast backward pass, for training.
//!
//! Candle's backward pass of a broadcast (`broadcast_add`, `broadcast_mul`, a bias add) sums
//! the gradient over the broadcast dims with its generic strided reduction, which computes a
//! destination index per element by division. In a DiT training step the AdaLN shifts, scales
//! and gates, the LayerNorm affines and every linear bias go through it: a `perf` profile of
//! stage 2 spent about 30 % of the main thread there. [`expand`] broadcasts through a custom
//! op whose backward pass sums contiguous rows instead.

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::cpu::{f32_slice, CResult};

/// `x` broadcast to `shape`, as `x.broadcast_as(shape)`. When `x` is tracked for gradients on
/// the CPU in f32 and its broadcast dims are consecutive (a bias `[D]` over `[N, D]`, a
/// modulation `[B, F, 1, D]` over `[B, F, T, D]`), the result is materialised by a custom op
/// whose backward pass is one contiguous row sum; otherwise it is Candle's broadcast view.
pub fn expand(x: &Tensor, shape: &Shape) -> CResult<Tensor> {
    let view = x.broadcast_as(shape)?;
    if !x.track_op() || !x.device().is_cpu() || x.dtype() != candle_core::DType::F32 {
        return Ok(view);
    }
    match Blocks::of(x.dims(), shape.dims()) {
        Some(blocks) => x.contiguous()?.apply_op1(Expand {
            blocks,
            to: shape.clone(),
        }),
        None => Ok(view),
    }
}

/// A broadcast seen as `[outer, mid, inner]` (target) from `[outer, 1, inner]` (source).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Blocks {
    pub(super) outer: usize,
    pub(super) mid: usize,
    pub(super) inner: usize,
}

impl Blocks {
    /// The decomposition of broadcasting `from` to `to` (`from` left-padded with 1s), or `None`
    /// when nothing is broadcast or the broadcast dims are not consecutive.
    pub(super) fn of(from: &[usize], to: &[usize]) -> Option<Blocks> {
        if from.len() > to.len() {
            return None;
        }
        let mut padded = vec![1; to.len() - from.len()];
        padded.extend_from_slice(from);
        let broadcast: Vec<usize> = (0..to.len())
            .filter(|&k| padded[k] == 1 && to[k] != 1)
            .collect();
        let (&lo, &hi) = (broadcast.first()?, broadcast.last()?);
        if (lo..=hi).any(|k| padded[k] != 1) {
            return None;
        }
        Some(Blocks {
            outer: to[..lo].iter().product(),
            mid: to[lo..=hi].iter().product(),
            inner: to[hi + 1..].iter().product(),
        })
    }
}

struct Expand {
    blocks: Blocks,
    to: Shape,
}

impl CustomOp1 for Expand {
    fn name(&self) -> &'static str {
        "unidwm-expand"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
        let Blocks { outer, mid, inner } = self.blocks;
        let src = f32_slice(storage, layout, "expand input")?;
        if src.len() != outer * inner {
            candle_core::bail!("expand: {} elements, expected {}", src.len(), outer * inner);
        }
        let mut dst = vec![0f32; outer * mid * inner];
        dst.par_chunks_mut(inner.max(1))
            .enumerate()
            .for_each(|(row, d)| {
                let o = row / mid;
                d.copy_from_slice(&src[o * inner..(o + 1) * inner]);
            });
        Ok((CpuStorage::F32(dst), self.to.clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> CResult<Option<Tensor>> {
        let summed = grad_res
            .contiguous()?
            .apply_op1_no_bwd(&SumMid(self.blocks))?;
        Ok(Some(summed.reshape(arg.shape())?))
    }
}

/// `[outer, mid, inner]` summed over `mid`, to `[outer, inner]`.
struct SumMid(Blocks);

impl CustomOp1 for SumMid {
    fn name(&self) -> &'static str {
        "unidwm-sum-mid"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
        let Blocks { outer, inner, .. } = self.0;
        let src = f32_slice(storage, layout, "expand gradient")?;
        let dst = sum_mid(src, self.0)?;
        Ok((CpuStorage::F32(dst), Shape::from((outer, inner))))
    }
}

/// The column sums of a matrix `[rows, cols]` (a bias gradient), `[cols]`.
pub(super) fn column_sums(m: &Tensor) -> CResult<Tensor> {
    let (rows, cols) = m.dims2()?;
    let blocks = Blocks {
        outer: 1,
        mid: rows,
        inner: cols,
    };
    m.contiguous()?
        .apply_op1_no_bwd(&SumMid(blocks))?
        .reshape(cols)
}

/// `src` as `[outer, mid, inner]`, summed over `mid` to `[outer, inner]`.
pub(super) fn sum_mid(src: &[f32], blocks: Blocks) -> CResult<Vec<f32>> {
    let Blocks { outer, mid, inner } = blocks;
    if src.len() != outer * mid * inner {
        candle_core::bail!(
            "expand gradient: {} elements, expected {}",
            src.len(),
            outer * mid * inner
        );
    }
    let add_rows = |acc: &mut [f32], rows: &[f32]| {
        for row in rows.chunks_exact(inner) {
            acc.iter_mut().zip(row).for_each(|(a, r)| *a += r);
        }
    };
    Ok(if outer >= rayon::current_num_threads() || mid < 64 {
        let mut dst = vec![0f32; outer * inner];
        dst.par_chunks_mut(inner.max(1))
            .zip(src.par_chunks(mid * inner).take(outer))
            .for_each(|(d, rows)| add_rows(d, rows));
        dst
    } else {
        // Few outer blocks (a bias over all rows): split the rows, then add the partials.
        let rows_per_task = mid.div_ceil(4 * rayon::current_num_threads()).max(16);
        (0..outer)
            .flat_map(|o| {
                let block = &src[o * mid * inner..(o + 1) * mid * inner];
                block
                    .par_chunks(rows_per_task * inner)
                    .fold(
                        || vec![0f32; inner],
                        |mut acc, rows| {
                            add_rows(&mut acc, rows);
                            acc
                        },
                    )
                    .reduce(
                        || vec![0f32; inner],
                        |mut a, b| {
                            a.iter_mut().zip(&b).for_each(|(a, b)| *a += b);
                            a
                        },
                    )
            })
            .collect()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::max_abs_diff;
    use candle_core::{Device, Var};

    #[test]
    fn consecutive_broadcast_dims_decompose_and_others_do_not() {
        let b = |outer, mid, inner| Some(Blocks { outer, mid, inner });
        assert_eq!(Blocks::of(&[8], &[5, 8]), b(1, 5, 8));
        assert_eq!(Blocks::of(&[2, 3, 1, 8], &[2, 3, 7, 8]), b(6, 7, 8));
        assert_eq!(Blocks::of(&[2, 1, 1, 8], &[2, 3, 7, 8]), b(2, 21, 8));
        assert_eq!(Blocks::of(&[2, 1, 1], &[2, 3, 1]), b(2, 3, 1));
        assert_eq!(Blocks::of(&[2, 8], &[2, 8]), None);
        assert_eq!(Blocks::of(&[1, 3, 1], &[2, 3, 4]), None);
    }

    /// The gradient through `expand` equals Candle's own broadcast gradient, for a bias, a
    /// per-frame modulation, a leading broadcast, and a split broadcast (the view fallback).
    #[test]
    fn gradients_equal_candles_broadcast_gradients() {
        let dev = Device::Cpu;
        let cases: [(&[usize], &[usize]); 5] = [
            (&[6], &[300, 6]),
            (&[2, 3, 1, 5], &[2, 3, 70, 5]),
            (&[2, 1, 1, 5], &[2, 3, 4, 5]),
            (&[1, 3, 1], &[2, 3, 4]),
            (&[4, 1], &[4, 9]),
        ];
        for (seed, (from, to)) in cases.into_iter().enumerate() {
            let x = Var::from_tensor(
                &Tensor::randn(0f32, 1.0, from, &dev)
                    .unwrap()
                    .affine(1.0, seed as f64)
                    .unwrap(),
            )
            .unwrap();
            let y = Tensor::randn(0f32, 1.0, to, &dev).unwrap();
            let shape = Shape::from(to);
            let ours = expand(x.as_tensor(), &shape).unwrap();
            assert_eq!(ours.dims(), to);
            let theirs = x.as_tensor().broadcast_as(to).unwrap();
            assert_eq!(max_abs_diff(&ours, &theirs), 0.0, "{from:?} -> {to:?}");
            let loss = |t: &Tensor| (t * &y).unwrap().sqr().unwrap().sum_all().unwrap();
            let g_ours = loss(&ours).backward().unwrap();
            let g_theirs = loss(&theirs).backward().unwrap();
            let (a, b) = (g_ours.get(&x).unwrap(), g_theirs.get(&x).unwrap());
            assert_eq!(a.dims(), from);
            crate::testing::assert_close(a, b, 1e-5, &format!("{from:?} -> {to:?}"));
        }
    }

    #[test]
    fn an_untracked_tensor_is_a_view() {
        let x = Tensor::new(&[1f32, 2.0], &Device::Cpu).unwrap();
        let e = expand(&x, &Shape::from((3, 2))).unwrap();
        assert_eq!(e.stride(), &[0, 1]);
        assert_eq!(e.to_vec2::<f32>().unwrap(), vec![vec![1.0, 2.0]; 3]);
    }
}
