//! Geometry decoder: a VGGT-style DPT head on the latent z. Four transformer blocks over each
//! frame's tokens give the four feature levels that VGGT takes from its aggregator (z alone must
//! suffice, because predicted future frames have no encoder intermediates). Each level is
//! normalised, projected by a 1x1 convolution and resized (x4, x2, x1, /2); RefineNet fusion
//! merges them coarse to fine; the head upsamples to the input resolution and outputs depth
//! and a camera-frame point map with their aleatoric confidences, using VGGT's activations:
//! depth `exp`, points `inv_log` (`sign(x) (e^|x| - 1)`), confidences `1 + exp`.

use crate::vars::Vars;
use candle_core::{Module, Tensor};
use serde::{Deserialize, Serialize};

use crate::blocks::{self, Block, NORM_EPS};
use crate::layers::{self, Conv2d, ConvSpec, LayerNorm, Linear};
use unidwm_core::error::{Error, Result};
use unidwm_kernels::conv::{self, resize_bilinear_align_corners};
use unidwm_kernels::ops::{self, Unary};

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
    fn new(f: usize, vb: Vars) -> Result<Self> {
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
    fn new(f: usize, has_skip: bool, vb: Vars) -> Result<Self> {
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

/// VGGT's depth head (2 outputs: depth, confidence) and point head (4: x, y, z, confidence),
/// each `conv1` (3x3), ReLU, `conv2` (1x1), run as one: both `conv1`s read the same features,
/// so they are one convolution to `2 * hidden` channels, and the two `conv2`s are one 1x1
/// convolution with a block-diagonal weight (each head reads only its own hidden channels).
struct OutputHeads {
    conv1: conv::Conv2d,
    conv2: Linear,
}

/// Output channels of the joint head: depth, depth confidence, points (3), point confidence.
const HEAD_OUTPUTS: usize = 6;

impl OutputHeads {
    fn new(in_ch: usize, hidden: usize, vb: Vars) -> Result<Self> {
        let (depth, point) = (vb.pp("depth_head"), vb.pp("point_head"));
        let conv1_part = |vb: Vars| -> Result<(Tensor, Tensor)> {
            Ok((
                vb.get((hidden, in_ch, 3, 3), "weight")?,
                vb.get(hidden, "bias")?,
            ))
        };
        let (wd, bd) = conv1_part(depth.pp("conv1"))?;
        let (wp, bp) = conv1_part(point.pp("conv1"))?;
        let conv1 = conv::Conv2d::from_torch(
            &Tensor::cat(&[&wd, &wp], 0)?,
            Some(&Tensor::cat(&[&bd, &bp], 0)?),
            1,
            vb.compute(),
        )?;
        let conv2_part = |vb: Vars, out: usize| -> Result<(Tensor, Tensor)> {
            let w = vb
                .get((out, hidden, 1, 1), "weight")?
                .reshape((out, hidden))?;
            Ok((w, vb.get(out, "bias")?))
        };
        let (wd, bd) = conv2_part(depth.pp("conv2"), 2)?;
        let (wp, bp) = conv2_part(point.pp("conv2"), 4)?;
        let zeros = |rows: usize| Tensor::zeros((rows, hidden), wd.dtype(), wd.device());
        let weight = Tensor::cat(
            &[
                &Tensor::cat(&[&wd, &zeros(2)?], 1)?,
                &Tensor::cat(&[&zeros(4)?, &wp], 1)?,
            ],
            0,
        )?;
        Ok(Self {
            conv1,
            conv2: Linear::from_weights(weight, Some(Tensor::cat(&[&bd, &bp], 0)?), vb.compute()),
        })
    }

    /// `[N, H, W, C]` -> `[N, H, W, 6]`, before the output activations.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = Unary::Relu.forward(&self.conv1.forward(x)?)?;
        Ok(self.conv2.forward(&h)?)
    }
}

/// `1 + exp(x)`, the confidence activation.
fn expp1(x: f32) -> f32 {
    1.0 + x.exp()
}

/// `sign(x) (exp(|x|) - 1)`, the point activation.
fn inv_log(x: f32) -> f32 {
    x.signum() * x.abs().exp_m1()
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
    heads: OutputHeads,
}

impl GeometryDecoder {
    pub fn new(cfg: &GeometryDecoderConfig, vb: Vars) -> Result<Self> {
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
            heads: OutputHeads::new(f / 2, cfg.head_hidden, vb)?,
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
        let (b, n, _, _) = z.dims4()?;
        let (h, w) = out_size;
        // One pass over the interleaved outputs (Candle's strided elementwise ops are slow).
        let raw = self
            .forward_raw(z, grid, out_size)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let pixels = raw.len() / HEAD_OUTPUTS;
        let (mut depth, mut depth_conf) = (Vec::with_capacity(pixels), Vec::with_capacity(pixels));
        let (mut points, mut points_conf) =
            (Vec::with_capacity(3 * pixels), Vec::with_capacity(pixels));
        for o in raw.chunks_exact(HEAD_OUTPUTS) {
            depth.push(o[0].exp());
            depth_conf.push(expp1(o[1]));
            points.extend(o[2..5].iter().map(|v| inv_log(*v)));
            points_conf.push(expp1(o[5]));
        }
        let dev = z.device();
        let frames = |v: Vec<f32>| Tensor::from_vec(v, (b, n, h, w), dev);
        Ok(Geometry {
            depth: frames(depth)?,
            depth_conf: frames(depth_conf)?,
            points: Tensor::from_vec(points, (b, n, h, w, 3), dev)?,
            points_conf: frames(points_conf)?,
        })
    }

    /// The joint heads' outputs before activation, `[B * n, H, W, 6]` (depth, depth confidence,
    /// points xyz, point confidence): the trainer applies the activations with tensor ops.
    pub fn forward_raw(
        &self,
        z: &Tensor,
        grid: (usize, usize),
        out_size: (usize, usize),
    ) -> Result<Tensor> {
        let (b, n, t, _) = z.dims4()?;
        let (gh, gw) = grid;
        if t != gh * gw + 1 {
            return Err(Error::internal(format!(
                "geometry decoder: {t} tokens per frame do not match a {gh}x{gw} grid plus the ego token"
            )));
        }
        let d = self.cfg.width;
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
        let size = |t: &Tensor| -> Result<(usize, usize)> { Ok((t.dim(1)?, t.dim(2)?)) };
        let mut path = self.refinenet[3].forward(&levels[3], None, size(&levels[2])?)?;
        path = self.refinenet[2].forward(&path, Some(&levels[2]), size(&levels[1])?)?;
        path = self.refinenet[1].forward(&path, Some(&levels[1]), size(&levels[0])?)?;
        let (h0, w0) = size(&levels[0])?;
        path = self.refinenet[0].forward(&path, Some(&levels[0]), (2 * h0, 2 * w0))?;
        let feat = self.output_conv1.forward(&path)?;
        let feat = resize_bilinear_align_corners(&feat, out_size.0, out_size.1)?;
        self.heads.forward(&feat)
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use candle_core::{DType, Device};

    use super::*;
    use unidwm_core::rng::Rng;
    use unidwm_kernels::testing::max_abs_diff;

    fn randn(shape: &[usize], seed: u64) -> Tensor {
        let n = shape.iter().product();
        Tensor::from_vec(Rng::new(seed).normals(n), shape, &Device::Cpu).unwrap()
    }

    /// The joint head equals the two VGGT heads run apart with Candle's NCHW convolutions.
    #[test]
    fn joint_output_heads_match_separate_heads() {
        let (cin, hidden) = (5, 3);
        let mut tensors = HashMap::new();
        let mut seed = 0;
        for (head, out) in [("depth_head", 2), ("point_head", 4)] {
            for (name, shape) in [
                ("conv1.weight", vec![hidden, cin, 3, 3]),
                ("conv1.bias", vec![hidden]),
                ("conv2.weight", vec![out, hidden, 1, 1]),
                ("conv2.bias", vec![out]),
            ] {
                seed += 1;
                tensors.insert(format!("{head}.{name}"), randn(&shape, seed));
            }
        }
        let vb = Vars::f32(candle_nn::VarBuilder::from_tensors(
            tensors.clone(),
            DType::F32,
            &Device::Cpu,
        ));
        let heads = OutputHeads::new(cin, hidden, vb).unwrap();
        let x = randn(&[2, 6, 7, cin], 100);
        let joint = heads.forward(&x).unwrap();
        let nchw = x.permute((0, 3, 1, 2)).unwrap().contiguous().unwrap();
        let separate: Vec<Tensor> = ["depth_head", "point_head"]
            .iter()
            .map(|head| {
                let t = |n: &str| tensors[&format!("{head}.{n}")].clone();
                let bias = |n: &str| t(n).reshape((1, (), 1, 1)).unwrap();
                let h = nchw
                    .conv2d(&t("conv1.weight"), 1, 1, 1, 1)
                    .unwrap()
                    .broadcast_add(&bias("conv1.bias"))
                    .unwrap()
                    .relu()
                    .unwrap();
                h.conv2d(&t("conv2.weight"), 0, 1, 1, 1)
                    .unwrap()
                    .broadcast_add(&bias("conv2.bias"))
                    .unwrap()
            })
            .collect();
        let reference = Tensor::cat(&separate, 1)
            .unwrap()
            .permute((0, 2, 3, 1))
            .unwrap();
        let err = max_abs_diff(&joint, &reference);
        assert!(err < 1e-4, "max abs error {err}");
    }
}
