//! Trajectory DiT (paper Sec. 3.5): the velocity field of the future trajectory, `poses` ego
//! poses `(x forward, y left, heading)` in the current ego frame, normalised per axis by
//! `pose_scale`. As in Epona's trajectory DiT the pose tokens attend jointly with the latent
//! tokens of the current frame (which, through causal temporal attention, summarise the whole
//! history); AdaLN modulation comes from the diffusion time plus the navigation command.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::models::blocks::{self, DitBlock, FinalLayer, TimestepEmbedder};
use crate::models::frame_dit::COMMAND_DIM;
use crate::models::layers::{self, Linear};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryDitConfig {
    pub latent_dim: usize,
    pub width: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp_ratio: f64,
    /// Poses per trajectory (NAVSIM: 8 at 0.5 s).
    pub poses: usize,
}

impl TrajectoryDitConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        blocks::check_heads("trajectory_dit", self.width, self.heads)?;
        if self.depth == 0 || self.poses == 0 || !self.width.is_multiple_of(2) {
            return Err("trajectory_dit: depth and poses must be positive and width even".into());
        }
        Ok(())
    }
}

pub struct TrajectoryDit {
    cfg: TrajectoryDitConfig,
    cond_proj: Linear,
    pose_in: Linear,
    pose_pos: Tensor,
    t_embed: TimestepEmbedder,
    command_embed: Linear,
    blocks: Vec<DitBlock>,
    final_layer: FinalLayer,
}

/// The latent tokens a trajectory is conditioned on, projected once per request.
pub struct TrajectoryContext {
    tokens: Tensor,
}

impl TrajectoryDit {
    pub fn new(cfg: &TrajectoryDitConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(Error::invalid)?;
        let d = cfg.width;
        Ok(Self {
            cfg: cfg.clone(),
            cond_proj: layers::linear(cfg.latent_dim, d, true, vb.pp("cond_proj"))?,
            pose_in: layers::linear(3, d, true, vb.pp("pose_in"))?,
            pose_pos: vb.get((cfg.poses, d), "pose_pos")?,
            t_embed: TimestepEmbedder::new(d, vb.pp("t_embed"))?,
            command_embed: layers::linear(COMMAND_DIM, d, true, vb.pp("command_embed"))?,
            blocks: (0..cfg.depth)
                .map(|i| DitBlock::new(d, cfg.heads, cfg.mlp_ratio, vb.pp(format!("blocks.{i}"))))
                .collect::<Result<_>>()?,
            final_layer: FinalLayer::new(d, 3, vb.pp("final_layer"))?,
        })
    }

    pub fn config(&self) -> &TrajectoryDitConfig {
        &self.cfg
    }

    /// `frame`: the current frame's latent `[B, T, c]`.
    pub fn context(&self, frame: &Tensor) -> Result<TrajectoryContext> {
        let (_, t, _) = frame.dims3()?;
        let pos =
            blocks::frame_token_embedding(0, 1, t, self.cfg.width, frame.device())?.squeeze(0)?;
        Ok(TrajectoryContext {
            tokens: self.cond_proj.forward(frame)?.broadcast_add(&pos)?,
        })
    }

    /// Velocity of the normalised trajectory `x`: `[B, poses, 3]` at diffusion time `taus`
    /// (one for the batch, or one per trajectory); `command`: one-hot `[B, 4]`.
    pub fn velocity(
        &self,
        x: &Tensor,
        taus: &[f32],
        command: &Tensor,
        context: &TrajectoryContext,
    ) -> Result<Tensor> {
        let b = x.dim(0)?;
        if taus.len() != 1 && taus.len() != b {
            return Err(Error::invalid(format!(
                "trajectory DiT: {} diffusion times for a batch of {b}",
                taus.len()
            )));
        }
        let cond_tokens = context.tokens.dim(1)?;
        let poses = self.pose_in.forward(x)?.broadcast_add(&self.pose_pos)?;
        let mut h = Tensor::cat(&[&context.tokens, &poses], 1)?;
        let t = self.t_embed.forward(taus, x.device())?; // [1 or B, d]
        let cond =
            blocks::silu(&self.command_embed.forward(command)?.broadcast_add(&t)?)?.unsqueeze(1)?; // [B, 1, d]
        for b in &self.blocks {
            h = b.forward(&h, &cond, false)?;
        }
        let h = h.narrow(1, cond_tokens, self.cfg.poses)?;
        self.final_layer.forward(&h, &cond)
    }
}
