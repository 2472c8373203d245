//! Stage 1: the dynamic encoder and decoders, on ego L2, VGGT's confidence-weighted depth and
//! point losses with their gradient term, RGB L1 with an edge term, plus lambda * SIGReg on z;
//! then the geometry decoder alone on the frozen encoder's z (`geometry_refine_steps`). The
//! stage-2 flow losses on a batch's z (for `fit_batch`) are computed here too, from the same z.

use candle_core::{Tensor, D};

use unidwm_core::error::{Error, Result};
use unidwm_models::dcae::DcAe;
use unidwm_models::dynamic_encoder::DynamicEncoder;
use unidwm_models::ego_decoder::EgoDecoder;
use unidwm_models::geometry_decoder::GeometryDecoder;
use unidwm_models::vars::Vars;
use unidwm_models::world_model::Component;

use crate::data::Batch;
use crate::flow_losses::FlowItems;
use crate::objective::Objective;
use crate::optimise::total_of;
use crate::trainer::{dcae_config, Trainer};
use crate::{losses, sigreg};

/// SIGReg weight (paper: 2e-4).
pub const SIGREG_LAMBDA: f64 = 2e-4;
/// Random 1-D projections per SIGReg evaluation.
const SIGREG_DIRECTIONS: usize = 64;
/// VGGT's confidence regulariser weight.
const CONF_ALPHA: f64 = 0.2;
/// Depth and points are regressed in units of this many metres (VGGT normalises its scenes to
/// unit scale; the synthetic world is metric, so a fixed scale plays that role).
const GEOMETRY_UNIT_M: f64 = 10.0;
/// History frames whose geometry is supervised (the most recent ones).
const GEOMETRY_FRAMES: usize = 2;
/// Units of the stage-1 ego-pose loss (x, y in metres, yaw in 0.1 rad). It had used the
/// trajectory DiT's pose scale (x / 20 m, y / 5 m, yaw / 0.5 rad), under which a 0.6 m error
/// in x costs 0.0003: the shipped decoder ended at that loss, 0.64 m off on validation.
const EGO_LOSS_UNIT: [f32; 3] = [1.0, 1.0, 0.1];

impl Trainer {
    /// Stages 1 and 2 (Eq. 9), by `objective`: stage 1's losses (geometry, RGB, ego, SIGReg),
    /// its geometry-only refinement, or stage 2's two flow-matching losses.
    pub(crate) fn world_loss(
        &self,
        batch: &Batch,
        objective: Objective,
        seed: u64,
    ) -> Result<(Tensor, Vec<(&'static str, f32)>)> {
        let cfg = &self.config;
        let (b, frames, ch, h, w) = batch.rgb.dims5()?;
        let n = frames - 1;
        let (gh, gw) = cfg.grid();
        let l = gh * gw;
        // The refinement trains the geometry decoder on the z the packed model computes: the
        // frozen autoencoder and encoder rounded as `unidwm pack` stores them (as stage 2).
        let refining = objective == Objective::GeometryRefinement;
        let ae = self.frozen_autoencoder(refining)?;
        // Frozen static tokens of the history and the next frame: [B, n + 1, l, c].
        let latent = ae.encode(&batch.rgb.reshape((b * frames, ch, h, w))?)?;
        let patch = cfg.static_encoder.token_patch;
        let c = cfg.static_encoder.channels;
        let tokens = ae
            .latent_to_tokens(&latent, patch)?
            .reshape((b, frames, l, c))?
            .contiguous()?;
        let dynamic =
            DynamicEncoder::new(&cfg.dynamic_encoder, self.dynamic_encoder_vars(objective)?)?;
        // The encoder is causal in time, so the history's z equals that of encoding it alone.
        let z = dynamic.forward(&dynamic.tokens(&tokens, &batch.ego)?)?;
        let zh = z.narrow(1, 0, n)?;
        if objective == Objective::Flows {
            let items = FlowItems::new(z, &batch.ego, batch.command.clone(), batch.future.clone())?;
            let parts = vec![
                ("frame_flow", self.frame_flow_loss(&items, seed)?),
                ("traj_flow", self.trajectory_flow_loss(&items, seed)?),
            ];
            return total_of(parts);
        }
        let mut parts = self.geometry_loss(&zh, batch)?;
        if refining {
            return total_of(parts);
        }
        parts.push(("rgb", self.rgb_loss(&z, &zh, &tokens, batch)?));
        parts.push(("ego", self.ego_loss(&z, &zh, batch)?));

        let t = z.dim(2)?;
        let sig = sigreg::sigreg(&z.reshape((b * frames * t, c))?, SIGREG_DIRECTIONS, seed)?;
        parts.push(("sigreg", (sig * SIGREG_LAMBDA)?));

        total_of(parts)
    }

    /// The dynamic encoder's weights for the steps of `objective`: trained in stage 1, frozen
    /// (and, for the refinement, rounded as shipped) after it.
    fn dynamic_encoder_vars(&self, objective: Objective) -> Result<Vars<'static>> {
        let shipped = unidwm_models::weights::SHIPPED_DTYPE;
        // Stage 2 trains the DiTs on a fixed z: with the flow losses' gradients reaching the
        // encoder (Eq. 9 trained jointly), depth AbsRel went from 0.29 to 0.70 within 75 steps
        // here, so the encoder and decoders stay as stage 1 left them (a stop-gradient).
        let dyn_params = self.params(Component::DynamicEncoder);
        Ok(match objective {
            Objective::World => dyn_params.var_builder(),
            Objective::GeometryRefinement => dyn_params.frozen_var_builder_rounded(shipped)?,
            Objective::Flows => dyn_params.frozen_var_builder()?,
            Objective::Autoencoder => {
                return Err(Error::internal("stage 0 trains no world component"))
            }
            Objective::FrameRefinement => {
                return Err(Error::internal(
                    "the frame refinement trains on stage 2's rendered set",
                ))
            }
        })
    }

    /// The RGB loss on world states `z` `[B, n + 1, T, c]` (`zh`: the history's) of the static
    /// `tokens` `[B, n + 1, l, c]` of `batch`.
    fn rgb_loss(&self, z: &Tensor, zh: &Tensor, tokens: &Tensor, batch: &Batch) -> Result<Tensor> {
        let cfg = &self.config;
        let b = batch.rgb.dim(0)?;
        let n = zh.dim(1)?;
        let (gh, gw) = cfg.grid();
        let l = gh * gw;
        let patch = cfg.static_encoder.token_patch;
        let c = cfg.static_encoder.channels;
        // z's patch tokens stay in the latent space the frozen DC-AE decoder reads, for every
        // frame; and RGB L1 through that decoder on the last history frame (gradients reach z).
        let last = zh
            .narrow(1, n - 1, 1)?
            .narrow(2, 0, l)?
            .reshape((b, l, c))?;
        let decoder = DcAe::new(dcae_config(&self.arch)?, self.static_params.var_builder())?.0;
        let image = decoder.decode(&decoder.tokens_to_latent(&last, (gh, gw), patch)?)?;
        let target = batch.rgb.narrow(1, n - 1, 1)?.squeeze(1)?;
        let rgb_loss = (losses::mse(&z.narrow(2, 0, l)?, tokens)?
            + losses::image_l1_with_edges(&image, &target)?)?;
        Ok(rgb_loss)
    }

    /// The ego-pose loss on world states `z` `[B, n + 1, T, c]` (`zh`: the history's).
    fn ego_loss(&self, z: &Tensor, zh: &Tensor, batch: &Batch) -> Result<Tensor> {
        let n = zh.dim(1)?;
        // Ego poses in EGO_LOSS_UNIT, of the history window and of the window shifted by one
        // frame (history frames 1..n and the next frame, origin at the next frame): `predict`
        // decodes a generated frame's pose in the shifted window, whose world states carry the
        // encoder's frame positions 1..n. Trained on the history window alone, the decoder
        // was 0.27 m off on history poses and 0.90 m on the true next frame's.
        let unit = Tensor::new(&EGO_LOSS_UNIT, &self.device)?;
        let ego = EgoDecoder::new(
            &self.config.ego_decoder,
            self.params(Component::EgoDecoder).var_builder(),
        )?;
        let pose_loss = |z: &Tensor, truth: &Tensor| -> Result<Tensor> {
            losses::mse(
                &ego.forward(z)?.broadcast_div(&unit)?,
                &truth.broadcast_div(&unit)?,
            )
        };
        Ok(((pose_loss(zh, &batch.history_poses)?
            + pose_loss(&z.narrow(1, 1, n)?, &batch.next_window_poses)?)?
            * 0.5)?)
    }

    /// VGGT's depth and point losses on the world states `zh` `[B, n, T, c]` of the history.
    fn geometry_loss(&self, zh: &Tensor, batch: &Batch) -> Result<Vec<(&'static str, Tensor)>> {
        let (b, _, _, h, w) = batch.rgb.dims5()?;
        let n = zh.dim(1)?;
        let (gh, gw) = self.config.grid();
        let mut parts = Vec::new();
        // Geometry is supervised on the most recent frames only (the decoder is shared across
        // frames, and its full-resolution head dominates the step time).
        let m = n.min(GEOMETRY_FRAMES);
        let zg = zh.narrow(1, n - m, m)?;

        // Geometry: VGGT's losses on depth and points.
        let geo = GeometryDecoder::new(
            &self.config.geometry_decoder,
            self.params(Component::GeometryDecoder).var_builder(),
        )?;
        let raw = geo.forward_raw(&zg, (gh, gw), (h, w))?; // [B m, H, W, 6]
        let recent = |t: &Tensor| t.narrow(1, n - m, m);
        let valid = recent(&batch.valid)?.reshape((b * m, h, w))?;
        let unit = GEOMETRY_UNIT_M;
        let log_depth = raw.narrow(3, 0, 1)?;
        let depth = log_depth.exp()?;
        let depth_conf = losses::expp1(&raw.narrow(3, 1, 1)?.squeeze(3)?)?;
        let gt_depth = recent(&batch.depth)?.reshape((b * m, h, w, 1))?;
        let depth_diff = ((depth - &gt_depth)? / unit)?;
        let depth_loss = (losses::confidence_weighted(
            &depth_diff.abs()?.squeeze(3)?,
            &depth_conf,
            &valid,
            CONF_ALPHA,
        )? + losses::gradient_term(&depth_diff, &depth_conf, &valid)?)?;
        // The head predicts log-depth, so an L1 on it is the relative error that AbsRel
        // measures; VGGT's metric-unit terms alone under-weight near surfaces.
        let gt_log = (gt_depth.clamp(1e-3, f64::MAX)?.log()? * &valid.unsqueeze(3)?)?;
        let log_err = (log_depth - gt_log)?.abs()?.squeeze(3)?;
        let depth_loss = (depth_loss + losses::masked_mean(&log_err, &valid)?)?;
        parts.push(("depth", depth_loss));
        let points = losses::inv_log(&raw.narrow(3, 2, 3)?)?;
        let points_conf = losses::expp1(&raw.narrow(3, 5, 1)?.squeeze(3)?)?;
        let gt_points = recent(&batch.points)?.reshape((b * m, h, w, 3))?;
        let point_diff = ((points - gt_points)? / unit)?;
        let point_err = (point_diff.sqr()?.sum(D::Minus1)? + 1e-8)?.sqrt()?;
        let point_loss =
            (losses::confidence_weighted(&point_err, &points_conf, &valid, CONF_ALPHA)?
                + losses::gradient_term(&point_diff, &points_conf, &valid)?)?;
        parts.push(("points", point_loss));
        Ok(parts)
    }
}
