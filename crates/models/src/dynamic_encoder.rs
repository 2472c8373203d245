//! The dynamic encoder (paper Eq. 6-7): ego status to an ego token by an MLP, appended to each
//! frame's static tokens, then `L` layers of spatial attention within a frame followed by
//! causal temporal attention across frames. Input and output have the static encoder's
//! channel count `c`; the layers run at `width`, with linear projections in and out where the
//! two differ (DC-AE's c = 32).

use crate::vars::Vars;
use candle_core::{Module, Tensor};
use serde::{Deserialize, Serialize};

use crate::blocks::{self, Block, NORM_EPS};
use crate::layers::{self, LayerNorm, Linear};
use unidwm_core::error::{Error, Result};
use unidwm_kernels::ops::Unary;

use unidwm_core::domain::EGO_STATUS_DIM;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DynamicEncoderConfig {
    /// Channels of the static tokens (and of the latent z).
    pub static_dim: usize,
    pub width: usize,
    /// Spatial-temporal layers (each one spatial and one temporal block).
    pub depth: usize,
    pub heads: usize,
    pub mlp_ratio: f64,
}

impl DynamicEncoderConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        blocks::check_heads("dynamic_encoder", self.width, self.heads)?;
        if self.static_dim == 0 || self.depth == 0 || !self.width.is_multiple_of(2) {
            return Err(
                "dynamic_encoder: static_dim, depth must be positive and width even".into(),
            );
        }
        Ok(())
    }
}

/// One spatial-temporal layer.
struct Layer {
    spatial: Block,
    temporal: Block,
}

pub struct DynamicEncoder {
    cfg: DynamicEncoderConfig,
    ego_fc1: Linear,
    ego_fc2: Linear,
    in_proj: Option<Linear>,
    layers: Vec<Layer>,
    norm: LayerNorm,
    out_proj: Option<Linear>,
}

impl DynamicEncoder {
    pub fn new(cfg: &DynamicEncoderConfig, vb: Vars) -> Result<Self> {
        cfg.validate().map_err(Error::invalid)?;
        let (c, d) = (cfg.static_dim, cfg.width);
        let projected = c != d;
        let layers = (0..cfg.depth)
            .map(|i| {
                let vb = vb.pp(format!("layers.{i}"));
                Ok(Layer {
                    spatial: Block::new(d, cfg.heads, cfg.mlp_ratio, vb.pp("spatial"))?,
                    temporal: Block::new(d, cfg.heads, cfg.mlp_ratio, vb.pp("temporal"))?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            ego_fc1: layers::linear(EGO_STATUS_DIM, d, true, vb.pp("ego_embed.fc1"))?,
            ego_fc2: layers::linear(d, c, true, vb.pp("ego_embed.fc2"))?,
            in_proj: if projected {
                Some(layers::linear(c, d, true, vb.pp("in_proj"))?)
            } else {
                None
            },
            layers,
            norm: LayerNorm::new(d, NORM_EPS, vb.pp("norm"))?,
            out_proj: if projected {
                Some(layers::linear(d, c, true, vb.pp("out_proj"))?)
            } else {
                None
            },
        })
    }

    pub fn config(&self) -> &DynamicEncoderConfig {
        &self.cfg
    }

    /// Eq. 6: `z = concat(static tokens, MLP(ego status))`. `static_tokens`: `[B, n, l, c]`;
    /// `ego_status`: `[B, n, 8]`. Returns `[B, n, l + 1, c]` (the ego token last).
    pub fn tokens(&self, static_tokens: &Tensor, ego_status: &Tensor) -> Result<Tensor> {
        let h = self.ego_fc1.forward_activated(ego_status, Unary::Silu)?;
        let ego = self.ego_fc2.forward(&h)?.unsqueeze(2)?;
        Ok(Tensor::cat(&[static_tokens, &ego], 2)?)
    }

    /// Eq. 7 over `z0`: `[B, n, T, c]`; returns z with the same shape. Frame `t` of the output
    /// depends on frames `..= t` of the input only.
    pub fn forward(&self, z0: &Tensor) -> Result<Tensor> {
        let (_, n, t, c) = z0.dims4()?;
        if c != self.cfg.static_dim {
            return Err(Error::invalid(format!(
                "dynamic encoder: tokens have {c} channels, expected {}",
                self.cfg.static_dim
            )));
        }
        let mut x = match &self.in_proj {
            Some(p) => p.forward(z0)?,
            None => z0.clone(),
        };
        let pos = blocks::frame_token_embedding(0, n, t, self.cfg.width, z0.device())?;
        x = x.broadcast_add(&pos)?;
        for layer in &self.layers {
            x = layer.spatial.forward(&x, false)?;
            let xt = blocks::to_temporal(&x)?;
            x = blocks::from_temporal(&layer.temporal.forward(&xt, true)?)?;
        }
        let x = self.norm.forward(&x)?;
        Ok(match &self.out_proj {
            Some(p) => p.forward(&x)?,
            None => x,
        })
    }
}
