//! Building blocks shared by the models: linear layers, norms, activations, rotary embeddings
//! and attention, each loaded from a [`Vars`] with checkpoint names and running on the
//! fast kernels of [`unidwm_kernels::ops`] where they apply.

use crate::vars::Vars;
use candle_core::{Module, Tensor};

use unidwm_core::error::{Error, Result};
use unidwm_kernels::conv;
use unidwm_kernels::ops::{self, Unary};
use unidwm_kernels::packed::PackedCache;
use unidwm_kernels::precision::Compute;

/// `y = x W^T + b`; `weight` is `[out, in]` as in PyTorch checkpoints.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
    /// The precision its GEMM runs at.
    compute: Compute,
    /// The weight in bf16, packed on first use under bf16 compute (see [`unidwm_kernels::bf16`]).
    packed: PackedCache,
}

impl Linear {
    pub fn from_weights(weight: Tensor, bias: Option<Tensor>, compute: Compute) -> Self {
        Self {
            weight,
            bias,
            compute,
            packed: PackedCache::default(),
        }
    }

    /// One linear layer computing the given layers' outputs side by side (for example q, k and
    /// v as one matmul). Layers without a bias contribute zeros when another has one. It runs
    /// at the first part's precision.
    pub fn concat_outputs(parts: &[Linear]) -> Result<Self> {
        let weights: Vec<&Tensor> = parts.iter().map(|p| &p.weight).collect();
        let weight = Tensor::cat(&weights, 0)?;
        let bias = if parts.iter().any(|p| p.bias.is_some()) {
            let biases = parts
                .iter()
                .map(|p| match &p.bias {
                    Some(b) => Ok(b.clone()),
                    None => Tensor::zeros(p.weight.dim(0)?, p.weight.dtype(), p.weight.device()),
                })
                .collect::<candle_core::Result<Vec<_>>>()?;
            Some(Tensor::cat(&biases, 0)?)
        } else {
            None
        };
        let compute = parts.first().map_or(Compute::F32, |p| p.compute);
        Ok(Self::from_weights(weight, bias, compute))
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// The precision its GEMM runs at (layers derived from this one keep it).
    pub fn compute(&self) -> Compute {
        self.compute
    }

    /// `act(x W^T + b)`, the activation fused into the GEMM ([`ops::linear_activated`]).
    pub fn forward_activated(&self, x: &Tensor, act: Unary) -> candle_core::Result<Tensor> {
        ops::linear_activated(
            x,
            &self.weight,
            self.bias.as_ref(),
            act,
            self.compute,
            Some(&self.packed),
        )
    }

    /// The layer as one of an MLP's two ([`mlp_residual`]).
    fn mlp_part(&self) -> ops::MlpLinear<'_> {
        ops::MlpLinear {
            weight: &self.weight,
            bias: self.bias.as_ref(),
            cache: Some(&self.packed),
        }
    }

    /// `residual + x W^T + b` in one GEMM pass ([`ops::linear_residual`]).
    pub fn forward_residual(&self, x: &Tensor, residual: &Tensor) -> candle_core::Result<Tensor> {
        ops::linear_residual_cached(
            x,
            &self.weight,
            self.bias.as_ref(),
            residual,
            self.compute,
            Some(&self.packed),
        )
    }
}

/// `residual + down(act(up(x)))`, an MLP and its residual in one op ([`ops::mlp_residual`]):
/// under bf16 the hidden goes from one GEMM to the next in bf16, never packed again. Runs at
/// `up`'s precision.
pub fn mlp_residual(
    up: &Linear,
    act: Unary,
    down: &Linear,
    x: &Tensor,
    residual: &Tensor,
) -> candle_core::Result<Tensor> {
    ops::mlp_residual(x, up.mlp_part(), act, down.mlp_part(), residual, up.compute)
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        ops::linear_cached(
            x,
            &self.weight,
            self.bias.as_ref(),
            self.compute,
            Some(&self.packed),
        )
    }
}

/// Loads `{prefix}.weight` `[out, in]` and, when `bias`, `{prefix}.bias` `[out]`.
pub fn linear(in_dim: usize, out_dim: usize, bias: bool, vb: Vars) -> Result<Linear> {
    let weight = vb.get((out_dim, in_dim), "weight")?;
    let bias = if bias {
        Some(vb.get(out_dim, "bias")?)
    } else {
        None
    };
    Ok(Linear::from_weights(weight, bias, vb.compute()))
}

/// LayerNorm with weight and bias over the last dimension.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
    /// Whether `weight` and `bias` are learned (not the unit weight and zero bias).
    affine: bool,
}

impl LayerNorm {
    pub fn new(dim: usize, eps: f64, vb: Vars) -> Result<Self> {
        Ok(Self {
            weight: vb.get(dim, "weight")?,
            bias: vb.get(dim, "bias")?,
            eps,
            affine: true,
        })
    }

    /// LayerNorm without learned parameters (unit weight, zero bias), as before AdaLN
    /// modulation in DiT blocks.
    pub fn no_affine(dim: usize, eps: f64, device: &candle_core::Device) -> Result<Self> {
        Ok(Self {
            weight: Tensor::ones(dim, candle_core::DType::F32, device)?,
            bias: Tensor::zeros(dim, candle_core::DType::F32, device)?,
            eps,
            affine: false,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(ops::layer_norm(x, &self.weight, &self.bias, self.eps)?)
    }

    /// AdaLN: `norm(x) * (1 + scale) + shift`, with `shift` and `scale` broadcast over the
    /// token axis. In training on the CPU a parameter-free norm and its modulation are one
    /// fused node ([`ops::fused::norm_affine`]).
    pub fn forward_modulated(&self, x: &Tensor, shift: &Tensor, scale: &Tensor) -> Result<Tensor> {
        if !self.affine && ops::fused::runs_on(&[x, shift, scale]) {
            return Ok(ops::fused::norm_affine(x, shift, scale, self.eps, true)?);
        }
        let h = self.forward(x)?;
        let scaled = (&h * ops::expand(&(scale + 1.0)?, h.shape())?)?;
        Ok((scaled + ops::expand(shift, h.shape())?)?)
    }
}

/// Activation functions by their Hugging Face config names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Activation(Unary);

impl Activation {
    pub fn from_hf_name(name: &str) -> std::result::Result<Self, String> {
        Ok(Activation(match name {
            "gelu" => Unary::GeluErf,
            "gelu_new" | "gelu_pytorch_tanh" => Unary::GeluTanh,
            "silu" | "swish" => Unary::Silu,
            "relu" => Unary::Relu,
            other => {
                return Err(format!(
                    "unsupported activation `{other}` (supported: gelu, gelu_new, \
                     gelu_pytorch_tanh, silu, swish, relu)"
                ))
            }
        }))
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.0.forward(x)
    }

    /// The kernel that computes it.
    pub fn unary(&self) -> Unary {
        self.0
    }
}

/// Rotary embeddings on the last tokens of `x`; see [`ops::rope_suffix`].
pub fn rope_suffix(x: &Tensor, prefix: usize, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    Ok(ops::rope_suffix(x, prefix, cos, sin)?)
}

/// Scaled dot-product attention with the usual `1/sqrt(d)` scale, its GEMMs at `compute`.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    causal: bool,
    compute: Compute,
) -> Result<Tensor> {
    let d = q.dim(candle_core::D::Minus1)?;
    Ok(ops::attention(
        q,
        k,
        v,
        1.0 / (d as f64).sqrt(),
        causal,
        compute,
    )?)
}

/// 2D convolution on channel-last tensors (`[N, H, W, C]`), loaded with PyTorch's names and
/// layouts: `weight` `[out, in, k, k]` (or `[in, out, k, k]` when transposed) and an optional
/// `bias`. Runs on the GEMM kernels of [`unidwm_kernels::conv`].
#[derive(Debug, Clone)]
pub enum Conv2d {
    /// "Same" padding (`k / 2`), any stride.
    Dense(conv::Conv2d),
    /// Transposed with kernel == stride and no padding.
    Transposed(conv::PatchConvTranspose2d),
}

/// Conv2d hyper-parameters: kernel size, stride, padding, bias, transposed.
#[derive(Debug, Clone, Copy)]
pub struct ConvSpec {
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
    pub bias: bool,
    pub transposed: bool,
}

impl ConvSpec {
    /// A same-size convolution with an odd `kernel` and bias.
    pub fn same(kernel: usize) -> Self {
        Self {
            kernel,
            stride: 1,
            padding: kernel / 2,
            bias: true,
            transposed: false,
        }
    }
}

/// Loads a dense convolution with "same" padding: `{prefix}.weight` `[out, in, k, k]` and, when
/// `bias`, `{prefix}.bias` `[out]`.
pub fn conv2d(
    in_ch: usize,
    out_ch: usize,
    kernel: usize,
    stride: usize,
    bias: bool,
    vb: &Vars,
) -> Result<conv::Conv2d> {
    let weight = vb.get((out_ch, in_ch, kernel, kernel), "weight")?;
    let bias = if bias {
        Some(vb.get(out_ch, "bias")?)
    } else {
        None
    };
    Ok(conv::Conv2d::from_torch(
        &weight,
        bias.as_ref(),
        stride,
        vb.compute(),
    )?)
}

impl Conv2d {
    pub fn new(in_ch: usize, out_ch: usize, spec: ConvSpec, vb: Vars) -> Result<Self> {
        let k = spec.kernel;
        if !spec.transposed {
            if k.is_multiple_of(2) || spec.padding != k / 2 {
                return Err(Error::invalid(format!(
                    "conv2d: kernel {k} with padding {} is not a \"same\" convolution",
                    spec.padding
                )));
            }
            return Ok(Self::Dense(conv2d(
                in_ch,
                out_ch,
                k,
                spec.stride,
                spec.bias,
                &vb,
            )?));
        }
        if spec.stride != k || spec.padding != 0 {
            return Err(Error::invalid(format!(
                "conv transpose: kernel {k} needs stride {k} and no padding (got stride {}, padding {})",
                spec.stride, spec.padding
            )));
        }
        let weight = vb.get((in_ch, out_ch, k, k), "weight")?;
        let bias = if spec.bias {
            Some(vb.get(out_ch, "bias")?)
        } else {
            None
        };
        Ok(Self::Transposed(conv::PatchConvTranspose2d::from_torch(
            &weight,
            bias.as_ref(),
            vb.compute(),
        )?))
    }

    /// `x`: `[N, H, W, C_in]` -> `[N, H', W', C_out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(match self {
            Self::Dense(c) => c.forward(x)?,
            Self::Transposed(c) => c.forward(x)?,
        })
    }
}
