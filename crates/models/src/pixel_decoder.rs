//! Pixel decoder for the DINOv3 variant, in the style of RAE's ViT decoder: the latent tokens
//! of a frame projected to `width`, ViT blocks, a final LayerNorm and a linear layer to one
//! `patch x patch x 3` patch per token, unpatchified to the image. Pixels are in [-1, 1].

use crate::vars::Vars;
use candle_core::{Module, Tensor};
use serde::{Deserialize, Serialize};

use crate::blocks::{self, Block, NORM_EPS};
use crate::layers::{self, LayerNorm, Linear};
use unidwm_core::error::{Error, Result};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PixelDecoderConfig {
    pub latent_dim: usize,
    pub width: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp_ratio: f64,
    /// Pixels per token side (the static encoder's patch size).
    pub patch_size: usize,
}

impl PixelDecoderConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        blocks::check_heads("pixel_decoder", self.width, self.heads)?;
        if self.patch_size == 0 || !self.width.is_multiple_of(2) {
            return Err("pixel_decoder: patch_size must be positive and width even".into());
        }
        Ok(())
    }
}

pub struct PixelDecoder {
    cfg: PixelDecoderConfig,
    in_proj: Linear,
    blocks: Vec<Block>,
    norm: LayerNorm,
    head: Linear,
}

impl PixelDecoder {
    pub fn new(cfg: &PixelDecoderConfig, vb: Vars) -> Result<Self> {
        cfg.validate().map_err(Error::invalid)?;
        let (d, p) = (cfg.width, cfg.patch_size);
        Ok(Self {
            cfg: cfg.clone(),
            in_proj: layers::linear(cfg.latent_dim, d, true, vb.pp("in_proj"))?,
            blocks: (0..cfg.depth)
                .map(|i| Block::new(d, cfg.heads, cfg.mlp_ratio, vb.pp(format!("blocks.{i}"))))
                .collect::<Result<_>>()?,
            norm: LayerNorm::new(d, NORM_EPS, vb.pp("norm"))?,
            head: layers::linear(d, p * p * 3, true, vb.pp("head"))?,
        })
    }

    /// `z`: `[B, n, T, c]` with `T = gh * gw + 1`; returns `[B, n, 3, gh*p, gw*p]` in [-1, 1]
    /// (not clamped).
    pub fn forward(&self, z: &Tensor, grid: (usize, usize)) -> Result<Tensor> {
        let (b, n, t, c) = z.dims4()?;
        let (gh, gw) = grid;
        if t != gh * gw + 1 {
            return Err(Error::internal(format!(
                "pixel decoder: {t} tokens per frame do not match a {gh}x{gw} grid plus the ego token"
            )));
        }
        let d = self.cfg.width;
        let pos = blocks::frame_token_embedding(0, 1, t, d, z.device())?.squeeze(0)?;
        let mut x = self
            .in_proj
            .forward(&z.reshape((b * n, t, c))?)?
            .broadcast_add(&pos)?;
        for blk in &self.blocks {
            x = blk.forward(&x, false)?;
        }
        // The ego token takes part in attention but has no pixels.
        let x = self.norm.forward(&x.narrow(1, 0, gh * gw)?)?;
        let p = self.cfg.patch_size;
        let patches = self.head.forward(&x)?; // [N, gh*gw, p*p*3], (py, px, rgb) order
        let img = patches
            .reshape((b * n, gh, gw, p, p, 3))?
            .permute((0, 5, 1, 3, 2, 4))?
            .contiguous()?
            .reshape((b, n, 3, gh * p, gw * p))?;
        Ok(img)
    }
}
