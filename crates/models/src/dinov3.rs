//! DINOv3 ViT, loading the transformers `DINOv3ViTModel` checkpoint layout as saved on the
//! Hugging Face hub (`config.json` + `model.safetensors`, keys without prefix).
//!
//! Sequence layout: `[cls, registers..., patches...]`. 2D rotary position embeddings are
//! applied to the patch tokens only, computed from patch-centre coordinates in [-1, 1].

use crate::vars::Vars;
use candle_core::{DType, Device, Module, Tensor, D};
use serde::Deserialize;

use crate::layers::{self, Activation, LayerNorm, Linear};
use unidwm_core::error::{Error, Result};
use unidwm_kernels::ops;
use unidwm_kernels::selection::GemmShape;

fn default_true() -> bool {
    true
}

/// The fields of transformers' `DINOv3ViTConfig` that change inference. Defaults are
/// transformers' own, so a `config.json` that omits a field means the same thing here.
#[derive(Debug, Clone, Deserialize)]
pub struct Dinov3Config {
    #[serde(default = "Dinov3Config::default_patch_size")]
    pub patch_size: usize,
    #[serde(default = "Dinov3Config::default_hidden_size")]
    pub hidden_size: usize,
    #[serde(default = "Dinov3Config::default_intermediate_size")]
    pub intermediate_size: usize,
    #[serde(default = "Dinov3Config::default_num_hidden_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "Dinov3Config::default_num_attention_heads")]
    pub num_attention_heads: usize,
    #[serde(default = "Dinov3Config::default_hidden_act")]
    pub hidden_act: String,
    #[serde(default = "Dinov3Config::default_layer_norm_eps")]
    pub layer_norm_eps: f64,
    #[serde(default = "Dinov3Config::default_rope_theta")]
    pub rope_theta: f64,
    #[serde(default = "Dinov3Config::default_num_channels")]
    pub num_channels: usize,
    #[serde(default = "default_true")]
    pub query_bias: bool,
    #[serde(default)]
    pub key_bias: bool,
    #[serde(default = "default_true")]
    pub value_bias: bool,
    #[serde(default = "default_true")]
    pub proj_bias: bool,
    #[serde(default = "default_true")]
    pub mlp_bias: bool,
    #[serde(default)]
    pub use_gated_mlp: bool,
    #[serde(default)]
    pub num_register_tokens: usize,
}

impl Dinov3Config {
    fn default_patch_size() -> usize {
        16
    }
    fn default_hidden_size() -> usize {
        384
    }
    fn default_intermediate_size() -> usize {
        1536
    }
    fn default_num_hidden_layers() -> usize {
        12
    }
    fn default_num_attention_heads() -> usize {
        6
    }
    fn default_hidden_act() -> String {
        "gelu".to_string()
    }
    fn default_layer_norm_eps() -> f64 {
        1e-5
    }
    fn default_rope_theta() -> f64 {
        100.0
    }
    fn default_num_channels() -> usize {
        3
    }

    /// DINOv3 ViT-B/16 (`facebook/dinov3-vitb16-pretrain-lvd1689m`).
    pub fn vit_b16() -> Self {
        Self {
            patch_size: 16,
            hidden_size: 768,
            intermediate_size: 3072,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            hidden_act: "gelu".to_string(),
            layer_norm_eps: 1e-5,
            rope_theta: 100.0,
            num_channels: 3,
            query_bias: true,
            key_bias: false,
            value_bias: true,
            proj_bias: true,
            mlp_bias: true,
            use_gated_mlp: false,
            num_register_tokens: 4,
        }
    }

    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }

    /// The linear layers' GEMMs of one forward over `images` images of `height x width`: per
    /// layer, the fused q|k|v, the output projection, and the MLP (gate|up and down), at the
    /// batch's token count (patches, class token and registers).
    pub fn gemm_shapes(&self, images: usize, height: usize, width: usize) -> Vec<GemmShape> {
        let p = self.patch_size.max(1);
        let m = images * ((height / p) * (width / p) + 1 + self.num_register_tokens);
        let (d, i) = (self.hidden_size, self.intermediate_size);
        let up = if self.use_gated_mlp { 2 * i } else { i };
        [(d, 3 * d), (d, d), (d, up), (i, d)]
            .map(|(k, n)| GemmShape { m, k, n })
            .to_vec()
    }

    /// Checks the invariants the architecture relies on.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.num_attention_heads == 0
            || !self.hidden_size.is_multiple_of(self.num_attention_heads)
        {
            return Err(format!(
                "hidden_size {} is not divisible by num_attention_heads {}",
                self.hidden_size, self.num_attention_heads
            ));
        }
        if !self.head_dim().is_multiple_of(4) {
            return Err(format!(
                "head dimension {} must be a multiple of 4 for 2D rotary embeddings",
                self.head_dim()
            ));
        }
        if self.patch_size == 0 {
            return Err("patch_size must be positive".to_string());
        }
        Activation::from_hf_name(&self.hidden_act)?;
        Ok(())
    }
}

/// Rotary angles for a `rows` x `cols` patch grid, as `(cos, sin)` of shape `[rows*cols, head_dim]`.
fn rope_cos_sin(
    cfg: &Dinov3Config,
    rows: usize,
    cols: usize,
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    let head_dim = cfg.head_dim();
    let quarter = head_dim / 4;
    // inv_freq[j] = 1 / theta^(4j / head_dim), computed in f32 as the reference does.
    let inv_freq: Vec<f32> = (0..quarter)
        .map(|j| {
            let exponent = (4 * j) as f32 / head_dim as f32;
            1.0 / (cfg.rope_theta as f32).powf(exponent)
        })
        .collect();
    let mut cos = Vec::with_capacity(rows * cols * head_dim);
    let mut sin = Vec::with_capacity(rows * cols * head_dim);
    let two_pi = 2.0 * std::f32::consts::PI;
    let mut angles = vec![0f32; head_dim / 2];
    for r in 0..rows {
        for c in 0..cols {
            // Patch-centre coordinates in [-1, 1], row ("y") first.
            let y = 2.0 * ((r as f32 + 0.5) / rows as f32) - 1.0;
            let x = 2.0 * ((c as f32 + 0.5) / cols as f32) - 1.0;
            for j in 0..quarter {
                angles[j] = two_pi * y * inv_freq[j];
                angles[quarter + j] = two_pi * x * inv_freq[j];
            }
            // The half-dimension angles are tiled twice for the rotate-half form.
            for _ in 0..2 {
                cos.extend(angles.iter().map(|a| a.cos()));
                sin.extend(angles.iter().map(|a| a.sin()));
            }
        }
    }
    let shape = (rows * cols, head_dim);
    Ok((
        Tensor::from_vec(cos, shape, device)?,
        Tensor::from_vec(sin, shape, device)?,
    ))
}

/// Folds a per-channel layer scale into the linear layer that feeds it:
/// `(x W^T + b) * s = x (diag(s) W)^T + b * s`, which saves a pass over the activations.
fn fold_layer_scale(linear: Linear, scale: &Tensor) -> Result<Linear> {
    let weight = linear.weight().broadcast_mul(&scale.unsqueeze(1)?)?;
    let bias = linear.bias().map(|b| b * scale).transpose()?;
    Ok(Linear::from_weights(weight, bias, linear.compute()))
}

struct Attention {
    /// q, k and v projections fused into one matmul (the checkpoint keeps three; they are
    /// concatenated at load).
    qkv: Linear,
    /// `o_proj` with `layer_scale1` folded in.
    o_proj_scaled: Linear,
    num_heads: usize,
}

impl Attention {
    fn new(cfg: &Dinov3Config, vb: Vars, layer_scale: &Tensor) -> Result<Self> {
        let d = cfg.hidden_size;
        let q = layers::linear(d, d, cfg.query_bias, vb.pp("q_proj"))?;
        let k = layers::linear(d, d, cfg.key_bias, vb.pp("k_proj"))?;
        let v = layers::linear(d, d, cfg.value_bias, vb.pp("v_proj"))?;
        let o_proj = layers::linear(d, d, cfg.proj_bias, vb.pp("o_proj"))?;
        Ok(Self {
            qkv: Linear::concat_outputs(&[q, k, v])?,
            o_proj_scaled: fold_layer_scale(o_proj, layer_scale)?,
            num_heads: cfg.num_attention_heads,
        })
    }

    /// `residual + layer_scale * attention(x)`. `x`: `[B, T, D]`; `rope`: `(cos, sin)` for
    /// the last `P` (patch) tokens, `[P, head_dim]`.
    fn forward_residual(
        &self,
        x: &Tensor,
        rope: &(Tensor, Tensor),
        residual: &Tensor,
    ) -> Result<Tensor> {
        let t = x.dim(1)?;
        let prefix = t - rope.0.dim(0)?;
        let qkv = self.qkv.forward(x)?;
        let compute = self.qkv.compute();
        let heads =
            ops::packed_self_attention(&qkv, self.num_heads, prefix, &rope.0, &rope.1, compute)?;
        Ok(self.o_proj_scaled.forward_residual(&heads, residual)?)
    }
}

struct Mlp {
    /// `up_proj`, or `gate_proj` and `up_proj` fused into one matmul for the gated MLP.
    input: Linear,
    /// `down_proj` with `layer_scale2` folded in.
    down_proj_scaled: Linear,
    act: Activation,
    gated: bool,
    inter: usize,
}

impl Mlp {
    fn new(cfg: &Dinov3Config, vb: Vars, layer_scale: &Tensor) -> Result<Self> {
        let (d, i, bias) = (cfg.hidden_size, cfg.intermediate_size, cfg.mlp_bias);
        let act = Activation::from_hf_name(&cfg.hidden_act).map_err(Error::invalid)?;
        let down_proj = layers::linear(i, d, bias, vb.pp("down_proj"))?;
        let up_proj = layers::linear(d, i, bias, vb.pp("up_proj"))?;
        let input = if cfg.use_gated_mlp {
            let gate_proj = layers::linear(d, i, bias, vb.pp("gate_proj"))?;
            Linear::concat_outputs(&[gate_proj, up_proj])?
        } else {
            up_proj
        };
        Ok(Self {
            input,
            down_proj_scaled: fold_layer_scale(down_proj, layer_scale)?,
            act,
            gated: cfg.use_gated_mlp,
            inter: i,
        })
    }

    /// `residual + layer_scale * mlp(x)`.
    fn forward_residual(&self, x: &Tensor, residual: &Tensor) -> Result<Tensor> {
        if !self.gated {
            let (up, down) = (&self.input, &self.down_proj_scaled);
            return Ok(layers::mlp_residual(
                up,
                self.act.unary(),
                down,
                x,
                residual,
            )?);
        }
        let h = self.input.forward(x)?;
        let gate = h.narrow(D::Minus1, 0, self.inter)?;
        let up = h.narrow(D::Minus1, self.inter, self.inter)?;
        let h = (self.act.forward(&gate)? * up)?;
        Ok(self.down_proj_scaled.forward_residual(&h, residual)?)
    }
}

struct Layer {
    norm1: LayerNorm,
    attention: Attention,
    norm2: LayerNorm,
    mlp: Mlp,
}

impl Layer {
    fn new(cfg: &Dinov3Config, vb: Vars) -> Result<Self> {
        let d = cfg.hidden_size;
        let eps = cfg.layer_norm_eps;
        let layer_scale1 = vb.pp("layer_scale1").get(d, "lambda1")?;
        let layer_scale2 = vb.pp("layer_scale2").get(d, "lambda1")?;
        Ok(Self {
            norm1: LayerNorm::new(d, eps, vb.pp("norm1"))?,
            attention: Attention::new(cfg, vb.pp("attention"), &layer_scale1)?,
            norm2: LayerNorm::new(d, eps, vb.pp("norm2"))?,
            mlp: Mlp::new(cfg, vb.pp("mlp"), &layer_scale2)?,
        })
    }

    fn forward(&self, x: &Tensor, rope: &(Tensor, Tensor)) -> Result<Tensor> {
        let x = self
            .attention
            .forward_residual(&self.norm1.forward(x)?, rope, x)?;
        self.mlp.forward_residual(&self.norm2.forward(&x)?, &x)
    }
}

/// DINOv3 ViT backbone; `forward` returns `last_hidden_state`.
pub struct Dinov3 {
    cfg: Dinov3Config,
    patch_embed: Linear,
    /// cls token followed by the register tokens, `[1, 1 + R, D]`.
    prefix_tokens: Tensor,
    layers: Vec<Layer>,
    norm: LayerNorm,
    device: Device,
}

impl Dinov3 {
    /// Checkpoint tensors that exist for training only and are never read at inference.
    pub const TRAINING_ONLY_TENSORS: &'static [&'static str] = &["embeddings.mask_token"];

    pub fn new(cfg: &Dinov3Config, vb: Vars) -> Result<Self> {
        cfg.validate().map_err(Error::invalid)?;
        let d = cfg.hidden_size;
        let p = cfg.patch_size;
        let emb = vb.pp("embeddings");
        let cls = emb.get((1, 1, d), "cls_token")?;
        // transformers saves `register_tokens` even when there are none (shape [1, 0, D]).
        let registers = emb.get((1, cfg.num_register_tokens, d), "register_tokens")?;
        let prefix_tokens = if cfg.num_register_tokens > 0 {
            Tensor::cat(&[&cls, &registers], 1)?
        } else {
            cls
        };
        let pe = emb.pp("patch_embeddings");
        // Conv2d with kernel = stride = patch is a linear layer over flattened patches; being
        // a convolution in the checkpoint, int8 leaves it in f32 (rounding the pixels of each
        // patch to 8 bits tripled the features' cosine error on the parity fixtures).
        let patch_embed = Linear::from_weights(
            pe.get((d, cfg.num_channels, p, p), "weight")?
                .reshape((d, cfg.num_channels * p * p))?,
            Some(pe.get(d, "bias")?),
            vb.compute().unquantized(),
        );
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| Layer::new(cfg, vb.pp(format!("layer.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            patch_embed,
            prefix_tokens,
            layers,
            norm: LayerNorm::new(d, cfg.layer_norm_eps, vb.pp("norm"))?,
            device: vb.device().clone(),
        })
    }

    pub fn config(&self) -> &Dinov3Config {
        &self.cfg
    }

    /// Checks that an input of `height` x `width` can be encoded.
    pub fn check_input_size(&self, height: usize, width: usize) -> Result<()> {
        let p = self.cfg.patch_size;
        if height == 0 || width == 0 || !height.is_multiple_of(p) || !width.is_multiple_of(p) {
            return Err(Error::invalid(format!(
                "input size {height}x{width} is not a positive multiple of the patch size {p}"
            )));
        }
        Ok(())
    }

    /// `pixel_values`: `[N, C, H, W]` normalised images; returns `[N, 1 + R + P, D]`.
    pub fn forward(&self, pixel_values: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = pixel_values.dims4()?;
        self.check_input_size(h, w)?;
        if c != self.cfg.num_channels {
            return Err(Error::internal(format!(
                "pixel values have {c} channels, the model expects {}",
                self.cfg.num_channels
            )));
        }
        let p = self.cfg.patch_size;
        let (rows, cols) = (h / p, w / p);
        // [N, C, rows, p, cols, p] -> [N, rows, cols, C, p, p] -> [N*rows*cols, C*p*p]
        let patches = pixel_values
            .reshape((n, c, rows, p, cols, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((n * rows * cols, c * p * p))?;
        let tokens =
            self.patch_embed
                .forward(&patches)?
                .reshape((n, rows * cols, self.cfg.hidden_size))?;
        let prefix = self.prefix_tokens.broadcast_as((
            n,
            self.prefix_tokens.dim(1)?,
            self.cfg.hidden_size,
        ))?;
        let mut x = Tensor::cat(&[&prefix, &tokens], 1)?;
        let rope = rope_cos_sin(&self.cfg, rows, cols, &self.device)?;
        for layer in &self.layers {
            x = layer.forward(&x, &rope)?;
        }
        self.norm.forward(&x)
    }

    pub fn dtype(&self) -> DType {
        self.patch_embed.weight().dtype()
    }
}
