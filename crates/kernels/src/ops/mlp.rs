//! A transformer block's MLP with its residual, `residual + down(act(up(x)))`, as one op.
//!
//! Under bf16 the up projection's GEMM tasks apply the activation to their rows and round
//! them to bf16 as they finish them, and the down projection reads those bf16 rows where they
//! lie. Composed from two linear layers, the hidden (4x the model's width: 16 MiB of f32 a
//! DINOv3-B layer) was written in f32, read back and packed to bf16 by the down projection
//! in a pass of its own. The composition ([`linear_activated`], then
//! [`linear_residual_cached`]) is the reference, and runs f32, training and other devices.

use candle_core::{CpuStorage, Shape, Tensor};

use super::linear::{linear_activated, linear_residual_cached};
use super::Unary;
use crate::bf16::gemm::{matmul_packed_sum, round_into_uninit, RowPost, RowsIn};
use crate::bf16::PackedB;
use crate::cpu::{fast_path, with_f32, CResult, F32Inputs, F32Kernel, KernelOp, SendPtr};
use crate::packed::PackedCache;
use crate::precision::{Compute, Kernel};

/// One linear layer of an MLP: its weight `[out, in]`, its bias and where its bf16 packing
/// is kept (packed per call without one).
#[derive(Clone, Copy)]
pub struct MlpLinear<'a> {
    pub weight: &'a Tensor,
    pub bias: Option<&'a Tensor>,
    pub cache: Option<&'a PackedCache>,
}

/// `residual + act(x W_up^T + b_up) W_down^T + b_down`; `x` `[..., d]`, `residual` the
/// output's shape `[..., d_out]`.
pub fn mlp_residual(
    x: &Tensor,
    up: MlpLinear<'_>,
    act: Unary,
    down: MlpLinear<'_>,
    residual: &Tensor,
    compute: Compute,
) -> CResult<Tensor> {
    let (inter, d) = up.weight.dims2()?;
    let (d_out, down_in) = down.weight.dims2()?;
    let mut out_dims = x.dims().to_vec();
    let x_dim = out_dims.pop();
    out_dims.push(d_out);
    if x_dim != Some(d) || down_in != inter || residual.dims() != out_dims {
        candle_core::bail!(
            "mlp: input {:?}, up {:?}, down {:?} and residual {:?} do not chain",
            x.dims(),
            up.weight.dims(),
            down.weight.dims(),
            residual.dims()
        );
    }
    let mut all = vec![x, up.weight, down.weight, residual];
    all.extend(up.bias);
    all.extend(down.bias);
    let kernel = match compute {
        Compute::Bf16(kernel) if fast_path(&all) => kernel,
        _ => {
            let h = linear_activated(x, up.weight, up.bias, act, compute, up.cache)?;
            return linear_residual_cached(
                &h,
                down.weight,
                down.bias,
                residual,
                compute,
                down.cache,
            );
        }
    };
    let (up_cache, down_cache) = (
        up.cache.cloned().unwrap_or_default(),
        down.cache.cloned().unwrap_or_default(),
    );
    let up_packed = packed(&up_cache, up.weight, "mlp up weight")?;
    let down_packed = packed(&down_cache, down.weight, "mlp down weight")?;
    let bias_up = up.bias.map(Tensor::to_vec1::<f32>).transpose()?;
    let bias_down = down.bias.map(Tensor::to_vec1::<f32>).transpose()?;
    if bias_up.as_ref().is_some_and(|b| b.len() != inter)
        || bias_down.as_ref().is_some_and(|b| b.len() != d_out)
    {
        candle_core::bail!("mlp: a bias does not match its layer's outputs");
    }
    let op = MlpOp {
        kernel,
        up: (up_packed, bias_up.as_deref()),
        down: (down_packed, bias_down.as_deref()),
        act,
    };
    x.contiguous()?
        .apply_op2_no_bwd(&residual.contiguous()?, &KernelOp(op))
}

/// The layer's weight in bf16, packed into `cache` on first use.
fn packed<'c>(cache: &'c PackedCache, weight: &Tensor, what: &str) -> CResult<&'c PackedB> {
    if let Some(done) = cache.get() {
        return Ok(&done[0]);
    }
    let (out_features, in_features) = weight.dims2()?;
    let lines = with_f32(weight, what, |w| {
        Ok(PackedB::from_linear_weight(w, out_features, in_features))
    })?;
    Ok(&cache.get_or_pack(|| vec![lines])[0])
}

/// [`mlp_residual`] under a bf16 kernel: each layer's packed weight and bias.
struct MlpOp<'a> {
    kernel: Kernel,
    up: (&'a PackedB, Option<&'a [f32]>),
    down: (&'a PackedB, Option<&'a [f32]>),
    act: Unary,
}

impl F32Kernel<2> for MlpOp<'_> {
    const NAME: &'static str = "unidwm-mlp-residual";
    const INPUTS: [&'static str; 2] = ["mlp input", "mlp residual"];

    fn forward(&self, [(x, _), (residual, rl)]: F32Inputs<2>) -> CResult<(CpuStorage, Shape)> {
        let ((up, bias_up), (down, bias_down)) = (self.up, self.down);
        let (d, inter, d_out) = (up.k(), up.n(), down.n());
        let rows = x.len() / d.max(1);
        let mut hidden: Vec<f32> = Vec::with_capacity(rows * inter);
        let act = self.act;
        // Rows in bf16 for the down projection when its k is whole blocks (else it packs the
        // f32 hidden itself), padded to whole panels of 32 rows with zeros.
        let round = inter.is_multiple_of(32) && rows > 0;
        let padded = rows.next_multiple_of(32) * inter;
        let mut rounded: Vec<u16> = Vec::with_capacity(if round { padded } else { 0 });
        if round {
            let padding = &mut rounded.spare_capacity_mut()[rows * inter..padded];
            padding.fill(std::mem::MaybeUninit::new(0));
        }
        let to = SendPtr(rounded.as_mut_ptr());
        let post = move |i: usize, j0: usize, row: &mut [f32]| {
            act.apply_in_place(row);
            if round {
                // SAFETY: each task rounds its own rows' columns `j0..j0 + len` of `rounded`
                // (rows x inter, live until both products are done), which no one else writes.
                let dst = unsafe {
                    let at = to.get().add(i * inter + j0) as *mut std::mem::MaybeUninit<u16>;
                    std::slice::from_raw_parts_mut(at, row.len())
                };
                round_into_uninit(row, dst);
            }
        };
        let spare = &mut hidden.spare_capacity_mut()[..rows * inter];
        let addends = (bias_up, None);
        let post: RowPost<'_> = &post;
        matmul_packed_sum(
            self.kernel,
            (rows, inter),
            spare,
            addends,
            Some(post),
            RowsIn::F32(x),
            up,
            true,
        );
        // SAFETY: `matmul_packed_sum` writes every element of its `rows x inter` output and
        // runs the post-op on every output row once, which rounded it into `rounded` (whose
        // padding rows are zeros).
        unsafe {
            hidden.set_len(rows * inter);
            if round {
                rounded.set_len(padded);
            }
        }
        let lhs = if round {
            RowsIn::Bf16(&rounded)
        } else {
            RowsIn::F32(&hidden)
        };
        let mut out: Vec<f32> = Vec::with_capacity(rows * d_out);
        let spare = &mut out.spare_capacity_mut()[..rows * d_out];
        let addends = (bias_down, Some(residual));
        matmul_packed_sum(
            self.kernel,
            (rows, d_out),
            spare,
            addends,
            None,
            lhs,
            down,
            true,
        );
        // SAFETY: as above, for the `rows x d_out` output.
        unsafe { out.set_len(rows * d_out) };
        Ok((CpuStorage::F32(out), rl.shape().clone()))
    }
}
