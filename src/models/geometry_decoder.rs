//! Geometry decoder: a VGGT-style DPT head on the latent z. Four transformer blocks over each
//! frame's tokens give the four feature levels that VGGT takes from its aggregator (z alone must
//! suffice, because predicted future frames have no encoder intermediates). Each level is
//! normalised, projected by a 1x1 convolution and resized (x4, x2, x1, /2); RefineNet fusion
//! merges them coarse to fine; the head upsamples to the input resolution and outputs depth
//! and a camera-frame point map with their aleatoric confidences, using VGGT's activations:
//! depth `exp`, points `inv_log` (`sign(x) (e^|x| - 1)`), confidences `1 + exp`.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::conv::resize_bilinear_align_corners;
use crate::error::{Error, Result};
use crate::models::blocks::{self, Block, NORM_EPS};
use crate::models::layers::{self, Conv2d, ConvSpec, LayerNorm, Linear};
use crate::ops::{self, Unary};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeometryDecoderConfig {
    pub latent_dim: usize,
    pub width: usize,
    pub heads: usize,
    pub mlp_ratio: f64,
    /// DPT fusion channels (VGGT: 256).
    pub features: usize,
    /// Channels of the four levels after projection (VGGT: 256, 512, 1024, 1024).
    pub out_channels: [usize; 4],
    /// Channels of the last convolution before the outputs (VGGT: 32).
    pub head_hidden: usize,
}

impl GeometryDecoderConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        blocks::check_heads("geometry_decoder", self.width, self.heads)?;
        if self.features < 2 || !self.features.is_multiple_of(2) || !self.width.is_multiple_of(2) {
            return Err("geometry_decoder: features and width must be even".into());
        }
        Ok(())
    }
}

/// Per-pixel geometry for `[B, n]` frames at the input resolution.
pub struct Geometry {
    /// `[B, n, H, W]`, metres along the optical axis.
    pub depth: Tensor,
    pub depth_conf: Tensor,
    /// `[B, n, H, W, 3]`, camera frame.
    pub points: Tensor,
    pub points_conf: Tensor,
}

struct ResidualConvUnit {
    conv1: Conv2d,
    conv2: Conv2d,
}

impl ResidualConvUnit {
    fn new(f: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            conv1: Conv2d::new(f, f, ConvSpec::same(3), vb.pp("conv1"))?,
            conv2: Conv2d::new(f, f, ConvSpec::same(3), vb.pp("conv2"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.conv1.forward(&Unary::Relu.forward(x)?)?;
        let h = self.conv2.forward(&Unary::Relu.forward(&h)?)?;
        Ok(ops::add(&h, x)?)
    }
}

/// RefineNet fusion block: `rcu2(x + rcu1(skip))`, upsampled, then a 1x1 convolution.
struct Fusion {
    rcu1: Option<ResidualConvUnit>,
    rcu2: ResidualConvUnit,
    out_conv: Conv2d,
}

impl Fusion {
    fn new(f: usize, has_skip: bool, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            rcu1: if has_skip {
                Some(ResidualConvUnit::new(f, vb.pp("resConfUnit1"))?)
            } else {
                None
            },
            rcu2: ResidualConvUnit::new(f, vb.pp("resConfUnit2"))?,
            out_conv: Conv2d::new(f, f, ConvSpec::same(1), vb.pp("out_conv"))?,
        })
    }

    fn forward(&self, x: &Tensor, skip: Option<&Tensor>, size: (usize, usize)) -> Result<Tensor> {
        let mut out = x.clone();
        if let (Some(rcu1), Some(skip)) = (&self.rcu1, skip) {
            out = ops::add(&out, &rcu1.forward(skip)?)?;
        }
        let out = self.rcu2.forward(&out)?;
        let out = resize_bilinear_align_corners(&out, size.0, size.1)?;
        self.out_conv.forward(&out)
    }
}

struct OutputHead {
    conv1: Conv2d,
    conv2: Conv2d,
}

impl OutputHead {
    fn new(in_ch: usize, hidden: usize, out: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            conv1: Conv2d::new(in_ch, hidden, ConvSpec::same(3), vb.pp("conv1"))?,
            conv2: Conv2d::new(hidden, out, ConvSpec::same(1), vb.pp("conv2"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let t = std::time::Instant::now();
        let a = self.conv1.forward(x)?;
        let t1 = t.elapsed().as_secs_f64()*1e3;
        let b = Unary::Relu.forward(&a)?;
        let t2 = t.elapsed().as_secs_f64()*1e3;
        let c = self.conv2.forward(&b);
        eprintln!("HEAD conv1 {t1:.1} relu {t2:.1} conv2 {:.1} {:?}", t.elapsed().as_secs_f64()*1e3, x.dims());
        c
    }
}

pub struct GeometryDecoder {
    cfg: GeometryDecoderConfig,
    in_proj: Linear,
    blocks: Vec<Block>,
    norms: Vec<LayerNorm>,
    projects: Vec<Conv2d>,
    resize: [Option<Conv2d>; 4],
    layer_rn: Vec<Conv2d>,
    refinenet: Vec<Fusion>,
    output_conv1: Conv2d,
    depth_head: OutputHead,
    point_head: OutputHead,
}

/// `1 + exp(x)`.
fn expp1(x: &Tensor) -> Result<Tensor> {
    Ok((x.exp()? + 1.0)?)
}

/// `sign(x) (exp(|x|) - 1)`.
fn inv_log(x: &Tensor) -> Result<Tensor> {
    Ok(x.sign()?.mul(&(x.abs()?.exp()? - 1.0)?)?)
}

impl GeometryDecoder {
    pub fn new(cfg: &GeometryDecoderConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(Error::invalid)?;
        let (d, f, oc) = (cfg.width, cfg.features, cfg.out_channels);
        let blocks = (0..4)
            .map(|i| Block::new(d, cfg.heads, cfg.mlp_ratio, vb.pp(format!("blocks.{i}"))))
            .collect::<Result<_>>()?;
        let norms = (0..4)
            .map(|i| LayerNorm::new(d, NORM_EPS, vb.pp(format!("norm.{i}"))))
            .collect::<Result<_>>()?;
        let projects = (0..4)
            .map(|i| Conv2d::new(d, oc[i], ConvSpec::same(1), vb.pp(format!("projects.{i}"))))
            .collect::<Result<_>>()?;
        let up = |k: usize, i: usize| {
            let spec = ConvSpec {
                kernel: k,
                stride: k,
                padding: 0,
                bias: true,
                transposed: true,
            };
            Conv2d::new(oc[i], oc[i], spec, vb.pp(format!("resize_layers.{i}")))
        };
        let down = ConvSpec {
            kernel: 3,
            stride: 2,
            padding: 1,
            bias: true,
            transposed: false,
        };
        let resize = [
            Some(up(4, 0)?),
            Some(up(2, 1)?),
            None,
            Some(Conv2d::new(oc[3], oc[3], down, vb.pp("resize_layers.3"))?),
        ];
        let no_bias = ConvSpec {
            bias: false,
            ..ConvSpec::same(3)
        };
        let layer_rn = (0..4)
            .map(|i| {
                Conv2d::new(
                    oc[i],
                    f,
                    no_bias,
                    vb.pp(format!("scratch.layer{}_rn", i + 1)),
                )
            })
            .collect::<Result<_>>()?;
        // refinenet1..4; the coarsest (4) has no skip input.
        let refinenet = (0..4)
            .map(|i| Fusion::new(f, i != 3, vb.pp(format!("scratch.refinenet{}", i + 1))))
            .collect::<Result<_>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            in_proj: layers::linear(cfg.latent_dim, d, true, vb.pp("in_proj"))?,
            blocks,
            norms,
            projects,
            resize,
            layer_rn,
            refinenet,
            output_conv1: Conv2d::new(f, f / 2, ConvSpec::same(3), vb.pp("scratch.output_conv1"))?,
            depth_head: OutputHead::new(f / 2, cfg.head_hidden, 2, vb.pp("depth_head"))?,
            point_head: OutputHead::new(f / 2, cfg.head_hidden, 4, vb.pp("point_head"))?,
        })
    }

    /// `z`: `[B, n, T, c]` with `T = gh * gw + 1` (patch tokens row-major, ego token last);
    /// returns geometry at `out_size` = `(H, W)`.
    pub fn forward(
        &self,
        z: &Tensor,
        grid: (usize, usize),
        out_size: (usize, usize),
    ) -> Result<Geometry> {
        let (b, n, t, _) = z.dims4()?;
        let (gh, gw) = grid;
        if t != gh * gw + 1 {
            return Err(Error::invalid(format!(
                "geometry decoder: {t} tokens per frame do not match a {gh}x{gw} grid plus the ego token"
            )));
        }
        let d = self.cfg.width;
        let __t = std::time::Instant::now();
        macro_rules! lap { ($n:expr) => { eprintln!("GEO {} {:.1}ms", $n, __t.elapsed().as_secs_f64()*1e3); } }
        let pos = blocks::frame_token_embedding(0, 1, t, d, z.device())?.squeeze(0)?;
        let mut x = self
            .in_proj
            .forward(&z.reshape((b * n, t, z.dim(3)?))?)?
            .broadcast_add(&pos)?;
        let mut levels = Vec::with_capacity(4);
        for i in 0..4 {
            x = self.blocks[i].forward(&x, false)?;
            // Patch tokens are row-major, so `[N, gh*gw, d]` is already channel-last.
            let h = self.norms[i].forward(&x.narrow(1, 0, gh * gw)?)?;
            let h = h.reshape((b * n, gh, gw, d))?;
            let h = self.projects[i].forward(&h)?;
            let h = match &self.resize[i] {
                Some(r) => r.forward(&h)?,
                None => h,
            };
            levels.push(self.layer_rn[i].forward(&h)?);
        }
        lap!("levels");
        let size = |t: &Tensor| -> Result<(usize, usize)> { Ok((t.dim(1)?, t.dim(2)?)) };
        let mut path = self.refinenet[3].forward(&levels[3], None, size(&levels[2])?)?;
        path = self.refinenet[2].forward(&path, Some(&levels[2]), size(&levels[1])?)?;
        path = self.refinenet[1].forward(&path, Some(&levels[1]), size(&levels[0])?)?;
        let (h0, w0) = size(&levels[0])?;
        path = self.refinenet[0].forward(&path, Some(&levels[0]), (2 * h0, 2 * w0))?;
        lap!("refine");
        let feat = self.output_conv1.forward(&path)?;
        lap!("outconv1");
        let (h, w) = out_size;
        let feat = resize_bilinear_align_corners(&feat, h, w)?;
        lap!("resize");
        let depth = self.depth_head.forward(&feat)?; // [N, H, W, 2]
        lap!("depthhead");
        let points = self.point_head.forward(&feat)?; // [N, H, W, 4]
        lap!("pointhead");
        let frames = |x: Tensor| x.reshape((b, n, h, w));
        let r = Geometry {
            depth: frames(depth.narrow(3, 0, 1)?.exp()?)?,
            depth_conf: frames(expp1(&depth.narrow(3, 1, 1)?)?)?,
            points: inv_log(&points.narrow(3, 0, 3)?)?.reshape((b, n, h, w, 3))?,
            points_conf: frames(expp1(&points.narrow(3, 3, 1)?)?)?,
        };
        lap!("acts");
        Ok(r)
    }
}
