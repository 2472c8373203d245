//! The encoder and decoder of DC-AE and their blocks (ResBlock, EfficientViT with Sana's
//! multi-scale linear attention, down / up blocks), on channel-last activations.

use crate::vars::Vars;
use candle_core::{Module, Tensor};

use crate::layers::{self, Linear};
use unidwm_core::error::Result;
use unidwm_kernels::conv::{self, Conv2d, DepthwiseConv2d, GroupedPointwise};
use unidwm_kernels::ops::{self, Unary};

use super::config::*;
use unidwm_kernels::ops::sana_attention;

/// Norms over channels (the last dimension here), optionally adding a residual.
#[derive(Debug, Clone)]
pub(super) enum Norm {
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

pub(super) const NORM_EPS: f64 = 1e-5;

impl Norm {
    pub(super) fn load(
        kind: NormType,
        c: usize,
        vb: Vars,
        ignored: &mut Vec<String>,
    ) -> Result<Self> {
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

    pub(super) fn forward(&self, x: &Tensor, residual: Option<&Tensor>) -> Result<Tensor> {
        Ok(match self {
            Norm::Rms { weight, bias } => ops::rms_norm(x, weight, Some(bias), NORM_EPS, residual)?,
            Norm::Batch { scale, shift } => ops::channel_affine(x, scale, shift, residual)?,
        })
    }
}

pub(super) fn load_conv(
    vb: &Vars,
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
    Ok(Conv2d::from_torch(&w, b.as_ref(), stride, vb.compute())?)
}

/// A 1x1 convolution as a linear layer over channels (in f32 under int8, which quantises
/// linear layers only, as PyTorch's dynamic quantisation leaves `Conv2d`).
pub(super) fn load_pointwise(vb: &Vars, cin: usize, cout: usize, bias: bool) -> Result<Linear> {
    let w = vb.get((cout, cin, 1, 1), "weight")?.reshape((cout, cin))?;
    let b = if bias {
        Some(vb.get(cout, "bias")?)
    } else {
        None
    };
    Ok(Linear::from_weights(w, b, vb.compute().unquantized()))
}

/// conv3x3 -> act -> conv3x3 (no bias) -> norm -> + x.
#[derive(Debug, Clone)]
pub(super) struct ResBlock {
    conv1: Conv2d,
    conv2: Conv2d,
    norm: Norm,
    act: Act,
}

impl ResBlock {
    pub(super) fn new(stage: &Stage, vb: Vars, ignored: &mut Vec<String>) -> Result<Self> {
        let c = stage.channels;
        Ok(Self {
            conv1: load_conv(&vb.pp("conv1"), c, c, 3, 1, true)?,
            conv2: load_conv(&vb.pp("conv2"), c, c, 3, 1, false)?,
            norm: Norm::load(stage.norm, c, vb.pp("norm"), ignored)?,
            act: stage.act,
        })
    }

    pub(super) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.act.forward(&self.conv1.forward(x)?)?;
        let h = self.conv2.forward(&h)?;
        self.norm.forward(&h, Some(x))
    }
}

/// One multi-scale branch: depthwise k x k over q, k, v, then a per-head 1x1.
#[derive(Debug, Clone)]
pub(super) struct MultiscaleProjection {
    proj_in: DepthwiseConv2d,
    proj_out: GroupedPointwise,
}

/// diffusers' `SanaMultiscaleLinearAttention` (ReLU linear attention, residual) followed by
/// `GLUMBConv`.
#[derive(Debug, Clone)]
pub(super) struct EfficientVitBlock {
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
    pub(super) fn new(
        stage: &Stage,
        head_dim: usize,
        vb: Vars,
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
                proj_out: GroupedPointwise::from_torch(&w_out, 3 * heads, vb.compute())?,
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

    pub(super) fn forward(&self, x: &Tensor) -> Result<Tensor> {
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
        let att = sana_attention(&qkv, self.head_dim, linear, self.to_qkv.compute())?;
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
pub(super) enum Block {
    Res(ResBlock),
    EfficientVit(Box<EfficientVitBlock>),
}

impl Block {
    pub(super) fn new(
        stage: &Stage,
        head_dim: usize,
        vb: Vars,
        ignored: &mut Vec<String>,
    ) -> Result<Self> {
        Ok(match stage.block {
            BlockType::Res => Block::Res(ResBlock::new(stage, vb, ignored)?),
            BlockType::EfficientVit => Block::EfficientVit(Box::new(EfficientVitBlock::new(
                stage, head_dim, vb, ignored,
            )?)),
        })
    }

    pub(super) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Block::Res(b) => b.forward(x),
            Block::EfficientVit(b) => b.forward(x),
        }
    }
}

/// `DCDownBlock2d`: conv (then pixel unshuffle, or a strided conv), plus the channel-averaged
/// pixel-unshuffle shortcut.
#[derive(Debug, Clone)]
pub(super) struct DownBlock {
    conv: Conv2d,
    unshuffle: bool,
    /// Group size of the shortcut's channel mean.
    shortcut: Option<usize>,
}

impl DownBlock {
    pub(super) fn new(
        cin: usize,
        cout: usize,
        unshuffle: bool,
        shortcut: bool,
        vb: Vars,
    ) -> Result<Self> {
        let (conv_out, stride) = if unshuffle { (cout / 4, 1) } else { (cout, 2) };
        Ok(Self {
            conv: load_conv(&vb.pp("conv"), cin, conv_out, 3, stride, true)?,
            unshuffle,
            shortcut: shortcut.then_some(cin * 4 / cout),
        })
    }

    pub(super) fn forward(&self, x: &Tensor) -> Result<Tensor> {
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
pub(super) struct UpBlock {
    conv: Conv2d,
    interpolate: bool,
    /// Channel repeats of the shortcut.
    shortcut: Option<usize>,
}

impl UpBlock {
    pub(super) fn new(
        cin: usize,
        cout: usize,
        interpolate: bool,
        shortcut: bool,
        vb: Vars,
    ) -> Result<Self> {
        let conv_out = if interpolate { cout } else { cout * 4 };
        Ok(Self {
            conv: load_conv(&vb.pp("conv"), cin, conv_out, 3, 1, true)?,
            interpolate,
            shortcut: shortcut.then_some(cout * 4 / cin),
        })
    }

    pub(super) fn forward(&self, x: &Tensor) -> Result<Tensor> {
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
pub(super) fn upsample_nearest2x(x: &Tensor) -> Result<Tensor> {
    let (n, h, w, c) = x.dims4()?;
    Ok(x.reshape((n, h, 1, w, 1, c))?
        .broadcast_as((n, h, 2, w, 2, c))?
        .contiguous()?
        .reshape((n, 2 * h, 2 * w, c))?)
}

/// The input convolution of the encoder / output convolution of the decoder: a plain 3x3
/// when the first stage has layers, else a down / up block straight to the second stage.
#[derive(Debug, Clone)]
pub(super) enum EdgeConv {
    Plain(Conv2d),
    Down(DownBlock),
    Up(UpBlock),
}

impl EdgeConv {
    pub(super) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            EdgeConv::Plain(c) => Ok(c.forward(x)?),
            EdgeConv::Down(b) => b.forward(x),
            EdgeConv::Up(b) => b.forward(x),
        }
    }
}

#[derive(Debug, Clone)]
pub(super) enum Layer {
    Block(Block),
    Down(DownBlock),
    Up(UpBlock),
}

impl Layer {
    pub(super) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Layer::Block(b) => b.forward(x),
            Layer::Down(b) => b.forward(x),
            Layer::Up(b) => b.forward(x),
        }
    }
}

#[derive(Debug, Clone)]
pub(super) struct Encoder {
    conv_in: EdgeConv,
    /// Stage by stage, in order of application.
    layers: Vec<Layer>,
    conv_out: Conv2d,
    out_shortcut_group: Option<usize>,
}

impl Encoder {
    pub(super) fn new(
        cfg: &DcAeConfig,
        r: &Resolved,
        vb: Vars,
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

    pub(super) fn forward(&self, x: &Tensor) -> Result<Tensor> {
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
pub(super) struct Decoder {
    conv_in: Conv2d,
    in_shortcut_repeats: Option<usize>,
    /// Stage by stage, in order of application (deepest stage first).
    layers: Vec<Layer>,
    norm_out: Norm,
    conv_act: Act,
    conv_out: EdgeConv,
}

impl Decoder {
    pub(super) fn new(
        cfg: &DcAeConfig,
        resolved: &Resolved,
        vb: Vars,
        ignored: &mut Vec<String>,
    ) -> Result<Self> {
        let st = &resolved.decoder;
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
                    resolved.interpolate,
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
                resolved.interpolate,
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
            conv_act: resolved.conv_act,
            conv_out,
        })
    }

    pub(super) fn forward(&self, z: &Tensor) -> Result<Tensor> {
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
