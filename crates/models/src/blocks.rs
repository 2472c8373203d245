//! Transformer blocks shared by the world model's networks: multi-head attention with an
//! optional key/value prefix (the temporal cache of the frame DiT), pre-LN blocks for the
//! encoders and decoders, AdaLN DiT blocks, timestep embeddings and fixed sin-cos position
//! embeddings.
//!
//! Tensor names follow the DiT / VGGT convention: `attn.qkv`, `attn.proj`, `mlp.fc1`,
//! `mlp.fc2`, `norm1`, `norm2`, `adaLN_modulation`.

use crate::vars::Vars;
use candle_core::{Device, Module, Tensor, D};

use crate::layers::{self, LayerNorm, Linear};
use unidwm_core::error::{Error, Result};
use unidwm_kernels::ops::{self, Unary};

/// LayerNorm epsilon of every block (DiT and VGGT use 1e-6).
pub const NORM_EPS: f64 = 1e-6;

/// Keys and values of the tokens seen so far along the attended axis: `[N, H, S, hd]` each.
#[derive(Debug, Clone)]
pub struct KvPrefix {
    pub k: Tensor,
    pub v: Tensor,
}

/// Checks that `dim` splits into `heads` heads.
pub fn check_heads(what: &str, dim: usize, heads: usize) -> std::result::Result<(), String> {
    if dim == 0 || heads == 0 || !dim.is_multiple_of(heads) {
        return Err(format!(
            "{what}: width {dim} is not a positive multiple of heads {heads}"
        ));
    }
    Ok(())
}

pub struct Attention {
    qkv: Linear,
    proj: Linear,
    heads: usize,
}

impl Attention {
    pub fn new(dim: usize, heads: usize, vb: Vars) -> Result<Self> {
        Ok(Self {
            qkv: layers::linear(dim, 3 * dim, true, vb.pp("qkv"))?,
            proj: layers::linear(dim, dim, true, vb.pp("proj"))?,
            heads,
        })
    }

    /// `x`: `[..., S, D]`, attending along `S`. `prefix`: keys and values of earlier tokens
    /// along `S` (their leading dims flattened), which the queries also see. Returns the output
    /// and this call's own keys and values (to extend a cache).
    pub fn forward_with_prefix(
        &self,
        x: &Tensor,
        causal: bool,
        prefix: Option<&KvPrefix>,
    ) -> Result<(Tensor, KvPrefix)> {
        let dims = x.dims().to_vec();
        let [q, k, v] = self.heads_of(x)?;
        let own = KvPrefix {
            k: k.clone(),
            v: v.clone(),
        };
        let (k, v) = match prefix {
            Some(p) => (Tensor::cat(&[&p.k, &k], 2)?, Tensor::cat(&[&p.v, &v], 2)?),
            None => (k, v),
        };
        Ok((self.attend_and_project(&q, &k, &v, causal, dims)?, own))
    }

    /// The (non-causal) output for the tokens `rows` of `x` alone, every token still a key and
    /// a value: what a last block computes when only some of its tokens are read.
    pub fn forward_rows(&self, x: &Tensor, rows: std::ops::Range<usize>) -> Result<Tensor> {
        let mut dims = x.dims().to_vec();
        let [q, k, v] = self.heads_of(x)?;
        let q = q.narrow(2, rows.start, rows.len())?.contiguous()?;
        let axis = dims.len() - 2;
        dims[axis] = rows.len();
        self.attend_and_project(&q, &k, &v, false, dims)
    }

    /// q, k and v of `x` (`[..., S, D]`, leading dims flattened to N), each `[N, H, S, hd]`.
    fn heads_of(&self, x: &Tensor) -> Result<[Tensor; 3]> {
        let dims = x.dims();
        let (s, d) = (dims[dims.len() - 2], dims[dims.len() - 1]);
        let n: usize = dims[..dims.len() - 2].iter().product();
        let qkv = self
            .qkv
            .forward(&x.reshape((n, s, d))?)?
            .reshape((n, s, 3, self.heads, d / self.heads))?
            .permute((2, 0, 3, 1, 4))?; // [3, N, H, S, hd]
        Ok([
            qkv.get(0)?.contiguous()?,
            qkv.get(1)?.contiguous()?,
            qkv.get(2)?.contiguous()?,
        ])
    }

    /// Attention of `q` over `k`, `v` (`[N, H, S, hd]`), heads merged and projected, shaped
    /// `dims` (`[..., S_q, D]`).
    fn attend_and_project(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        causal: bool,
        dims: Vec<usize>,
    ) -> Result<Tensor> {
        let (n, _, s, _) = q.dims4()?;
        let d = dims[dims.len() - 1];
        let out = layers::attention(q, k, v, causal, self.qkv.compute())?
            .transpose(1, 2)?
            .reshape((n, s, d))?;
        Ok(self.proj.forward(&out)?.reshape(dims)?)
    }

    pub fn forward(&self, x: &Tensor, causal: bool) -> Result<Tensor> {
        if ops::fused::applies(&[x, self.qkv.weight()]) {
            // Training on the CPU: heads split, attended and merged in one node.
            let hd = x.dim(D::Minus1)? / self.heads;
            let qkv = self.qkv.forward(x)?;
            let out =
                ops::fused::qkv_attention(&qkv, self.heads, 1.0 / (hd as f64).sqrt(), causal)?;
            return Ok(self.proj.forward(&out)?);
        }
        if !ops::fused::runs_on(&[x, self.qkv.weight()]) {
            return Ok(self.forward_with_prefix(x, causal, None)?.0);
        }
        // Inference on the CPU: attended where the heads lie in the q|k|v projection, at the
        // layer's precision.
        let dims = x.dims().to_vec();
        let (s, d) = (dims[dims.len() - 2], dims[dims.len() - 1]);
        let n: usize = dims[..dims.len() - 2].iter().product();
        let qkv = self.qkv.forward(&x.reshape((n, s, d))?)?;
        let out = ops::packed_attention(&qkv, self.heads, causal, self.qkv.compute())?
            .ok_or_else(|| Error::internal("packed attention refused an f32 CPU projection"))?;
        Ok(self.proj.forward(&out)?.reshape(dims)?)
    }
}

pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    pub fn new(dim: usize, hidden: usize, vb: Vars) -> Result<Self> {
        Ok(Self {
            fc1: layers::linear(dim, hidden, true, vb.pp("fc1"))?,
            fc2: layers::linear(hidden, dim, true, vb.pp("fc2"))?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.fc1.forward_activated(x, Unary::GeluTanh)?;
        Ok(self.fc2.forward(&h)?)
    }

    /// `residual + mlp(x)` in one op ([`layers::mlp_residual`]).
    pub fn forward_residual(&self, x: &Tensor, residual: &Tensor) -> Result<Tensor> {
        Ok(layers::mlp_residual(
            &self.fc1,
            Unary::GeluTanh,
            &self.fc2,
            x,
            residual,
        )?)
    }
}

/// Pre-LN transformer block: `x + attn(norm1(x))`, then `x + mlp(norm2(x))`.
pub struct Block {
    norm1: LayerNorm,
    attn: Attention,
    norm2: LayerNorm,
    mlp: Mlp,
}

impl Block {
    pub fn new(dim: usize, heads: usize, mlp_ratio: f64, vb: Vars) -> Result<Self> {
        Ok(Self {
            norm1: LayerNorm::new(dim, NORM_EPS, vb.pp("norm1"))?,
            attn: Attention::new(dim, heads, vb.pp("attn"))?,
            norm2: LayerNorm::new(dim, NORM_EPS, vb.pp("norm2"))?,
            mlp: Mlp::new(dim, mlp_hidden(dim, mlp_ratio), vb.pp("mlp"))?,
        })
    }

    /// `x`: `[..., S, D]`, attending along `S`.
    pub fn forward(&self, x: &Tensor, causal: bool) -> Result<Tensor> {
        let x = (x + self.attn.forward(&self.norm1.forward(x)?, causal)?)?;
        self.mlp.forward_residual(&self.norm2.forward(&x)?, &x)
    }
}

pub fn mlp_hidden(dim: usize, ratio: f64) -> usize {
    (dim as f64 * ratio).round() as usize
}

/// `x + h * gate`, with `gate` broadcast over the token axis (AdaLN-Zero's gated residual);
/// one fused node in training on the CPU.
fn gated_residual(x: &Tensor, h: &Tensor, gate: &Tensor) -> Result<Tensor> {
    if ops::fused::runs_on(&[x, h, gate]) {
        return Ok(ops::fused::gated_residual(x, h, gate)?);
    }
    Ok((x + (h * ops::expand(gate, h.shape())?)?)?)
}

/// DiT block with AdaLN-Zero modulation: shift, scale and gate for the attention and the MLP
/// are computed from the conditioning vector.
pub struct DitBlock {
    norm: LayerNorm,
    attn: Attention,
    mlp: Mlp,
    modulation: Linear,
    dim: usize,
}

impl DitBlock {
    pub fn new(dim: usize, heads: usize, mlp_ratio: f64, vb: Vars) -> Result<Self> {
        Ok(Self {
            norm: LayerNorm::no_affine(dim, NORM_EPS, vb.device())?,
            attn: Attention::new(dim, heads, vb.pp("attn"))?,
            mlp: Mlp::new(dim, mlp_hidden(dim, mlp_ratio), vb.pp("mlp"))?,
            modulation: layers::linear(dim, 6 * dim, true, vb.pp("adaLN_modulation"))?,
            dim,
        })
    }

    /// `x`: `[..., S, D]` attending along `S`; `cond`: SiLU of the conditioning vector,
    /// broadcastable to `x` with a 1 on the `S` axis. Returns this call's own keys and values
    /// (to extend a cache).
    pub fn forward_with_prefix(
        &self,
        x: &Tensor,
        cond: &Tensor,
        causal: bool,
        prefix: Option<&KvPrefix>,
    ) -> Result<(Tensor, KvPrefix)> {
        let mut kv = None;
        let y = self.run(x, cond, None, |h| {
            let (out, own) = self.attn.forward_with_prefix(h, causal, prefix)?;
            kv = Some(own);
            Ok(out)
        })?;
        Ok((y, kv.expect("the attention ran")))
    }

    /// As [`Self::forward_with_prefix`] without a prefix, keeping no keys and values (which
    /// lets training take the fused attention).
    pub fn forward(&self, x: &Tensor, cond: &Tensor, causal: bool) -> Result<Tensor> {
        self.run(x, cond, None, |h| self.attn.forward(h, causal))
    }

    /// The (non-causal) block's output for the tokens `rows` alone: the others are still
    /// attended to, but get no queries, residuals or MLP. The same numbers as those rows of
    /// [`Self::forward`], for the cost of a key/value projection of the rest.
    pub fn forward_rows(
        &self,
        x: &Tensor,
        cond: &Tensor,
        rows: std::ops::Range<usize>,
    ) -> Result<Tensor> {
        self.run(x, cond, Some(rows.clone()), |h| {
            self.attn.forward_rows(h, rows.clone())
        })
    }

    /// `attend` gives the attention's output for `rows` of the tokens (all when `None`).
    fn run(
        &self,
        x: &Tensor,
        cond: &Tensor,
        rows: Option<std::ops::Range<usize>>,
        mut attend: impl FnMut(&Tensor) -> Result<Tensor>,
    ) -> Result<Tensor> {
        let m = self.modulation.forward(cond)?;
        let part = |i: usize| m.narrow(D::Minus1, i * self.dim, self.dim);
        let (shift1, scale1, gate1) = (part(0)?, part(1)?, part(2)?);
        let (shift2, scale2, gate2) = (part(3)?, part(4)?, part(5)?);
        let h = self.norm.forward_modulated(x, &shift1, &scale1)?;
        let h = attend(&h)?;
        let x = match rows {
            Some(rows) => x.narrow(D::Minus2, rows.start, rows.len())?,
            None => x.clone(),
        };
        let x = gated_residual(&x, &h, &gate1)?;
        let h = self.norm.forward_modulated(&x, &shift2, &scale2)?;
        let h = self.mlp.forward(&h)?;
        gated_residual(&x, &h, &gate2)
    }
}

/// The DiT output layer: modulated LayerNorm, then a linear projection.
pub struct FinalLayer {
    norm: LayerNorm,
    modulation: Linear,
    linear: Linear,
    dim: usize,
}

impl FinalLayer {
    pub fn new(dim: usize, out: usize, vb: Vars) -> Result<Self> {
        Ok(Self {
            norm: LayerNorm::no_affine(dim, NORM_EPS, vb.device())?,
            modulation: layers::linear(dim, 2 * dim, true, vb.pp("adaLN_modulation"))?,
            linear: layers::linear(dim, out, true, vb.pp("linear"))?,
            dim,
        })
    }

    pub fn forward(&self, x: &Tensor, cond: &Tensor) -> Result<Tensor> {
        let m = self.modulation.forward(cond)?;
        let shift = m.narrow(D::Minus1, 0, self.dim)?;
        let scale = m.narrow(D::Minus1, self.dim, self.dim)?;
        let h = self.norm.forward_modulated(x, &shift, &scale)?;
        Ok(self.linear.forward(&h)?)
    }
}

/// Frequencies of the sinusoidal timestep embedding.
pub const TIMESTEP_FREQ_DIM: usize = 256;

/// Diffusion time in [0, 1] to a vector: sinusoidal features of `1000 t` (the DiT scale),
/// then a two-layer MLP.
pub struct TimestepEmbedder {
    fc1: Linear,
    fc2: Linear,
}

impl TimestepEmbedder {
    pub fn new(dim: usize, vb: Vars) -> Result<Self> {
        Ok(Self {
            fc1: layers::linear(TIMESTEP_FREQ_DIM, dim, true, vb.pp("fc1"))?,
            fc2: layers::linear(dim, dim, true, vb.pp("fc2"))?,
        })
    }

    /// `t`: one diffusion time per row; returns `[len, dim]`.
    pub fn forward(&self, t: &[f32], device: &Device) -> Result<Tensor> {
        let scaled: Vec<f32> = t.iter().map(|t| t * 1000.0).collect();
        let f = sincos_embedding(&scaled, TIMESTEP_FREQ_DIM, device)?;
        let h = self.fc1.forward_activated(&f, Unary::Silu)?;
        Ok(self.fc2.forward(&h)?)
    }
}

/// Fixed sinusoidal embedding `[len, dim]` of the given positions: `sin` in the first half,
/// `cos` in the second, frequencies `10000^(-i / (dim/2))`.
pub fn sincos_embedding(positions: &[f32], dim: usize, device: &Device) -> Result<Tensor> {
    if !dim.is_multiple_of(2) {
        return Err(Error::invalid(format!(
            "sin-cos embedding width {dim} must be even"
        )));
    }
    let half = dim / 2;
    let freqs: Vec<f64> = (0..half)
        .map(|i| (-(10000f64.ln()) * i as f64 / half as f64).exp())
        .collect();
    let mut out = Vec::with_capacity(positions.len() * dim);
    for &p in positions {
        out.extend(freqs.iter().map(|f| (p as f64 * f).sin() as f32));
        out.extend(freqs.iter().map(|f| (p as f64 * f).cos() as f32));
    }
    Ok(Tensor::from_vec(out, (positions.len(), dim), device)?)
}

/// Position embedding for `[frames, tokens, dim]` inputs: token index and frame index
/// embeddings, summed (each token of a frame, the ego token last, gets its own position).
pub fn frame_token_embedding(
    frame_offset: usize,
    frames: usize,
    tokens: usize,
    dim: usize,
    device: &Device,
) -> Result<Tensor> {
    let tok: Vec<f32> = (0..tokens).map(|i| i as f32).collect();
    let frm: Vec<f32> = (frame_offset..frame_offset + frames)
        .map(|i| i as f32)
        .collect();
    let tok = sincos_embedding(&tok, dim, device)?.unsqueeze(0)?;
    let frm = sincos_embedding(&frm, dim, device)?.unsqueeze(1)?;
    Ok(tok.broadcast_add(&frm)?)
}

/// SiLU, used on conditioning vectors before AdaLN.
pub fn silu(x: &Tensor) -> Result<Tensor> {
    Ok(Unary::Silu.forward(x)?)
}

/// Spatial then temporal attention over `[B, n, T, D]` latents (Eq. 7): spatial attention
/// within each frame, then temporal attention across frames for each token position.
/// Returns `[B, T, n, D]`-ordered views as needed by the temporal step.
pub fn to_temporal(x: &Tensor) -> Result<Tensor> {
    Ok(x.transpose(1, 2)?.contiguous()?)
}

/// Inverse of [`to_temporal`].
pub fn from_temporal(x: &Tensor) -> Result<Tensor> {
    Ok(x.transpose(1, 2)?.contiguous()?)
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use candle_core::{DType, IndexOp};
    use candle_nn::VarBuilder;
    use unidwm_kernels::precision::Compute;

    use super::*;

    /// A DiT block of width 16 (2 heads, MLP 32) with random weights.
    fn random_dit_block() -> DitBlock {
        let (d, hidden) = (16, 32);
        let shapes: [(&str, &[usize]); 10] = [
            ("adaLN_modulation.weight", &[6 * d, d]),
            ("adaLN_modulation.bias", &[6 * d]),
            ("attn.qkv.weight", &[3 * d, d]),
            ("attn.qkv.bias", &[3 * d]),
            ("attn.proj.weight", &[d, d]),
            ("attn.proj.bias", &[d]),
            ("mlp.fc1.weight", &[hidden, d]),
            ("mlp.fc1.bias", &[hidden]),
            ("mlp.fc2.weight", &[d, hidden]),
            ("mlp.fc2.bias", &[d]),
        ];
        let tensors: HashMap<String, Tensor> = shapes
            .iter()
            .map(|(name, shape)| {
                let t = Tensor::randn(0f32, 0.3, *shape, &Device::Cpu).unwrap();
                (name.to_string(), t)
            })
            .collect();
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
        DitBlock::new(d, 2, 2.0, Vars::new(vb, Compute::F32)).unwrap()
    }

    #[test]
    fn a_blocks_rows_alone_are_those_rows_of_the_whole_block() {
        let block = random_dit_block();
        let x = Tensor::randn(0f32, 1.0, (2, 12, 16), &Device::Cpu).unwrap();
        let cond = Tensor::randn(0f32, 1.0, (2, 1, 16), &Device::Cpu).unwrap();
        let whole = block.forward(&x, &cond, false).unwrap();
        let rows = block.forward_rows(&x, &cond, 9..12).unwrap();
        assert_eq!(rows.dims(), [2, 3, 16]);
        let expected = whole.i((.., 9..12, ..)).unwrap();
        let diff = (rows - &expected)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        let diff = diff.to_scalar::<f32>().unwrap();
        assert!(diff < 1e-5, "rows differ from the whole block's by {diff}");
        // The other rows mattered: they are keys and values of the attended rows.
        let alone = block
            .forward(&x.i((.., 9..12, ..)).unwrap(), &cond, false)
            .unwrap();
        let apart = (alone - expected)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        assert!(apart.to_scalar::<f32>().unwrap() > 1e-3);
    }
}
