//! DC-AE (deep compression autoencoder), loading diffusers' `AutoencoderDC` layout as saved on
//! the Hugging Face hub (`config.json` with `_class_name: AutoencoderDC` +
//! `diffusion_pytorch_model.safetensors`, keys `encoder.*` / `decoder.*`).
//!
//! The encoder is a static encoder (`encode(x).latent`, unscaled); the decoder turns latents back
//! into images in [-1, 1] space (`decode(z).sample`, unclipped). Public methods take and return
//! NCHW tensors as diffusers does; inside, activations are channel-last (`[N, H, W, C]`) so that
//! every 1x1 convolution and attention projection is a plain GEMM, the depthwise convolutions
//! vectorise over channels and the norms (over channels) run over contiguous rows.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::conv::{self, Conv2d, DepthwiseConv2d, GroupedPointwise};
use crate::error::{Error, Result};
use crate::models::layers::{self, Linear};
use crate::ops::{self, Unary};

/// A config field that is either one value for every stage or a list with one per stage.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(untagged)]
pub enum PerStage<T> {
    One(T),
    Each(Vec<T>),
}

impl<T: Clone> PerStage<T> {
    fn resolve(&self, stages: usize, field: &str) -> std::result::Result<Vec<T>, String> {
        match self {
            PerStage::One(v) => Ok(vec![v.clone(); stages]),
            PerStage::Each(v) if v.len() == stages => Ok(v.clone()),
            PerStage::Each(v) => Err(format!(
                "`{field}` has {} entries, expected one per stage ({stages})",
                v.len()
            )),
        }
    }
}

/// The fields of diffusers' `AutoencoderDC` config. Defaults are diffusers' own, so a
/// `config.json` that omits a field means the same thing here.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DcAeConfig {
    #[serde(default = "d::in_channels")]
    pub in_channels: usize,
    #[serde(default = "d::latent_channels")]
    pub latent_channels: usize,
    #[serde(default = "d::attention_head_dim")]
    pub attention_head_dim: usize,
    #[serde(default = "d::block_types")]
    pub encoder_block_types: PerStage<String>,
    #[serde(default = "d::block_types")]
    pub decoder_block_types: PerStage<String>,
    #[serde(default = "d::block_out_channels")]
    pub encoder_block_out_channels: Vec<usize>,
    #[serde(default = "d::block_out_channels")]
    pub decoder_block_out_channels: Vec<usize>,
    #[serde(default = "d::encoder_layers_per_block")]
    pub encoder_layers_per_block: Vec<usize>,
    #[serde(default = "d::decoder_layers_per_block")]
    pub decoder_layers_per_block: Vec<usize>,
    #[serde(default = "d::qkv_multiscales")]
    pub encoder_qkv_multiscales: Vec<Vec<usize>>,
    #[serde(default = "d::qkv_multiscales")]
    pub decoder_qkv_multiscales: Vec<Vec<usize>>,
    #[serde(default = "d::upsample_block_type")]
    pub upsample_block_type: String,
    #[serde(default = "d::downsample_block_type")]
    pub downsample_block_type: String,
    #[serde(default = "d::norm_types")]
    pub decoder_norm_types: PerStage<String>,
    #[serde(default = "d::act_fns")]
    pub decoder_act_fns: PerStage<String>,
    #[serde(default = "d::yes")]
    pub encoder_out_shortcut: bool,
    #[serde(default = "d::yes")]
    pub decoder_in_shortcut: bool,
    #[serde(default = "d::conv_act_fn")]
    pub decoder_conv_act_fn: String,
    #[serde(default = "d::scaling_factor")]
    pub scaling_factor: f64,
}

/// diffusers' defaults for `AutoencoderDC.__init__`.
mod d {
    use super::PerStage;
    pub fn in_channels() -> usize {
        3
    }
    pub fn latent_channels() -> usize {
        32
    }
    pub fn attention_head_dim() -> usize {
        32
    }
    pub fn block_types() -> PerStage<String> {
        PerStage::One("ResBlock".into())
    }
    pub fn block_out_channels() -> Vec<usize> {
        vec![128, 256, 512, 512, 1024, 1024]
    }
    pub fn encoder_layers_per_block() -> Vec<usize> {
        vec![2, 2, 2, 3, 3, 3]
    }
    pub fn decoder_layers_per_block() -> Vec<usize> {
        vec![3, 3, 3, 3, 3, 3]
    }
    pub fn qkv_multiscales() -> Vec<Vec<usize>> {
        vec![vec![], vec![], vec![], vec![5], vec![5], vec![5]]
    }
    pub fn upsample_block_type() -> String {
        "pixel_shuffle".into()
    }
    pub fn downsample_block_type() -> String {
        "pixel_unshuffle".into()
    }
    pub fn norm_types() -> PerStage<String> {
        PerStage::One("rms_norm".into())
    }
    pub fn act_fns() -> PerStage<String> {
        PerStage::One("silu".into())
    }
    pub fn yes() -> bool {
        true
    }
    pub fn conv_act_fn() -> String {
        "relu".into()
    }
    pub fn scaling_factor() -> f64 {
        1.0
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BlockType {
    Res,
    EfficientVit,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum NormType {
    Rms,
    Batch,
}

/// One stage of the encoder or decoder, with every per-stage field resolved.
#[derive(Debug, Clone)]
struct Stage {
    block: BlockType,
    channels: usize,
    layers: usize,
    multiscales: Vec<usize>,
    norm: NormType,
    act: Act,
}

/// The config with every field checked and resolved per stage.
#[derive(Debug, Clone)]
struct Resolved {
    encoder: Vec<Stage>,
    decoder: Vec<Stage>,
    /// `downsample_block_type == "pixel_unshuffle"` (else strided conv).
    unshuffle: bool,
    /// `upsample_block_type == "interpolate"` (else pixel shuffle).
    interpolate: bool,
    conv_act: Act,
}

/// Activations as diffusers' `get_activation` names them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Act {
    Fast(Unary),
    Mish,
}

impl Act {
    fn from_name(field: &str, name: &str) -> std::result::Result<Self, String> {
        Ok(match name {
            "silu" | "swish" => Act::Fast(Unary::Silu),
            "relu" => Act::Fast(Unary::Relu),
            // nn.GELU(): the exact erf form.
            "gelu" => Act::Fast(Unary::GeluErf),
            "mish" => Act::Mish,
            other => {
                return Err(format!(
                    "`{field}`: unsupported activation `{other}` (supported: silu, swish, relu, \
                     gelu, mish)"
                ))
            }
        })
    }

    fn forward(self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Act::Fast(u) => u.forward(x),
            // x * tanh(softplus(x)), as torch's mish.
            Act::Mish => x.mul(&(x.exp()? + 1.0)?.log()?.tanh()?),
        }
    }
}

impl DcAeConfig {
    // One argument per config field that is resolved per stage.
    #[allow(clippy::too_many_arguments)]
    fn stages(
        &self,
        side: &str,
        channels: &[usize],
        layers: &[usize],
        block_types: &PerStage<String>,
        multiscales: &[Vec<usize>],
        norms: Option<&PerStage<String>>,
        acts: Option<&PerStage<String>>,
    ) -> std::result::Result<Vec<Stage>, String> {
        let n = channels.len();
        if n == 0 {
            return Err(format!("`{side}_block_out_channels` is empty"));
        }
        if layers.len() != n {
            return Err(format!(
                "`{side}_layers_per_block` has {} entries, expected one per stage ({n})",
                layers.len()
            ));
        }
        if multiscales.len() != n {
            return Err(format!(
                "`{side}_qkv_multiscales` has {} entries, expected one per stage ({n})",
                multiscales.len()
            ));
        }
        let blocks = block_types.resolve(n, &format!("{side}_block_types"))?;
        // The encoder always uses rms_norm + silu; the decoder's are configurable.
        let norms = match norms {
            Some(v) => v.resolve(n, "decoder_norm_types")?,
            None => vec!["rms_norm".to_string(); n],
        };
        let acts = match acts {
            Some(v) => v.resolve(n, "decoder_act_fns")?,
            None => vec!["silu".to_string(); n],
        };
        let mut stages = Vec::with_capacity(n);
        for i in 0..n {
            let block = match blocks[i].as_str() {
                "ResBlock" => BlockType::Res,
                "EfficientViTBlock" => BlockType::EfficientVit,
                other => {
                    return Err(format!(
                        "`{side}_block_types[{i}]`: unsupported block type `{other}` \
                         (supported: ResBlock, EfficientViTBlock)"
                    ))
                }
            };
            let norm = match norms[i].as_str() {
                "rms_norm" => NormType::Rms,
                "batch_norm" => NormType::Batch,
                other => {
                    return Err(format!(
                        "`decoder_norm_types[{i}]`: unsupported norm type `{other}` \
                         (supported: rms_norm, batch_norm)"
                    ))
                }
            };
            let act = Act::from_name(&format!("{side}_act_fns[{i}]"), &acts[i])?;
            if channels[i] == 0 {
                return Err(format!("`{side}_block_out_channels[{i}]` is 0"));
            }
            if i > 0 && layers[i] == 0 {
                return Err(format!(
                    "`{side}_layers_per_block[{i}]` is 0: only the first stage may have no layers"
                ));
            }
            if i == 0 && layers[0] == 0 && n < 2 {
                return Err(format!(
                    "`{side}_layers_per_block[0]` is 0 but there is no second stage"
                ));
            }
            if block == BlockType::EfficientVit && layers[i] > 0 {
                if channels[i] < self.attention_head_dim {
                    return Err(format!(
                        "`{side}_block_out_channels[{i}]` = {} is smaller than \
                         `attention_head_dim` = {}: an EfficientViTBlock needs at least one head",
                        channels[i], self.attention_head_dim
                    ));
                }
                if let Some(k) = multiscales[i].iter().find(|k| **k % 2 == 0) {
                    return Err(format!(
                        "`{side}_qkv_multiscales[{i}]`: kernel size {k} is not odd"
                    ));
                }
            }
            stages.push(Stage {
                block,
                channels: channels[i],
                layers: layers[i],
                multiscales: multiscales[i].clone(),
                norm,
                act,
            });
        }
        Ok(stages)
    }

    /// Checks every field against what the architecture supports and resolves the per-stage
    /// lists. Errors name the field.
    fn resolve(&self) -> std::result::Result<Resolved, String> {
        if self.in_channels == 0 || self.latent_channels == 0 {
            return Err("`in_channels` and `latent_channels` must be positive".into());
        }
        if self.attention_head_dim == 0 {
            return Err("`attention_head_dim` must be positive".into());
        }
        let unshuffle = match self.downsample_block_type.as_str() {
            "pixel_unshuffle" => true,
            "conv" => false,
            other => {
                return Err(format!(
                    "`downsample_block_type`: unsupported `{other}` (supported: pixel_unshuffle, \
                     conv)"
                ))
            }
        };
        let interpolate = match self.upsample_block_type.as_str() {
            "pixel_shuffle" => false,
            "interpolate" => true,
            other => {
                return Err(format!(
                    "`upsample_block_type`: unsupported `{other}` (supported: pixel_shuffle, \
                     interpolate)"
                ))
            }
        };
        let encoder = self.stages(
            "encoder",
            &self.encoder_block_out_channels,
            &self.encoder_layers_per_block,
            &self.encoder_block_types,
            &self.encoder_qkv_multiscales,
            None,
            None,
        )?;
        let decoder = self.stages(
            "decoder",
            &self.decoder_block_out_channels,
            &self.decoder_layers_per_block,
            &self.decoder_block_types,
            &self.decoder_qkv_multiscales,
            Some(&self.decoder_norm_types),
            Some(&self.decoder_act_fns),
        )?;
        // Channel arithmetic of the down / up blocks and shortcuts (diffusers would fail on a
        // shape mismatch at run time).
        for (i, pair) in encoder.windows(2).enumerate() {
            let (cin, cout) = (pair[0].channels, pair[1].channels);
            if pair[0].layers > 0 && (unshuffle && cout % 4 != 0 || (cin * 4) % cout != 0) {
                return Err(format!(
                    "`encoder_block_out_channels`: no pixel-unshuffle shortcut from {cin} to \
                     {cout} channels (stage {i})"
                ));
            }
        }
        if encoder[0].layers == 0 && unshuffle && encoder[1].channels % 4 != 0 {
            return Err(format!(
                "`encoder_block_out_channels[1]` = {} is not divisible by 4 (conv_in downsamples \
                 by pixel unshuffle)",
                encoder[1].channels
            ));
        }
        for (i, pair) in decoder.windows(2).enumerate() {
            let (cout, cin) = (pair[0].channels, pair[1].channels);
            if pair[0].layers > 0 && (cout * 4) % cin != 0 {
                return Err(format!(
                    "`decoder_block_out_channels`: no pixel-shuffle shortcut from {cin} to \
                     {cout} channels (stage {i})"
                ));
            }
        }
        let enc_last = encoder[encoder.len() - 1].channels;
        if self.encoder_out_shortcut && enc_last % self.latent_channels != 0 {
            return Err(format!(
                "`encoder_out_shortcut`: {enc_last} channels do not average into {} latent channels",
                self.latent_channels
            ));
        }
        let dec_last = decoder[decoder.len() - 1].channels;
        if self.decoder_in_shortcut && dec_last % self.latent_channels != 0 {
            return Err(format!(
                "`decoder_in_shortcut`: {} latent channels do not repeat into {dec_last}",
                self.latent_channels
            ));
        }
        let conv_act = Act::from_name("decoder_conv_act_fn", &self.decoder_conv_act_fn)?;
        Ok(Resolved {
            encoder,
            decoder,
            unshuffle,
            interpolate,
            conv_act,
        })
    }

    /// Checks the invariants the architecture relies on.
    pub fn validate(&self) -> std::result::Result<(), String> {
        self.resolve().map(|_| ())
    }

    /// Spatial downsampling factor of the encoder.
    pub fn spatial_compression(&self) -> usize {
        1 << self.encoder_block_out_channels.len().saturating_sub(1)
    }
}

/// Norms over channels (the last dimension here), optionally adding a residual.
#[derive(Debug, Clone)]
enum Norm {
    Rms {
        weight: Tensor,
        bias: Tensor,
    },
    /// BatchNorm2d with running statistics, folded into `x * scale + shift`.
    Batch {
        scale: Tensor,
        shift: Tensor,
    },
}

const NORM_EPS: f64 = 1e-5;

impl Norm {
    fn load(kind: NormType, c: usize, vb: VarBuilder, ignored: &mut Vec<String>) -> Result<Self> {
        Ok(match kind {
            NormType::Rms => Norm::Rms {
                weight: vb.get(c, "weight")?,
                bias: vb.get(c, "bias")?,
            },
            NormType::Batch => {
                let weight = vb.get(c, "weight")?;
                let bias = vb.get(c, "bias")?;
                let mean = vb.get(c, "running_mean")?;
                let var = vb.get(c, "running_var")?;
                // The step counter only matters for training.
                ignored.push(format!("{}.num_batches_tracked", vb.prefix()));
                // As PyTorch's CPU inference kernel: alpha = weight / sqrt(var + eps),
                // beta = bias - mean * alpha.
                let scale = weight.div(&(var + NORM_EPS)?.sqrt()?)?;
                let shift = bias.sub(&mean.mul(&scale)?)?;
                Norm::Batch { scale, shift }
            }
        })
    }

    fn forward(&self, x: &Tensor, residual: Option<&Tensor>) -> Result<Tensor> {
        Ok(match self {
            Norm::Rms { weight, bias } => ops::rms_norm(x, weight, Some(bias), NORM_EPS, residual)?,
            Norm::Batch { scale, shift } => ops::channel_affine(x, scale, shift, residual)?,
        })
    }
}

fn load_conv(
    vb: &VarBuilder,
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    bias: bool,
) -> Result<Conv2d> {
    let w = vb.get((cout, cin, k, k), "weight")?;
    let b = if bias {
        Some(vb.get(cout, "bias")?)
    } else {
        None
    };
    Ok(Conv2d::from_torch(&w, b.as_ref(), stride)?)
}

/// A 1x1 convolution as a linear layer over channels.
fn load_pointwise(vb: &VarBuilder, cin: usize, cout: usize, bias: bool) -> Result<Linear> {
    let w = vb.get((cout, cin, 1, 1), "weight")?.reshape((cout, cin))?;
    let b = if bias {
        Some(vb.get(cout, "bias")?)
    } else {
        None
    };
    Ok(Linear::from_weights(w, b))
}

/// conv3x3 -> act -> conv3x3 (no bias) -> norm -> + x.
#[derive(Debug, Clone)]
struct ResBlock {
    conv1: Conv2d,
    conv2: Conv2d,
    norm: Norm,
    act: Act,
}

impl ResBlock {
    fn new(stage: &Stage, vb: VarBuilder, ignored: &mut Vec<String>) -> Result<Self> {
        let c = stage.channels;
        Ok(Self {
            conv1: load_conv(&vb.pp("conv1"), c, c, 3, 1, true)?,
            conv2: load_conv(&vb.pp("conv2"), c, c, 3, 1, false)?,
            norm: Norm::load(stage.norm, c, vb.pp("norm"), ignored)?,
            act: stage.act,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.act.forward(&self.conv1.forward(x)?)?;
        let h = self.conv2.forward(&h)?;
        self.norm.forward(&h, Some(x))
    }
}

/// One multi-scale branch: depthwise k x k over q, k, v, then a per-head 1x1.
#[derive(Debug, Clone)]
struct MultiscaleProjection {
    proj_in: DepthwiseConv2d,
    proj_out: GroupedPointwise,
}

/// diffusers' `SanaMultiscaleLinearAttention` (ReLU linear attention, residual) followed by
/// `GLUMBConv`.
#[derive(Debug, Clone)]
struct EfficientVitBlock {
    to_qkv: Linear,
    multiscale: Vec<MultiscaleProjection>,
    to_out: Linear,
    norm_out: Norm,
    head_dim: usize,
    conv_inverted: Linear,
    conv_depth: DepthwiseConv2d,
    conv_point: Linear,
    norm: Norm,
}

impl EfficientVitBlock {
    fn new(
        stage: &Stage,
        head_dim: usize,
        vb: VarBuilder,
        ignored: &mut Vec<String>,
    ) -> Result<Self> {
        let c = stage.channels;
        let heads = c / head_dim;
        let inner = heads * head_dim;
        let attn = vb.pp("attn");
        let to_qkv = Linear::concat_outputs(&[
            layers::linear(c, inner, false, attn.pp("to_q"))?,
            layers::linear(c, inner, false, attn.pp("to_k"))?,
            layers::linear(c, inner, false, attn.pp("to_v"))?,
        ])?;
        let mut multiscale = Vec::new();
        for (i, &k) in stage.multiscales.iter().enumerate() {
            let p = attn.pp("to_qkv_multiscale").pp(i);
            let w_in = p.pp("proj_in").get((3 * inner, 1, k, k), "weight")?;
            let w_out = p
                .pp("proj_out")
                .get((3 * inner, head_dim, 1, 1), "weight")?;
            multiscale.push(MultiscaleProjection {
                proj_in: DepthwiseConv2d::from_torch(&w_in, None)?,
                proj_out: GroupedPointwise::from_torch(&w_out, 3 * heads)?,
            });
        }
        let to_out = layers::linear(inner * (1 + multiscale.len()), c, false, attn.pp("to_out"))?;
        let norm_out = Norm::load(stage.norm, c, attn.pp("norm_out"), ignored)?;
        let glu = vb.pp("conv_out");
        let hidden = 4 * c;
        let w_depth = glu.pp("conv_depth").get((2 * hidden, 1, 3, 3), "weight")?;
        let b_depth = glu.pp("conv_depth").get(2 * hidden, "bias")?;
        Ok(Self {
            to_qkv,
            multiscale,
            to_out,
            norm_out,
            head_dim,
            conv_inverted: load_pointwise(&glu.pp("conv_inverted"), c, 2 * hidden, true)?,
            conv_depth: DepthwiseConv2d::from_torch(&w_depth, Some(&b_depth))?,
            conv_point: load_pointwise(&glu.pp("conv_point"), hidden, c, false)?,
            norm: Norm::load(NormType::Rms, c, glu.pp("norm"), ignored)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (_, h, w, _) = x.dims4()?;
        let qkv = self.to_qkv.forward(x)?;
        let qkv = if self.multiscale.is_empty() {
            qkv
        } else {
            let mut parts = vec![qkv.clone()];
            for m in &self.multiscale {
                parts.push(m.proj_out.forward(&m.proj_in.forward(&qkv)?)?);
            }
            Tensor::cat(&parts, 3)?
        };
        // diffusers switches to quadratic attention when the map has no more pixels than a
        // head has channels.
        let linear = h * w > self.head_dim;
        let att = sana_attention(&qkv, self.head_dim, linear)?;
        let x = self
            .norm_out
            .forward(&self.to_out.forward(&att)?, Some(x))?;
        // GLUMBConv.
        let g = Unary::Silu.forward(&self.conv_inverted.forward(&x)?)?;
        let g = ops::glu_silu(&self.conv_depth.forward(&g)?)?;
        self.norm.forward(&self.conv_point.forward(&g)?, Some(&x))
    }
}

#[derive(Debug, Clone)]
enum Block {
    Res(ResBlock),
    EfficientVit(Box<EfficientVitBlock>),
}

impl Block {
    fn new(
        stage: &Stage,
        head_dim: usize,
        vb: VarBuilder,
        ignored: &mut Vec<String>,
    ) -> Result<Self> {
        Ok(match stage.block {
            BlockType::Res => Block::Res(ResBlock::new(stage, vb, ignored)?),
            BlockType::EfficientVit => Block::EfficientVit(Box::new(EfficientVitBlock::new(
                stage, head_dim, vb, ignored,
            )?)),
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Block::Res(b) => b.forward(x),
            Block::EfficientVit(b) => b.forward(x),
        }
    }
}

/// `DCDownBlock2d`: conv (then pixel unshuffle, or a strided conv), plus the channel-averaged
/// pixel-unshuffle shortcut.
#[derive(Debug, Clone)]
struct DownBlock {
    conv: Conv2d,
    unshuffle: bool,
    /// Group size of the shortcut's channel mean.
    shortcut: Option<usize>,
}

impl DownBlock {
    fn new(
        cin: usize,
        cout: usize,
        unshuffle: bool,
        shortcut: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let (conv_out, stride) = if unshuffle { (cout / 4, 1) } else { (cout, 2) };
        Ok(Self {
            conv: load_conv(&vb.pp("conv"), cin, conv_out, 3, stride, true)?,
            unshuffle,
            shortcut: shortcut.then_some(cin * 4 / cout),
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.conv.forward(x)?;
        let y = if self.unshuffle {
            conv::pixel_unshuffle(&y, 2)?
        } else {
            y
        };
        Ok(match self.shortcut {
            Some(g) => ops::add(
                &y,
                &conv::channel_group_mean(&conv::pixel_unshuffle(x, 2)?, g)?,
            )?,
            None => y,
        })
    }
}

/// `DCUpBlock2d`: conv then pixel shuffle (or nearest x2 then conv), plus the
/// repeat-interleave pixel-shuffle shortcut.
#[derive(Debug, Clone)]
struct UpBlock {
    conv: Conv2d,
    interpolate: bool,
    /// Channel repeats of the shortcut.
    shortcut: Option<usize>,
}

impl UpBlock {
    fn new(
        cin: usize,
        cout: usize,
        interpolate: bool,
        shortcut: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let conv_out = if interpolate { cout } else { cout * 4 };
        Ok(Self {
            conv: load_conv(&vb.pp("conv"), cin, conv_out, 3, 1, true)?,
            interpolate,
            shortcut: shortcut.then_some(cout * 4 / cin),
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = if self.interpolate {
            self.conv.forward(&upsample_nearest2x(x)?)?
        } else {
            conv::pixel_shuffle(&self.conv.forward(x)?, 2)?
        };
        Ok(match self.shortcut {
            Some(r) => ops::add(
                &y,
                &conv::pixel_shuffle(&conv::channel_repeat_interleave(x, r)?, 2)?,
            )?,
            None => y,
        })
    }
}

/// `F.interpolate(scale_factor=2, mode="nearest")` on channel-last data.
fn upsample_nearest2x(x: &Tensor) -> Result<Tensor> {
    let (n, h, w, c) = x.dims4()?;
    Ok(x.reshape((n, h, 1, w, 1, c))?
        .broadcast_as((n, h, 2, w, 2, c))?
        .contiguous()?
        .reshape((n, 2 * h, 2 * w, c))?)
}

/// The input convolution of the encoder / output convolution of the decoder: a plain 3x3
/// when the first stage has layers, else a down / up block straight to the second stage.
#[derive(Debug, Clone)]
enum EdgeConv {
    Plain(Conv2d),
    Down(DownBlock),
    Up(UpBlock),
}

impl EdgeConv {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            EdgeConv::Plain(c) => Ok(c.forward(x)?),
            EdgeConv::Down(b) => b.forward(x),
            EdgeConv::Up(b) => b.forward(x),
        }
    }
}

#[derive(Debug, Clone)]
enum Layer {
    Block(Block),
    Down(DownBlock),
    Up(UpBlock),
}

impl Layer {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Layer::Block(b) => b.forward(x),
            Layer::Down(b) => b.forward(x),
            Layer::Up(b) => b.forward(x),
        }
    }
}

#[derive(Debug, Clone)]
struct Encoder {
    conv_in: EdgeConv,
    /// Stage by stage, in order of application.
    layers: Vec<Layer>,
    conv_out: Conv2d,
    out_shortcut_group: Option<usize>,
}

impl Encoder {
    fn new(
        cfg: &DcAeConfig,
        r: &Resolved,
        vb: VarBuilder,
        ignored: &mut Vec<String>,
    ) -> Result<Self> {
        let st = &r.encoder;
        let conv_in = if st[0].layers > 0 {
            EdgeConv::Plain(load_conv(
                &vb.pp("conv_in"),
                cfg.in_channels,
                st[0].channels,
                3,
                1,
                true,
            )?)
        } else {
            EdgeConv::Down(DownBlock::new(
                cfg.in_channels,
                st[1].channels,
                r.unshuffle,
                false,
                vb.pp("conv_in"),
            )?)
        };
        let mut layers = Vec::new();
        for (i, stage) in st.iter().enumerate() {
            let vb_stage = vb.pp("down_blocks").pp(i);
            for j in 0..stage.layers {
                let block = Block::new(stage, cfg.attention_head_dim, vb_stage.pp(j), ignored)?;
                layers.push(Layer::Block(block));
            }
            if i + 1 < st.len() && stage.layers > 0 {
                layers.push(Layer::Down(DownBlock::new(
                    stage.channels,
                    st[i + 1].channels,
                    r.unshuffle,
                    true,
                    vb_stage.pp(stage.layers),
                )?));
            }
        }
        let last = st[st.len() - 1].channels;
        Ok(Self {
            conv_in,
            layers,
            conv_out: load_conv(&vb.pp("conv_out"), last, cfg.latent_channels, 3, 1, true)?,
            out_shortcut_group: cfg
                .encoder_out_shortcut
                .then_some(last / cfg.latent_channels),
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = self.conv_in.forward(x)?;
        for layer in &self.layers {
            h = layer.forward(&h)?;
        }
        let out = self.conv_out.forward(&h)?;
        Ok(match self.out_shortcut_group {
            Some(g) => ops::add(&out, &conv::channel_group_mean(&h, g)?)?,
            None => out,
        })
    }
}

#[derive(Debug, Clone)]
struct Decoder {
    conv_in: Conv2d,
    in_shortcut_repeats: Option<usize>,
    /// Stage by stage, in order of application (deepest stage first).
    layers: Vec<Layer>,
    norm_out: Norm,
    conv_act: Act,
    conv_out: EdgeConv,
}

impl Decoder {
    fn new(
        cfg: &DcAeConfig,
        r: &Resolved,
        vb: VarBuilder,
        ignored: &mut Vec<String>,
    ) -> Result<Self> {
        let st = &r.decoder;
        let n = st.len();
        let last = st[n - 1].channels;
        let conv_in = load_conv(&vb.pp("conv_in"), cfg.latent_channels, last, 3, 1, true)?;
        let mut layers = Vec::new();
        for i in (0..n).rev() {
            let stage = &st[i];
            let vb_stage = vb.pp("up_blocks").pp(i);
            let mut index = 0;
            if i + 1 < n && stage.layers > 0 {
                layers.push(Layer::Up(UpBlock::new(
                    st[i + 1].channels,
                    stage.channels,
                    r.interpolate,
                    true,
                    vb_stage.pp(0),
                )?));
                index = 1;
            }
            for j in 0..stage.layers {
                let block = Block::new(
                    stage,
                    cfg.attention_head_dim,
                    vb_stage.pp(index + j),
                    ignored,
                )?;
                layers.push(Layer::Block(block));
            }
        }
        let channels = if st[0].layers > 0 {
            st[0].channels
        } else {
            st[1].channels
        };
        let conv_out = if st[0].layers > 0 {
            EdgeConv::Plain(load_conv(
                &vb.pp("conv_out"),
                channels,
                cfg.in_channels,
                3,
                1,
                true,
            )?)
        } else {
            EdgeConv::Up(UpBlock::new(
                channels,
                cfg.in_channels,
                r.interpolate,
                false,
                vb.pp("conv_out"),
            )?)
        };
        Ok(Self {
            conv_in,
            in_shortcut_repeats: cfg
                .decoder_in_shortcut
                .then_some(last / cfg.latent_channels),
            layers,
            norm_out: Norm::load(NormType::Rms, channels, vb.pp("norm_out"), ignored)?,
            conv_act: r.conv_act,
            conv_out,
        })
    }

    fn forward(&self, z: &Tensor) -> Result<Tensor> {
        let h = self.conv_in.forward(z)?;
        let mut h = match self.in_shortcut_repeats {
            Some(r) => ops::add(&h, &conv::channel_repeat_interleave(z, r)?)?,
            None => h,
        };
        for layer in &self.layers {
            h = layer.forward(&h)?;
        }
        let h = self.conv_act.forward(&self.norm_out.forward(&h, None)?)?;
        self.conv_out.forward(&h)
    }
}

/// diffusers' `AutoencoderDC`: encoder and decoder.
#[derive(Debug, Clone)]
pub struct DcAe {
    cfg: DcAeConfig,
    encoder: Encoder,
    decoder: Decoder,
}

impl DcAe {
    /// Builds the model; returns it with the checkpoint tensors it reads but does not need
    /// (BatchNorm step counters), for [`crate::checkpoint::Checkpoint::finish`].
    pub fn new(cfg: &DcAeConfig, vb: VarBuilder) -> Result<(Self, Vec<String>)> {
        let resolved = cfg.resolve().map_err(Error::invalid)?;
        let mut ignored = Vec::new();
        let encoder = Encoder::new(cfg, &resolved, vb.pp("encoder"), &mut ignored)?;
        let decoder = Decoder::new(cfg, &resolved, vb.pp("decoder"), &mut ignored)?;
        Ok((
            Self {
                cfg: cfg.clone(),
                encoder,
                decoder,
            },
            ignored,
        ))
    }

    pub fn config(&self) -> &DcAeConfig {
        &self.cfg
    }

    /// The latent scale used by diffusion models (`z * scaling_factor`); not applied by
    /// [`DcAe::encode`] / [`DcAe::decode`].
    pub fn scaling_factor(&self) -> f64 {
        self.cfg.scaling_factor
    }

    /// Latents `[N, c, h, w]` to the tokens a diffusion model reads: `[N, h * w, c]`, row-major
    /// over the grid, times the scaling factor.
    pub fn latent_to_tokens(&self, latent: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = latent.dims4()?;
        Ok((latent.reshape((n, c, h * w))?.transpose(1, 2)? * self.scaling_factor())?)
    }

    /// The inverse of [`DcAe::latent_to_tokens`]: tokens `[N, h * w, c]` on a `(h, w)` grid to
    /// contiguous latents `[N, c, h, w]`.
    pub fn tokens_to_latent(&self, tokens: &Tensor, (h, w): (usize, usize)) -> Result<Tensor> {
        let (n, _, c) = tokens.dims3()?;
        let latent = (tokens.transpose(1, 2)?.reshape((n, c, h, w))? / self.scaling_factor())?;
        Ok(latent.contiguous()?)
    }

    pub fn check_input_size(&self, height: usize, width: usize) -> Result<()> {
        let f = self.cfg.spatial_compression();
        if height == 0 || width == 0 || !height.is_multiple_of(f) || !width.is_multiple_of(f) {
            return Err(Error::invalid(format!(
                "{height}x{width} is not a multiple of the encoder's downsampling factor {f}"
            )));
        }
        Ok(())
    }

    /// `encode(x).latent`: images `[N, C, H, W]` in [-1, 1] -> `[N, latent, H/f, W/f]`.
    pub fn encode(&self, x: &Tensor) -> Result<Tensor> {
        let (_, c, h, w) = x.dims4()?;
        if c != self.cfg.in_channels {
            return Err(Error::internal(format!(
                "input has {c} channels, the encoder expects {}",
                self.cfg.in_channels
            )));
        }
        self.check_input_size(h, w)?;
        let x = x.permute((0, 2, 3, 1))?.contiguous()?;
        let z = self.encoder.forward(&x)?;
        Ok(z.permute((0, 3, 1, 2))?.contiguous()?)
    }

    /// `decode(z).sample`: latents `[N, latent, h, w]` -> images `[N, C, H, W]` (unclipped).
    pub fn decode(&self, z: &Tensor) -> Result<Tensor> {
        let (_, c, _, _) = z.dims4()?;
        if c != self.cfg.latent_channels {
            return Err(Error::internal(format!(
                "latent has {c} channels, the decoder expects {}",
                self.cfg.latent_channels
            )));
        }
        let z = z.permute((0, 2, 3, 1))?.contiguous()?;
        let x = self.decoder.forward(&z)?;
        Ok(x.permute((0, 3, 1, 2))?.contiguous()?)
    }
}

/// Multi-scale ReLU attention of diffusers' `SanaMultiscaleAttnProcessor2_0` on channel-last
/// `qkv` `[N, H, W, heads * 3 * d]`, where each run of `3 d` channels is one head's
/// `[q | k | v]`. Returns `[N, H, W, heads * d]`.
///
/// Linear form: `(relu(q) (relu(k)^T [v, 1])) `, divided by its last column + 1e-15.
/// Quadratic form (small maps): scores `relu(k)^T relu(q)` normalised over keys (+ 1e-15).
pub fn sana_attention(qkv: &Tensor, head_dim: usize, linear: bool) -> Result<Tensor> {
    let (_, _, _, ctot) = qkv.dims4()?;
    if head_dim == 0 || ctot % (3 * head_dim) != 0 {
        return Err(Error::invalid(format!(
            "attention: {ctot} channels are not whole heads of 3 x {head_dim}"
        )));
    }
    let fast = qkv.device().is_cpu() && qkv.dtype() == candle_core::DType::F32 && !qkv.track_op();
    if fast {
        Ok(qkv
            .contiguous()?
            .apply_op1_no_bwd(&SanaAttentionOp { head_dim, linear })?)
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
    Ok(out
        .reshape((b, heads * d, n))?
        .transpose(1, 2)?
        .reshape((b, h, w, heads * d))?
        .contiguous()?)
}

struct SanaAttentionOp {
    head_dim: usize,
    linear: bool,
}

/// A raw pointer handed to rayon tasks that write disjoint columns of the output.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: every task writes a disjoint set of output elements.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// A method call, so that closures capture the whole (Send) wrapper, not its field.
    fn get(self) -> *mut f32 {
        self.0
    }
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
        let dst = OutPtr(out.as_mut_ptr());
        let linear = self.linear;
        (0..b * heads).into_par_iter().for_each(|task| {
            let (bi, hi) = (task / heads, task % heads);
            let base = &x[bi * n * ctot..(bi + 1) * n * ctot];
            let col = hi * 3 * d;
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
            let write = |p: usize, i: usize, value: f32| {
                // SAFETY: (bi, p, hi * d + i) is written by this task only.
                unsafe { *dst.get().add((bi * n + p) * cout + hi * d + i) = value };
            };
            if linear {
                // kv[i][j] = sum_p v[p][i] k[p][j], i in 0..=d (the last row sums k).
                let mut kv = vec![0f32; (d + 1) * d];
                let mut o = vec![0f32; n * (d + 1)];
                // SAFETY: all buffers are local, contiguous and sized as the strides imply.
                unsafe {
                    gemm::gemm(
                        d + 1,
                        d,
                        n,
                        kv.as_mut_ptr(),
                        1,
                        d as isize,
                        false,
                        v.as_ptr(),
                        (d + 1) as isize,
                        1,
                        k.as_ptr(),
                        1,
                        d as isize,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                    // o[p][i] = sum_j q[p][j] kv[i][j]
                    gemm::gemm(
                        n,
                        d + 1,
                        d,
                        o.as_mut_ptr(),
                        1,
                        (d + 1) as isize,
                        false,
                        q.as_ptr(),
                        1,
                        d as isize,
                        kv.as_ptr(),
                        d as isize,
                        1,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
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
            } else {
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
        });
        Ok((
            candle_core::CpuStorage::F32(out),
            candle_core::Shape::from_dims(&[b, h, w, cout]),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::max_abs_diff;
    use candle_core::{DType, Device};

    #[test]
    fn attention_kernel_matches_reference() {
        for (h, w, linear) in [(3, 5, true), (2, 2, false), (1, 3, false)] {
            let d = 4;
            let qkv = Tensor::randn(0f32, 1.0, (2, h, w, 3 * 3 * d), &Device::Cpu).unwrap();
            let fast = sana_attention(&qkv, d, linear).unwrap();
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

    #[test]
    fn config_errors_name_the_field() {
        let cfg: DcAeConfig = serde_json::from_value(serde_json::json!({
            "encoder_block_types": ["ResBlock", "ResBlock", "ResBlock", "Bogus", "ResBlock", "ResBlock"]
        }))
        .unwrap();
        let err = cfg.validate().unwrap_err();
        assert!(
            err.contains("encoder_block_types[3]") && err.contains("`Bogus`"),
            "{err}"
        );
        let cfg: DcAeConfig =
            serde_json::from_value(serde_json::json!({"downsample_block_type": "avgpool"}))
                .unwrap();
        assert!(cfg
            .validate()
            .unwrap_err()
            .contains("downsample_block_type"));
        let cfg: DcAeConfig =
            serde_json::from_value(serde_json::json!({"decoder_norm_types": "layer_norm"}))
                .unwrap();
        assert!(cfg
            .validate()
            .unwrap_err()
            .contains("decoder_norm_types[0]"));
        let cfg: DcAeConfig = serde_json::from_value(serde_json::json!({})).unwrap();
        assert!(cfg.validate().is_ok());
    }
}
