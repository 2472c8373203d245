//! The request-level API shared by the CLI and the server: `plan`, `reconstruct` and `predict`
//! on a sequence of frames with their ego status and the current driving command.
//!
//! Stages (each public, so benchmarks can time them): static encoder -> static tokens + ego
//! token -> dynamic encoder (z) -> decoders / trajectory DiT / frame DiT rollout.

use std::sync::Arc;

use candle_core::{Device, Tensor};
use image::RgbImage;

use crate::reproject::ReprojectionSource;
use crate::request::{
    FrameRender, History, ModelLimits, PlanRequest, PredictRequest, ReconstructRequest, Sampling,
};
use unidwm_core::domain::{
    compose_poses, invert_pose, DrivingCommand, EgoStatus, Pose, COMMAND_DIM, EGO_STATUS_DIM,
    ORIGIN,
};
use unidwm_core::error::{Error, Result};
use unidwm_core::plan_guard::{guard_plan, obstacle_points, PlanGuardConfig};
use unidwm_models::flow::{seeded_noise, Euler};
use unidwm_models::frame_dit::FrameContext;
use unidwm_models::geometry_decoder::Geometry;
use unidwm_models::image_input::ModelFrame;
use unidwm_models::static_encoder::StaticEncoder;
use unidwm_models::trajectory_dit::TrajectoryContext;
use unidwm_models::world_model::{RgbDecoder, WorldModel, WorldModelConfig};

pub use crate::answer::{
    FrameGeometry, PlanResponse, PredictResponse, PredictedFrame, ReconstructResponse, RgbFrame,
    Trajectory,
};

/// A history after the static and dynamic encoders.
pub struct EncodedHistory {
    /// z: `[1, n, l + 1, c]`.
    pub latent: Tensor,
    /// The command one-hot `[1, 4]`.
    pub command: Tensor,
    /// The ego status the latent was encoded with, `[1, n, 8]`.
    pub ego_status: Tensor,
    /// `(height, width)` of the frames, depth and point maps answered for it: the size its
    /// frames arrived in ([`History::answer_size`]); the model's own size for a window of
    /// tokens, or for a plan's history too large for maps (plans answer none).
    pub answer_size: (usize, usize),
    /// The newest frame as it arrived, where the history kept it ([`History::last_image`]).
    pub last_image: Option<Arc<RgbImage>>,
}

/// The world model behind the request API. It takes only requests that passed the contract
/// ([`crate::request`]), so it checks no user input itself; what it does check are its own
/// invariants, which fail as [`Error::Internal`].
pub struct Pipeline {
    model: WorldModel,
}

fn to_vec(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.flatten_all()?.to_vec1::<f32>()?)
}

/// Seed offset of the trajectory DiT's noise: its own stream, apart from the frame DiT's.
const TRAJECTORY_NOISE_STREAM: u64 = 0x7261_6a65_6374_6f72;

impl Pipeline {
    pub fn new(model: WorldModel) -> Self {
        Self { model }
    }

    pub fn model(&self) -> &WorldModel {
        &self.model
    }

    pub fn config(&self) -> &WorldModelConfig {
        &self.model.config
    }

    /// What the request contract checks requests against.
    pub fn limits(&self) -> ModelLimits {
        ModelLimits::new(
            self.config().history_frames,
            (self.config().input.height, self.config().input.width),
        )
    }

    fn device(&self) -> &Device {
        &self.model.device
    }

    /// Static encoder: images to static tokens `[1, n, l, c]`.
    pub fn static_tokens(&self, frames: &[ModelFrame]) -> Result<Tensor> {
        Ok(self.static_tokens_batch(&[frames])?.remove(0))
    }

    /// Images resized to the model's input size, as requests hold their frames.
    pub fn model_frames(&self, images: &[RgbImage]) -> Vec<ModelFrame> {
        let cfg = self.config();
        let (h, w) = (cfg.input.height, cfg.input.width);
        images
            .iter()
            .map(|image| ModelFrame::from_rgb(image, h, w))
            .collect()
    }

    /// Static encoder over the frames of several requests in one forward pass (the server's
    /// dynamic batching): tokens `[1, n_i, l, c]` for each request.
    pub fn static_tokens_batch(&self, frame_sets: &[&[ModelFrame]]) -> Result<Vec<Tensor>> {
        let all: Vec<&ModelFrame> = frame_sets.iter().flat_map(|f| f.iter()).collect();
        let enc = &self.model.static_encoder;
        let features = enc.encode_frames(&all, self.device())?.features;
        let mut start = 0;
        let mut out = Vec::with_capacity(frame_sets.len());
        for frames in frame_sets {
            out.push(self.features_to_tokens(&features.narrow(0, start, frames.len())?)?);
            start += frames.len();
        }
        Ok(out)
    }

    /// Static encoder outputs to tokens `[1, n, l, c]`: DINOv3 patch tokens (class and register
    /// tokens dropped), or the scaled DC-AE latent as tokens.
    pub fn features_to_tokens(&self, features: &Tensor) -> Result<Tensor> {
        let (gh, gw) = self.config().grid();
        let l = gh * gw;
        let tokens = match &self.model.static_encoder {
            StaticEncoder::Dinov3(_) => {
                let (_, t, _) = features.dims3()?;
                features.narrow(1, t - l, l)?
            }
            StaticEncoder::DcAe(m) => {
                m.latent_to_tokens(features, self.config().static_encoder.token_patch)?
            }
        };
        Ok(tokens.unsqueeze(0)?.contiguous()?)
    }

    /// Ego status vectors `[1, n, 8]` and the command one-hot `[1, 4]`.
    pub fn ego_tensors(&self, history: &History) -> Result<(Tensor, Tensor)> {
        self.status_tensors(history.ego(), history.command())
    }

    /// [`Pipeline::ego_tensors`] of per-frame statuses and the current command.
    fn status_tensors(
        &self,
        ego: &[EgoStatus],
        command: DrivingCommand,
    ) -> Result<(Tensor, Tensor)> {
        let data: Vec<f32> = ego.iter().flat_map(|s| s.vector(command)).collect();
        let d = self.device();
        Ok((
            Tensor::from_vec(data, (1, ego.len(), EGO_STATUS_DIM), d)?,
            Tensor::from_vec(command.one_hot().to_vec(), (1, COMMAND_DIM), d)?,
        ))
    }

    /// Dynamic encoder on static tokens and ego status: z `[1, n, l + 1, c]`.
    pub fn dynamic(&self, static_tokens: &Tensor, ego_status: &Tensor) -> Result<Tensor> {
        let enc = &self.model.dynamic_encoder;
        enc.forward(&enc.tokens(static_tokens, ego_status)?)
    }

    /// Static and dynamic encoders.
    pub fn encode(&self, history: &History) -> Result<EncodedHistory> {
        let tokens = self.static_tokens(history.frames())?;
        self.encode_tokens(history, &tokens)
    }

    /// The dynamic encoder on static tokens already computed for the history.
    pub fn encode_tokens(&self, history: &History, tokens: &Tensor) -> Result<EncodedHistory> {
        let encoded = self.encode_window(tokens, history.ego(), history.command())?;
        Ok(self.answered_at_source_size(encoded, history))
    }

    /// `encoded` with the answer size of the history it encodes.
    fn answered_at_source_size(
        &self,
        encoded: EncodedHistory,
        history: &History,
    ) -> EncodedHistory {
        EncodedHistory {
            answer_size: history.answer_size().unwrap_or(encoded.answer_size),
            last_image: history.last_image().cloned(),
            ..encoded
        }
    }

    /// The model's working `(height, width)`.
    pub fn working_size(&self) -> (usize, usize) {
        (self.config().input.height, self.config().input.width)
    }

    /// The dynamic encoder over several histories of the same length as one batched forward
    /// pass, each with its static tokens `[1, n, l, c]`. Each result equals
    /// [`Pipeline::encode_tokens`] of that history alone.
    pub fn encode_tokens_batch(
        &self,
        items: &[(&History, &Tensor)],
    ) -> Result<Vec<EncodedHistory>> {
        let Some(((first, _), rest)) = items.split_first() else {
            return Ok(Vec::new());
        };
        if rest.is_empty() {
            return Ok(vec![self.encode_tokens(items[0].0, items[0].1)?]);
        }
        let n = first.frames().len();
        if rest.iter().any(|(h, _)| h.frames().len() != n) {
            return Err(Error::internal(
                "histories of different lengths cannot batch",
            ));
        }
        let statuses = items
            .iter()
            .map(|(h, _)| self.ego_tensors(h))
            .collect::<Result<Vec<_>>>()?;
        let tokens = Tensor::cat(&items.iter().map(|(_, t)| *t).collect::<Vec<_>>(), 0)?;
        let ego = Tensor::cat(&statuses.iter().map(|(e, _)| e).collect::<Vec<_>>(), 0)?;
        let latent = self.dynamic(&tokens, &ego)?;
        statuses
            .into_iter()
            .enumerate()
            .map(|(i, (ego_status, command))| {
                let encoded = EncodedHistory {
                    latent: latent.narrow(0, i, 1)?,
                    command,
                    ego_status,
                    answer_size: self.working_size(),
                    last_image: None,
                };
                Ok(self.answered_at_source_size(encoded, items[i].0))
            })
            .collect()
    }

    /// The dynamic encoder on a window's static tokens `[1, n, l, c]`, one ego status per frame
    /// and the current command: what a streaming session keeps instead of its frames.
    pub fn encode_window(
        &self,
        tokens: &Tensor,
        ego: &[EgoStatus],
        command: DrivingCommand,
    ) -> Result<EncodedHistory> {
        let n = tokens.dim(1)?;
        if n == 0 || n != ego.len() {
            return Err(Error::internal(format!(
                "a window of {n} frames with {} ego statuses",
                ego.len()
            )));
        }
        let (ego, command) = self.status_tensors(ego, command)?;
        Ok(EncodedHistory {
            latent: self.dynamic(tokens, &ego)?,
            command,
            ego_status: ego,
            answer_size: self.working_size(),
            last_image: None,
        })
    }

    /// Geometry decoder on z `[1, n, T, c]`: one [`FrameGeometry`] per frame. `poses[i]` is
    /// frame i's ego pose in the current ego frame (see [`Pipeline::place_points`]).
    pub fn geometry(&self, z: &Tensor, poses: &[Pose]) -> Result<Vec<FrameGeometry>> {
        let n = z.dim(1)?;
        if poses.len() != n {
            return Err(Error::internal(format!(
                "geometry of {n} frames with {} poses",
                poses.len()
            )));
        }
        Ok(self
            .unplaced_geometry(z)?
            .into_iter()
            .zip(poses)
            .map(|(geometry, &pose)| self.placed(geometry, pose))
            .collect())
    }

    /// The geometry decoder's output per frame of z `[1, n, T, c]`, its points those of the
    /// point head until [`Pipeline::place_points`] places them.
    fn unplaced_geometry(&self, z: &Tensor) -> Result<Vec<FrameGeometry>> {
        let cfg = self.config();
        let (h, w) = (cfg.input.height, cfg.input.width);
        let Geometry {
            depth,
            depth_conf,
            points,
            points_conf,
        } = self.model.geometry_decoder.forward(z, cfg.grid(), (h, w))?;
        (0..z.dim(1)?)
            .map(|i| {
                let frame = |t: &Tensor| to_vec(&t.get(0)?.get(i)?);
                Ok(FrameGeometry {
                    height: h,
                    width: w,
                    depth: frame(&depth)?,
                    depth_conf: frame(&depth_conf)?,
                    points: frame(&points)?,
                    points_conf: frame(&points_conf)?,
                })
            })
            .collect()
    }

    /// With a `camera` section in the model's config, sets a frame's points to its depth
    /// unprojected through that camera at ego pose `pose` (in the current ego frame), and their
    /// confidence to the depth's. VGGT's README recommends the same ("usually leads to more
    /// accurate 3D points than point map branch"; its viewer defaults to it), and here it is:
    /// see `docs/architecture.md` (point maps). Without a camera the point head's output stands.
    pub fn place_points(&self, geometry: &mut FrameGeometry, pose: Pose) {
        if let Some(camera) = &self.config().camera {
            geometry.points =
                camera.unproject(&geometry.depth, geometry.height, geometry.width, pose);
            geometry.points_conf.clone_from(&geometry.depth_conf);
        }
    }

    /// [`Pipeline::place_points`] of a frame's own geometry.
    fn placed(&self, mut geometry: FrameGeometry, pose: Pose) -> FrameGeometry {
        self.place_points(&mut geometry, pose);
        geometry
    }

    /// A frame's unplaced geometry at its answer's `size`, placed at `pose`: the maps resampled
    /// before the points are placed, so that with a camera every point is its pixel's depth
    /// unprojected at that size. With a camera the point head's maps are not resampled, since
    /// the placing replaces them.
    fn answered(&self, geometry: FrameGeometry, size: (usize, usize), pose: Pose) -> FrameGeometry {
        self.placed(self.resampled_to_place(geometry, size), pose)
    }

    /// [`Pipeline::answered`] before the placing: the maps at `size`, with a camera less the
    /// point head's (the placing replaces them).
    fn resampled_to_place(
        &self,
        mut geometry: FrameGeometry,
        size: (usize, usize),
    ) -> FrameGeometry {
        if self.config().camera.is_some() {
            geometry.points.clear();
            geometry.points_conf.clear();
        }
        geometry.resampled(size)
    }

    /// RGB decoder on z: images `[1, n, 3, H, W]` in [-1, 1] (unclipped).
    pub fn rgb(&self, z: &Tensor) -> Result<Tensor> {
        let cfg = self.config();
        match &self.model.rgb_decoder {
            RgbDecoder::PixelVit(d) => d.forward(z, cfg.grid()),
            RgbDecoder::StaticDcAe => {
                let StaticEncoder::DcAe(m) = &self.model.static_encoder else {
                    return Err(Error::internal(
                        "the DC-AE RGB decoder needs a DC-AE encoder",
                    ));
                };
                let (b, n, t, c) = z.dims4()?;
                // The ego token (last) has no pixels.
                let tokens = z.narrow(2, 0, t - 1)?.reshape((b * n, t - 1, c))?;
                let latent =
                    m.tokens_to_latent(&tokens, cfg.grid(), cfg.static_encoder.token_patch)?;
                let img = m.decode(&latent)?;
                let (_, ch, h, w) = img.dims4()?;
                Ok(img.reshape((b, n, ch, h, w))?)
            }
        }
    }

    /// Ego decoder on z: `(x, y, heading)` per frame.
    pub fn ego_poses(&self, z: &Tensor) -> Result<Vec<Pose>> {
        let poses = self
            .model
            .ego_decoder
            .forward(z)?
            .get(0)?
            .to_vec2::<f32>()?;
        Ok(poses.into_iter().map(|p| [p[0], p[1], p[2]]).collect())
    }

    /// Trajectory DiT conditioned on the last frame of z (and the ego status of the history).
    pub fn trajectory(&self, enc: &EncodedHistory, sampling: &Sampling) -> Result<Trajectory> {
        let mut sampler = self.start_trajectory(enc, sampling)?;
        while !sampler.done() {
            self.trajectory_steps(&mut [&mut sampler])?;
        }
        self.finish_trajectory(sampler)
    }

    /// The Euler state of a trajectory before its first step.
    pub fn start_trajectory(
        &self,
        enc: &EncodedHistory,
        sampling: &Sampling,
    ) -> Result<TrajectorySampler> {
        let z = &enc.latent;
        let cfg = self.config();
        let dit = &self.model.trajectory_dit;
        let steps = sampling.steps().unwrap_or(cfg.sampling.trajectory_steps);
        let n = z.dim(1)?;
        let context = dit.context(&z.get(0)?.narrow(0, n - 1, 1)?, &enc.ego_status)?;
        let noise = (seeded_noise(
            (1, cfg.trajectory_dit.poses, 3),
            sampling.seed() ^ TRAJECTORY_NOISE_STREAM,
            self.device(),
        )? * f64::from(cfg.sampling.trajectory_temperature))?;
        Ok(TrajectorySampler {
            euler: Euler::new(noise, steps)?,
            context,
            command: enc.command.clone(),
            guard: self.guard_input(enc)?,
        })
    }

    /// What the model's plan guard reads of a history, with a `plan_guard` section: what
    /// stands on the road in the newest frame's predicted depth, and the ego's speed.
    fn guard_input(&self, enc: &EncodedHistory) -> Result<Option<GuardInput>> {
        let cfg = self.config();
        let (Some(guard), Some(camera)) = (cfg.plan_guard, cfg.camera) else {
            return Ok(None);
        };
        let n = enc.latent.dim(1)?;
        let newest = self.unplaced_geometry(&enc.latent.narrow(1, n - 1, 1)?)?;
        let Some(newest) = newest.first() else {
            return Ok(None);
        };
        let size = (newest.height, newest.width);
        let status = enc.ego_status.get(0)?.get(n - 1)?.to_vec1::<f32>()?;
        Ok(Some(GuardInput {
            config: guard,
            points: obstacle_points(&camera, &guard, &newest.depth, size),
            speed: status[0].hypot(status[1]),
        }))
    }

    /// One Euler step of each sampler that is not done, as one batched forward pass. A
    /// trajectory's result does not depend on what it was batched with.
    pub fn trajectory_steps(&self, samplers: &mut [&mut TrajectorySampler]) -> Result<()> {
        let mut active: Vec<&mut TrajectorySampler> = samplers
            .iter_mut()
            .filter(|s| !s.done())
            .map(|s| &mut **s)
            .collect();
        if active.is_empty() {
            return Ok(());
        }
        let x = Tensor::cat(&active.iter().map(|s| s.euler.x()).collect::<Vec<_>>(), 0)?;
        let taus: Vec<f32> = active.iter().map(|s| s.euler.tau()).collect();
        let command = Tensor::cat(&active.iter().map(|s| &s.command).collect::<Vec<_>>(), 0)?;
        let context =
            TrajectoryContext::cat(&active.iter().map(|s| &s.context).collect::<Vec<_>>())?;
        let v = self
            .model
            .trajectory_dit
            .velocity(&x, &taus, &command, &context)?;
        for (i, s) in active.iter_mut().enumerate() {
            s.euler.advance(&v.narrow(0, i, 1)?)?;
        }
        Ok(())
    }

    /// The trajectory a finished sampler reached, in metres and radians.
    pub fn finish_trajectory(&self, sampler: TrajectorySampler) -> Result<Trajectory> {
        let cfg = self.config();
        let scale = Tensor::new(&cfg.trajectory.pose_scale, self.device())?;
        let rows = sampler
            .euler
            .x()
            .broadcast_mul(&scale)?
            .get(0)?
            .to_vec2::<f32>()?;
        let poses: Vec<Pose> = rows.into_iter().map(|p| [p[0], p[1], p[2]]).collect();
        if poses.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::internal(
                "the trajectory DiT produced non-finite poses",
            ));
        }
        let interval_s = cfg.trajectory.interval_s;
        let (poses, guard) = match &sampler.guard {
            Some(g) => {
                let (poses, outcome) =
                    guard_plan(&g.config, &poses, interval_s, g.speed, &g.points);
                tracing::debug!(
                    speed = g.speed,
                    obstacle_m = ?outcome.obstacle_m,
                    braked = outcome.braked,
                    "plan guard"
                );
                (poses, Some(outcome))
            }
            None => (poses, None),
        };
        Ok(Trajectory {
            poses,
            interval_s,
            guard,
        })
    }

    /// Generates `count` future latents after z (each `[1, 1, T, c]`), sliding the history
    /// window of `history_frames` frames.
    pub fn rollout(
        &self,
        z: &Tensor,
        command: &Tensor,
        count: usize,
        sampling: &Sampling,
    ) -> Result<Vec<Tensor>> {
        let mut rollout = self.start_rollout(z, command, count, sampling)?;
        while !rollout.done() {
            self.rollout_steps(&mut [&mut rollout])?;
        }
        Ok(rollout.generated)
    }

    /// A rollout of `count` frames before its first step.
    pub fn start_rollout(
        &self,
        z: &Tensor,
        command: &Tensor,
        count: usize,
        sampling: &Sampling,
    ) -> Result<Rollout> {
        Ok(Rollout {
            window: z.clone(),
            command: command.clone(),
            count,
            steps: sampling
                .steps()
                .unwrap_or(self.config().sampling.frame_steps),
            seed: sampling.seed(),
            frame: None,
            generated: Vec::with_capacity(count),
        })
    }

    /// One Euler step of the next frame of each rollout that is not done; rollouts whose
    /// windows have the same length share one batched forward pass. A rollout starting a frame
    /// first computes its history's context (the keys and values the steps attend to).
    pub fn rollout_steps(&self, rollouts: &mut [&mut Rollout]) -> Result<()> {
        let cfg = self.config();
        let dit = &self.model.frame_dit;
        let mut active: Vec<&mut Rollout> = rollouts
            .iter_mut()
            .filter(|r| !r.done())
            .map(|r| &mut **r)
            .collect();
        for r in active.iter_mut().filter(|r| r.frame.is_none()) {
            let (_, _, t, c) = r.window.dims4()?;
            let k = r.generated.len() as u64;
            let noise = (seeded_noise((1, 1, t, c), r.seed.wrapping_add(k), self.device())?
                * f64::from(cfg.sampling.frame_temperature))?;
            r.frame = Some(FrameSampler {
                context: dit.context(&r.window, &r.command)?,
                euler: Euler::shifted(noise, r.steps, cfg.sampling.frame_time_shift)?,
            });
        }
        let frames_of = |r: &Rollout| r.frame.as_ref().map_or(0, |f| f.context.frames());
        let mut lengths: Vec<usize> = active.iter().map(|r| frames_of(r)).collect();
        lengths.sort_unstable();
        lengths.dedup();
        for n in lengths {
            let mut group: Vec<&mut &mut Rollout> =
                active.iter_mut().filter(|r| frames_of(r) == n).collect();
            let frames: Vec<&FrameSampler> = group
                .iter()
                .map(|r| r.frame.as_ref().expect("started above"))
                .collect();
            let x = Tensor::cat(&frames.iter().map(|f| f.euler.x()).collect::<Vec<_>>(), 0)?;
            let taus: Vec<f32> = frames.iter().map(|f| f.euler.tau()).collect();
            let context =
                FrameContext::cat(&frames.iter().map(|f| &f.context).collect::<Vec<_>>())?;
            let command = Tensor::cat(&group.iter().map(|r| &r.command).collect::<Vec<_>>(), 0)?;
            let v = dit.velocity(&x, &taus, &command, &context)?;
            for (i, r) in group.iter_mut().enumerate() {
                let frame = r.frame.as_mut().expect("started above");
                frame.euler.advance(&v.narrow(0, i, 1)?)?;
                if frame.euler.done() {
                    let next = r.frame.take().expect("started above").euler.into_x();
                    r.window = Tensor::cat(&[&r.window, &next], 1)?;
                    let n = r.window.dim(1)?;
                    if n > cfg.history_frames {
                        r.window =
                            r.window
                                .narrow(1, n - cfg.history_frames, cfg.history_frames)?;
                    }
                    r.generated.push(next);
                }
            }
        }
        Ok(())
    }

    /// The planned trajectory for the request.
    pub fn plan(&self, request: &PlanRequest) -> Result<PlanResponse> {
        self.plan_encoded(&self.encode(&request.history)?, &request.sampling)
    }

    /// [`Pipeline::plan`] after [`Pipeline::encode`].
    pub fn plan_encoded(&self, enc: &EncodedHistory, sampling: &Sampling) -> Result<PlanResponse> {
        Ok(PlanResponse {
            trajectory: self.trajectory(enc, sampling)?,
        })
    }

    /// Depth, points, confidences and ego poses of every input frame.
    pub fn reconstruct(&self, request: &ReconstructRequest) -> Result<ReconstructResponse> {
        self.reconstruct_encoded(&self.encode(&request.history)?)
    }

    /// [`Pipeline::reconstruct`] after [`Pipeline::encode`].
    pub fn reconstruct_encoded(&self, enc: &EncodedHistory) -> Result<ReconstructResponse> {
        Ok(self.reconstruct_encoded_batch(&[enc])?.remove(0))
    }

    /// [`Pipeline::reconstruct_encoded`] of several histories, the geometry decoder running
    /// once over all their frames (it decodes each frame on its own).
    pub fn reconstruct_encoded_batch(
        &self,
        encoded: &[&EncodedHistory],
    ) -> Result<Vec<ReconstructResponse>> {
        if encoded.is_empty() {
            return Ok(Vec::new());
        }
        let latents: Vec<&Tensor> = encoded.iter().map(|e| &e.latent).collect();
        let ego_poses = encoded
            .iter()
            .map(|e| self.ego_poses(&e.latent))
            .collect::<Result<Vec<_>>>()?;
        // Points go into the current frame: each decoded pose relative to the decoded pose of
        // the last frame, which is the origin by definition.
        let placements: Vec<Pose> = ego_poses
            .iter()
            .flat_map(|poses| {
                let current = invert_pose(poses.last().copied().unwrap_or(ORIGIN));
                poses.iter().map(move |&p| compose_poses(current, p))
            })
            .collect();
        let mut frames = self
            .unplaced_geometry(&Tensor::cat(&latents, 1)?)?
            .into_iter()
            .zip(placements);
        encoded
            .iter()
            .zip(ego_poses)
            .map(|(enc, ego_poses)| {
                Ok(ReconstructResponse {
                    frames: frames
                        .by_ref()
                        .take(enc.latent.dim(1)?)
                        .map(|(g, pose)| self.answered(g, enc.answer_size, pose))
                        .collect(),
                    ego_poses,
                })
            })
            .collect()
    }

    /// The next frames (latent, image, geometry, ego pose) and the trajectory.
    pub fn predict(&self, request: &PredictRequest) -> Result<PredictResponse> {
        self.predict_encoded(&self.encode(&request.history)?, request)
    }

    /// [`Pipeline::predict`] after [`Pipeline::encode`].
    pub fn predict_encoded(
        &self,
        enc: &EncodedHistory,
        request: &PredictRequest,
    ) -> Result<PredictResponse> {
        let trajectory = self.trajectory(enc, &Self::predict_plan_sampling(request)?)?;
        let next = self.rollout(
            &enc.latent,
            &enc.command,
            request.horizon(),
            &request.sampling,
        )?;
        let decoded = next
            .iter()
            .map(|z| self.decode_generated(z))
            .collect::<Result<Vec<_>>>()?;
        self.predicted(enc, request.render, trajectory, &next, decoded)
    }

    /// How a predict plans: with the model's default steps and the request's seed.
    pub fn predict_plan_sampling(request: &PredictRequest) -> Result<Sampling> {
        Ok(Sampling::new(None, request.sampling.seed())?)
    }

    /// The image and geometry of one generated latent `[1, 1, T, c]`, its points unplaced
    /// until [`Pipeline::predicted`] knows the frame's pose.
    pub fn decode_generated(&self, z: &Tensor) -> Result<(RgbFrame, FrameGeometry)> {
        let image = to_rgb(&self.rgb(z)?.get(0)?.get(0)?)?;
        let geometry = self
            .unplaced_geometry(z)?
            .pop()
            .ok_or_else(|| Error::internal("no geometry for a generated frame"))?;
        Ok((image, geometry))
    }

    /// A predict's answer from its trajectory, its generated latents and their decoded images
    /// and geometry ([`Pipeline::decode_generated`]), its frames drawn as `render` says.
    ///
    /// A reprojected frame is drawn at the plan's pose for its time, and its maps are placed
    /// there: with the ego status sent, the plan's first pose was 0.04 m and 0.05 degrees from
    /// the truth on validation seeds, the generated frame's decoded pose 0.17 m and 1.3
    /// degrees. A frame past the plan's last pose, or a decoded one, is at its decoded pose.
    pub fn predicted(
        &self,
        enc: &EncodedHistory,
        render: FrameRender,
        trajectory: Trajectory,
        next: &[Tensor],
        decoded: Vec<(RgbFrame, FrameGeometry)>,
    ) -> Result<PredictResponse> {
        let future_z = Tensor::cat(next, 1)?; // [1, k, T, c]
        let decoded_poses = self.generated_ego_poses(&enc.latent, &future_z)?;
        let source = match render {
            FrameRender::Reprojected => self.reprojection_source(enc)?,
            FrameRender::Decoded => None,
        };
        let (_, _, t, c) = future_z.dims4()?;
        let frames = next
            .iter()
            .zip(decoded)
            .enumerate()
            .map(|(k, (z, (image, geometry)))| {
                let image = image.resampled(enc.answer_size);
                let geometry = self.resampled_to_place(geometry, enc.answer_size);
                let (image, ego_pose) = match (&source, trajectory.poses.get(k)) {
                    (Some(source), Some(&pose)) => {
                        (source.draw(&geometry.depth, pose, image), pose)
                    }
                    _ => (image, decoded_poses[k]),
                };
                let geometry = self.placed(geometry, ego_pose);
                Ok(PredictedFrame {
                    latent_shape: [t, c],
                    latent: to_vec(z)?,
                    image,
                    geometry,
                    ego_pose,
                })
            })
            .collect::<Result<_>>()?;
        Ok(PredictResponse { frames, trajectory })
    }

    /// What a reprojected frame of `enc` is drawn from: its newest frame as it arrived and
    /// that frame's own depth at the same size. `None` where the model has no camera or the
    /// history kept no frame at the answer's size: the decoded frames stand.
    pub fn reprojection_source(&self, enc: &EncodedHistory) -> Result<Option<ReprojectionSource>> {
        let (Some(camera), Some(last)) = (self.config().camera, enc.last_image.clone()) else {
            return Ok(None);
        };
        let size = (last.height() as usize, last.width() as usize);
        if size != enc.answer_size {
            return Ok(None);
        }
        let n = enc.latent.dim(1)?;
        let last_depth = self
            .unplaced_geometry(&enc.latent.narrow(1, n - 1, 1)?)?
            .pop()
            .ok_or_else(|| Error::internal("no geometry for the newest frame"))?
            .depth_at(size);
        Ok(Some(ReprojectionSource {
            camera,
            last,
            last_depth,
        }))
    }

    /// The ego pose of each generated frame of `future` `[1, k, T, c]` after `history`
    /// `[1, n, T, c]`, in the current (last history) ego frame.
    ///
    /// The ego decoder was trained on windows of `history_frames` frames, giving every frame's
    /// pose in the window's last ego frame. So each generated frame is decoded in such a window
    /// ending at it (history and generated frames so far); its motion from the frame before it
    /// is read off the window's last two poses, and these motions chain from the current frame.
    fn generated_ego_poses(&self, history: &Tensor, future: &Tensor) -> Result<Vec<Pose>> {
        let n = history.dim(1)?;
        let all = Tensor::cat(&[history, future], 1)?;
        // A window needs a previous frame; with `history_frames` 1 training saw no motion.
        let window_frames = self.config().history_frames.max(2);
        let mut pose = [0.0; 3];
        let mut poses = Vec::with_capacity(future.dim(1)?);
        for end in n + 1..=all.dim(1)? {
            let len = end.min(window_frames);
            let decoded = self.ego_poses(&all.narrow(1, end - len, len)?)?;
            // Both poses are in the same decoded frame, so an offset of its origin cancels.
            let step = compose_poses(invert_pose(decoded[len - 2]), decoded[len - 1]);
            pose = compose_poses(pose, step);
            poses.push(pose);
        }
        Ok(poses)
    }
}

/// A trajectory being sampled for one request ([`Pipeline::trajectory_steps`]).
pub struct TrajectorySampler {
    euler: Euler,
    context: TrajectoryContext,
    command: Tensor,
    guard: Option<GuardInput>,
}

/// What a sampled plan is checked against ([`unidwm_core::plan_guard`]).
struct GuardInput {
    config: PlanGuardConfig,
    /// Ground positions of what stands on the road in the newest frame.
    points: Vec<[f32; 2]>,
    /// The ego's speed at the newest frame, m/s.
    speed: f32,
}

impl TrajectorySampler {
    pub fn done(&self) -> bool {
        self.euler.done()
    }

    /// Euler steps left.
    pub fn steps_left(&self) -> usize {
        self.euler.steps_left()
    }
}

/// The frame a rollout is sampling, with its history's context.
struct FrameSampler {
    context: FrameContext,
    euler: Euler,
}

/// Future latents being generated for one request ([`Pipeline::rollout_steps`]).
pub struct Rollout {
    /// The latest `history_frames` frames, generated ones included.
    window: Tensor,
    command: Tensor,
    count: usize,
    steps: usize,
    seed: u64,
    frame: Option<FrameSampler>,
    generated: Vec<Tensor>,
}

impl Rollout {
    pub fn done(&self) -> bool {
        self.generated.len() == self.count
    }

    /// The generated latents, each `[1, 1, T, c]`.
    pub fn into_generated(self) -> Vec<Tensor> {
        self.generated
    }
}

/// `[3, H, W]` in [-1, 1] to 8-bit RGB.
pub fn to_rgb(img: &Tensor) -> Result<RgbFrame> {
    let (_, h, w) = img.dims3()?;
    let unit = ((img.clamp(-1f32, 1f32)? + 1.0)? * 127.5)?;
    let data: Vec<u8> = unit
        .permute((1, 2, 0))?
        .flatten_all()?
        .to_vec1::<f32>()?
        .into_iter()
        .map(|v| v.round() as u8)
        .collect();
    Ok(RgbFrame {
        height: h,
        width: w,
        data,
    })
}
