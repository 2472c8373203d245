//! Ego decoder (paper Sec. 3.4, following VGGT's camera head): the ego token of every frame,
//! projected to `width`, through four self-attention blocks that attend across frames, then a
//! linear head giving `(x, y, heading)` per frame in the current (last) ego frame.

use crate::vars::Vars;
use candle_core::{Module, Tensor};
use serde::{Deserialize, Serialize};

use crate::blocks::{self, Block, NORM_EPS};
use crate::layers::{self, LayerNorm, Linear};
use unidwm_core::error::{Error, Result};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgoDecoderConfig {
    pub latent_dim: usize,
    pub width: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp_ratio: f64,
}

impl EgoDecoderConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        blocks::check_heads("ego_decoder", self.width, self.heads)?;
        if !self.width.is_multiple_of(2) {
            return Err("ego_decoder: width must be even".into());
        }
        Ok(())
    }
}

pub struct EgoDecoder {
    cfg: EgoDecoderConfig,
    in_norm: LayerNorm,
    in_proj: Linear,
    blocks: Vec<Block>,
    norm: LayerNorm,
    head: Linear,
}

impl EgoDecoder {
    pub fn new(cfg: &EgoDecoderConfig, vb: Vars) -> Result<Self> {
        cfg.validate().map_err(Error::invalid)?;
        let d = cfg.width;
        Ok(Self {
            cfg: cfg.clone(),
            in_norm: LayerNorm::new(cfg.latent_dim, NORM_EPS, vb.pp("in_norm"))?,
            in_proj: layers::linear(cfg.latent_dim, d, true, vb.pp("in_proj"))?,
            blocks: (0..cfg.depth)
                .map(|i| Block::new(d, cfg.heads, cfg.mlp_ratio, vb.pp(format!("blocks.{i}"))))
                .collect::<Result<_>>()?,
            norm: LayerNorm::new(d, NORM_EPS, vb.pp("norm"))?,
            head: layers::linear(d, 3, true, vb.pp("head"))?,
        })
    }

    /// `z`: `[B, n, T, c]` (ego token last). Returns `[B, n, 3]`: x forward, y left (metres),
    /// heading (radians).
    pub fn forward(&self, z: &Tensor) -> Result<Tensor> {
        let (_, n, t, _) = z.dims4()?;
        let ego = z.narrow(2, t - 1, 1)?.squeeze(2)?.contiguous()?;
        let mut x = self.in_proj.forward(&self.in_norm.forward(&ego)?)?;
        let frames: Vec<f32> = (0..n).map(|i| i as f32).collect();
        x = x.broadcast_add(&blocks::sincos_embedding(
            &frames,
            self.cfg.width,
            z.device(),
        )?)?;
        for b in &self.blocks {
            x = b.forward(&x, false)?;
        }
        Ok(self.head.forward(&self.norm.forward(&x)?)?)
    }
}
