//! Trajectory DiT (paper Sec. 3.5): the velocity field of the future trajectory, `poses` ego
//! poses `(x forward, y left, heading)` in the current ego frame, normalised per axis by
//! `pose_scale`. As in Epona's trajectory DiT the pose tokens attend jointly with the latent
//! tokens of the current frame (which, through causal temporal attention, summarise the whole
//! history); AdaLN modulation comes from the diffusion time plus the navigation command, and,
//! with `ego_history` set, an embedding of the raw ego status (velocity, acceleration) of the
//! last history frames. NAVSIM agents receive that status as input, and the latent's ego token
//! is trained to reconstruct poses, not velocities: on the synthetic world a regressor read the
//! future from the raw status better than from z's ego tokens (0.53 vs 0.65 m held-out ADE).

use crate::vars::Vars;
use candle_core::{Module, Tensor};
use serde::{Deserialize, Serialize};

use crate::blocks::{self, DitBlock, FinalLayer, TimestepEmbedder};
use crate::layers::{self, Linear};
use unidwm_core::domain::COMMAND_DIM;
use unidwm_core::error::{Error, Result};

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
    /// History frames whose ego status `(vx, vy, ax, ay)` conditions the modulation; 0: none
    /// (the condition is then the time and command alone, as in models written before it).
    #[serde(default)]
    pub ego_history: usize,
}

/// Per-feature scale of the ego status `(vx, vy, ax, ay)` (m/s, m/s^2) before its embedding:
/// brings driving speeds and accelerations to about unit range.
const EGO_STATUS_SCALE: [f32; EGO_FEATURES] = [10.0, 1.0, 1.0, 1.0];

/// Ego-status features per history frame: velocity and acceleration, `(x, y)` each.
pub const EGO_FEATURES: usize = 4;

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
    ego_embed: Option<EgoEmbedder>,
    blocks: Vec<DitBlock>,
    final_layer: FinalLayer,
}

/// Two-layer MLP from the scaled ego status of `ego_history` frames to the modulation width.
struct EgoEmbedder {
    fc1: Linear,
    fc2: Linear,
    frames: usize,
}

impl EgoEmbedder {
    /// `status`: `[B, n, >= 4]` ego status of the history frames, oldest first (the first four
    /// features are velocity and acceleration). With fewer than `frames` frames the oldest one
    /// stands in for the missing ones, as a vehicle holding its state would.
    fn forward(&self, status: &Tensor) -> Result<Tensor> {
        let (b, n, f) = status.dims3()?;
        if n == 0 || f < EGO_FEATURES {
            return Err(Error::internal(format!(
                "trajectory DiT: ego status of shape [{b}, {n}, {f}], expected [B, >= 1, >= {EGO_FEATURES}]"
            )));
        }
        let kept = n.min(self.frames);
        let recent = status
            .narrow(1, n - kept, kept)?
            .narrow(2, 0, EGO_FEATURES)?;
        let status = if kept < self.frames {
            let oldest = recent.narrow(1, 0, 1)?;
            let pad = oldest.repeat((1, self.frames - kept, 1))?;
            Tensor::cat(&[&pad, &recent], 1)?
        } else {
            recent
        };
        let scale = Tensor::new(&EGO_STATUS_SCALE, status.device())?;
        let x = status
            .broadcast_div(&scale)?
            .reshape((b, self.frames * EGO_FEATURES))?;
        let h = blocks::silu(&self.fc1.forward(&x)?)?;
        Ok(self.fc2.forward(&h)?)
    }
}

/// What a trajectory is conditioned on besides time and command, computed once per request:
/// the projected latent tokens and the ego-status embedding (when the model has one).
pub struct TrajectoryContext {
    tokens: Tensor,
    ego: Option<Tensor>,
}

impl TrajectoryContext {
    /// The contexts of several requests as one batch, in order.
    pub fn cat(contexts: &[&TrajectoryContext]) -> Result<TrajectoryContext> {
        let tokens: Vec<&Tensor> = contexts.iter().map(|c| &c.tokens).collect();
        let ego: Option<Vec<&Tensor>> = contexts.iter().map(|c| c.ego.as_ref()).collect();
        if ego.is_none() && contexts.iter().any(|c| c.ego.is_some()) {
            return Err(Error::internal(
                "trajectory contexts with and without ego status cannot batch",
            ));
        }
        Ok(TrajectoryContext {
            tokens: Tensor::cat(&tokens, 0)?,
            ego: ego.map(|e| Tensor::cat(&e, 0)).transpose()?,
        })
    }
}

impl TrajectoryDit {
    pub fn new(cfg: &TrajectoryDitConfig, vb: Vars) -> Result<Self> {
        cfg.validate().map_err(Error::invalid)?;
        let d = cfg.width;
        Ok(Self {
            cfg: cfg.clone(),
            cond_proj: layers::linear(cfg.latent_dim, d, true, vb.pp("cond_proj"))?,
            pose_in: layers::linear(3, d, true, vb.pp("pose_in"))?,
            pose_pos: vb.get((cfg.poses, d), "pose_pos")?,
            t_embed: TimestepEmbedder::new(d, vb.pp("t_embed"))?,
            command_embed: layers::linear(COMMAND_DIM, d, true, vb.pp("command_embed"))?,
            ego_embed: match cfg.ego_history {
                0 => None,
                frames => Some(EgoEmbedder {
                    fc1: layers::linear(frames * EGO_FEATURES, d, true, vb.pp("ego_embed.fc1"))?,
                    fc2: layers::linear(d, d, true, vb.pp("ego_embed.fc2"))?,
                    frames,
                }),
            },
            blocks: (0..cfg.depth)
                .map(|i| DitBlock::new(d, cfg.heads, cfg.mlp_ratio, vb.pp(format!("blocks.{i}"))))
                .collect::<Result<_>>()?,
            final_layer: FinalLayer::new(d, 3, vb.pp("final_layer"))?,
        })
    }

    pub fn config(&self) -> &TrajectoryDitConfig {
        &self.cfg
    }

    /// `frame`: the current frame's latent `[B, T, c]`; `ego_status`: `[B, n, >= 4]`, the ego
    /// status of the history frames, oldest first (read only with `ego_history` set).
    pub fn context(&self, frame: &Tensor, ego_status: &Tensor) -> Result<TrajectoryContext> {
        let (_, t, _) = frame.dims3()?;
        let pos =
            blocks::frame_token_embedding(0, 1, t, self.cfg.width, frame.device())?.squeeze(0)?;
        Ok(TrajectoryContext {
            tokens: self.cond_proj.forward(frame)?.broadcast_add(&pos)?,
            ego: self
                .ego_embed
                .as_ref()
                .map(|e| e.forward(ego_status))
                .transpose()?,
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
            return Err(Error::internal(format!(
                "trajectory DiT: {} diffusion times for a batch of {b}",
                taus.len()
            )));
        }
        let cond_tokens = context.tokens.dim(1)?;
        let poses = self.pose_in.forward(x)?.broadcast_add(&self.pose_pos)?;
        let mut h = Tensor::cat(&[&context.tokens, &poses], 1)?;
        let t = self.t_embed.forward(taus, x.device())?; // [1 or B, d]
        let mut cond = self.command_embed.forward(command)?.broadcast_add(&t)?;
        if let Some(ego) = &context.ego {
            cond = cond.broadcast_add(ego)?;
        }
        let cond = blocks::silu(&cond)?.unsqueeze(1)?; // [B, 1, d]
        let (last, first) = self.blocks.split_last().expect("depth >= 1 (validated)");
        for b in first {
            h = b.forward(&h, &cond, false)?;
        }
        // Only the poses are read from the last block: its latent tokens are keys and values,
        // without queries or MLP (about 5 % of a step at the paper preset's 16 blocks).
        let poses = cond_tokens..cond_tokens + self.cfg.poses;
        let h = last.forward_rows(&h, &cond, poses)?;
        self.final_layer.forward(&h, &cond)
    }
}
