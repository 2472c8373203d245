//! Frame DiT (paper Sec. 3.5, Fig. 3): the velocity field of the next frame's latent given the
//! history latent z^h and the navigation command. Alternating spatial and temporal DiT blocks
//! as in the dynamic encoder, each with AdaLN modulation from the diffusion-time embedding
//! plus the navigation embedding.
//!
//! History frames take part as clean frames (diffusion time 1) in the same sequence as the
//! noisy frame, and temporal attention is causal, so their hidden states never depend on the
//! noisy frame: they are computed once per generated frame ([`FrameDit::context`]) and every
//! sampling step only runs the noisy frame, attending to the cached history keys and values.

use crate::vars::Vars;
use candle_core::{Device, Module, Tensor};
use serde::{Deserialize, Serialize};

use crate::blocks::{self, DitBlock, FinalLayer, KvPrefix, TimestepEmbedder};
use crate::layers::{self, Linear};
use unidwm_core::error::{Error, Result};

use unidwm_core::domain::COMMAND_DIM;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameDitConfig {
    pub latent_dim: usize,
    pub width: usize,
    /// Spatial-temporal layers (each one spatial and one temporal DiT block).
    pub depth: usize,
    pub heads: usize,
    pub mlp_ratio: f64,
}

impl FrameDitConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        blocks::check_heads("frame_dit", self.width, self.heads)?;
        if self.depth == 0 || !self.width.is_multiple_of(2) {
            return Err("frame_dit: depth must be positive and width even".into());
        }
        Ok(())
    }
}

struct Layer {
    spatial: DitBlock,
    temporal: DitBlock,
}

/// Per-layer temporal keys and values of the history frames.
pub struct FrameContext {
    kv: Vec<KvPrefix>,
    frames: usize,
    tokens: usize,
    /// Position embedding of the frame after the history, `[1, T, d]`: the same for every
    /// sampling step, so computed once (it is sin-cos of every token).
    next_pos: Tensor,
}

impl FrameContext {
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// The contexts of several sequences with the same frame and token counts as one batch,
    /// in order (the server batches sampling steps of different requests).
    pub fn cat(contexts: &[&FrameContext]) -> Result<FrameContext> {
        let first = contexts
            .first()
            .ok_or_else(|| Error::internal("no frame DiT contexts to batch"))?;
        if contexts
            .iter()
            .any(|c| c.frames != first.frames || c.tokens != first.tokens)
        {
            return Err(Error::internal(
                "frame DiT contexts of different shapes cannot batch",
            ));
        }
        let kv = (0..first.kv.len())
            .map(|layer| {
                let part = |f: fn(&KvPrefix) -> &Tensor| {
                    let parts: Vec<&Tensor> = contexts.iter().map(|c| f(&c.kv[layer])).collect();
                    Tensor::cat(&parts, 0)
                };
                Ok(KvPrefix {
                    k: part(|p| &p.k)?,
                    v: part(|p| &p.v)?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(FrameContext {
            kv,
            frames: first.frames,
            tokens: first.tokens,
            next_pos: first.next_pos.clone(),
        })
    }
}

pub struct FrameDit {
    cfg: FrameDitConfig,
    in_proj: Linear,
    t_embed: TimestepEmbedder,
    nav_embed: Linear,
    layers: Vec<Layer>,
    final_layer: FinalLayer,
}

impl FrameDit {
    pub fn new(cfg: &FrameDitConfig, vb: Vars) -> Result<Self> {
        cfg.validate().map_err(Error::invalid)?;
        let d = cfg.width;
        let layers = (0..cfg.depth)
            .map(|i| {
                let vb = vb.pp(format!("layers.{i}"));
                Ok(Layer {
                    spatial: DitBlock::new(d, cfg.heads, cfg.mlp_ratio, vb.pp("spatial"))?,
                    temporal: DitBlock::new(d, cfg.heads, cfg.mlp_ratio, vb.pp("temporal"))?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            in_proj: layers::linear(cfg.latent_dim, d, true, vb.pp("in_proj"))?,
            t_embed: TimestepEmbedder::new(d, vb.pp("t_embed"))?,
            nav_embed: layers::linear(COMMAND_DIM, d, true, vb.pp("nav_embed"))?,
            layers,
            final_layer: FinalLayer::new(d, cfg.latent_dim, vb.pp("final_layer"))?,
        })
    }

    /// SiLU of `t_embed(tau) + nav_embed(command)`, `[B, frames, d]`, one time per frame.
    fn conditioning(&self, taus: &[f32], command: &Tensor, device: &Device) -> Result<Tensor> {
        self.conditioning_per_sequence(taus, 1, command, device)
    }

    /// As [`Self::conditioning`] with `taus` holding `sequences` rows of per-frame times (one
    /// row shared by the batch, or one per sequence).
    fn conditioning_per_sequence(
        &self,
        taus: &[f32],
        sequences: usize,
        command: &Tensor,
        device: &Device,
    ) -> Result<Tensor> {
        let frames = taus.len() / sequences.max(1);
        let t = self
            .t_embed
            .forward(taus, device)?
            .reshape((sequences, frames, self.cfg.width))?; // [1 or B, m, d]
        let nav = self.nav_embed.forward(command)?.unsqueeze(1)?; // [B, 1, d]
        blocks::silu(&t.broadcast_add(&nav)?)
    }

    /// Runs frames `offset..offset + m` (`x`: `[B, m, T, c]`, `cond`: `[B, m, d]`) after the
    /// frames in `prefix`; returns hidden states `[B, m, T, d]` and, with `keep_kv`, each
    /// temporal layer's own keys and values.
    fn run(
        &self,
        x: &Tensor,
        cond: &Tensor,
        prefix: Option<&FrameContext>,
        keep_kv: bool,
    ) -> Result<(Tensor, Vec<KvPrefix>)> {
        let (_, m, t, c) = x.dims4()?;
        if c != self.cfg.latent_dim {
            return Err(Error::invalid(format!(
                "frame DiT: latent has {c} channels, expected {}",
                self.cfg.latent_dim
            )));
        }
        if let Some(p) = prefix {
            if p.tokens != t {
                return Err(Error::invalid(format!(
                    "frame DiT: {t} tokens per frame, the history has {}",
                    p.tokens
                )));
            }
        }
        let pos = match prefix {
            Some(p) if m == 1 => p.next_pos.clone(),
            _ => {
                let offset = prefix.map_or(0, |p| p.frames);
                blocks::frame_token_embedding(offset, m, t, self.cfg.width, x.device())?
            }
        };
        let mut h = self.in_proj.forward(x)?.broadcast_add(&pos)?;
        let spatial_cond = cond.unsqueeze(2)?; // [B, m, 1, d]
        let temporal_cond = cond.unsqueeze(1)?; // [B, 1, m, d]
        let mut own = Vec::with_capacity(self.layers.len());
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.spatial.forward(&h, &spatial_cond, false)?;
            let ht = blocks::to_temporal(&h)?;
            let ht = if keep_kv || prefix.is_some() {
                let (ht, kv) = layer.temporal.forward_with_prefix(
                    &ht,
                    &temporal_cond,
                    true,
                    prefix.map(|p| &p.kv[i]),
                )?;
                if keep_kv {
                    own.push(kv);
                }
                ht
            } else {
                layer.temporal.forward(&ht, &temporal_cond, true)?
            };
            h = blocks::from_temporal(&ht)?;
        }
        Ok((h, own))
    }

    /// The history's per-layer temporal keys and values. `history`: z^h `[B, n, T, c]`;
    /// `command`: one-hot `[B, 4]`.
    pub fn context(&self, history: &Tensor, command: &Tensor) -> Result<FrameContext> {
        let (_, n, t, _) = history.dims4()?;
        let cond = self.conditioning(&vec![1.0; n], command, history.device())?;
        let (_, kv) = self.run(history, &cond, None, true)?;
        Ok(FrameContext {
            kv,
            frames: n,
            tokens: t,
            next_pos: blocks::frame_token_embedding(n, 1, t, self.cfg.width, history.device())?,
        })
    }

    /// Velocity for the noisy next frame `x`: `[B, 1, T, c]` at diffusion time `taus` (one for
    /// the batch, or one per sequence: batched requests sample at their own steps).
    pub fn velocity(
        &self,
        x: &Tensor,
        taus: &[f32],
        command: &Tensor,
        context: &FrameContext,
    ) -> Result<Tensor> {
        let b = x.dim(0)?;
        if taus.len() != 1 && taus.len() != b {
            return Err(Error::internal(format!(
                "frame DiT: {} diffusion times for a batch of {b}",
                taus.len()
            )));
        }
        let cond = self.conditioning_per_sequence(taus, taus.len(), command, x.device())?;
        let (h, _) = self.run(x, &cond, Some(context), false)?;
        self.final_layer.forward(&h, &cond.unsqueeze(2)?)
    }

    /// The same velocity computed without the cache, with history and noisy frame in one
    /// sequence (the training-time form; used to check the cache). `taus`: one diffusion time
    /// for the whole batch, or one per sequence (training draws them independently).
    pub fn velocity_joint(
        &self,
        history: &Tensor,
        x: &Tensor,
        taus: &[f32],
        command: &Tensor,
    ) -> Result<Tensor> {
        let (b, n) = (history.dim(0)?, history.dim(1)?);
        if taus.len() != 1 && taus.len() != b {
            return Err(Error::invalid(format!(
                "frame DiT: {} diffusion times for a batch of {b}",
                taus.len()
            )));
        }
        // Clean history frames sit at time 1; the noisy frame at its own time.
        let per_frame: Vec<f32> = taus
            .iter()
            .flat_map(|&tau| std::iter::repeat_n(1.0, n).chain([tau]))
            .collect();
        let cond = self.conditioning_per_sequence(&per_frame, taus.len(), command, x.device())?;
        let (h, _) = self.run(&Tensor::cat(&[history, x], 1)?, &cond, None, false)?;
        let h = h.narrow(1, n, 1)?;
        self.final_layer
            .forward(&h, &cond.narrow(1, n, 1)?.unsqueeze(2)?)
    }
}
