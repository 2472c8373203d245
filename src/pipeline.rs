//! The request-level API shared by the CLI and the server: `plan`, `reconstruct` and `predict`
//! on a sequence of frames with their ego status and the current driving command.
//!
//! Stages (each public, so benchmarks can time them): static encoder -> static tokens + ego
//! token -> dynamic encoder (z) -> decoders / trajectory DiT / frame DiT rollout.

use candle_core::{Device, Tensor};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::domain::{
    compose_poses, invert_pose, DrivingCommand, EgoStatus, Pose, COMMAND_DIM, EGO_STATUS_DIM,
};
use crate::error::{Error, Result};
use crate::models::flow::{euler_sample, seeded_noise};
use crate::models::geometry_decoder::Geometry;
use crate::models::world_model::{RgbDecoder, WorldModel, WorldModelConfig};
use crate::request::{
    History, ModelLimits, PlanRequest, PredictRequest, ReconstructRequest, Sampling,
};
use crate::static_encoder::StaticEncoder;

/// `poses[i]` = `(x forward, y left, heading rad)` at `(i + 1) * interval_s` seconds, in the
/// current ego frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    pub poses: Vec<Pose>,
    pub interval_s: f32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanResponse {
    pub trajectory: Trajectory,
}

/// Geometry of one frame at the model's input resolution, row-major.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameGeometry {
    pub height: usize,
    pub width: usize,
    /// `[H * W]`, metres.
    pub depth: Vec<f32>,
    pub depth_conf: Vec<f32>,
    /// `[H * W * 3]`, camera frame.
    pub points: Vec<f32>,
    pub points_conf: Vec<f32>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReconstructResponse {
    pub frames: Vec<FrameGeometry>,
    /// `(x, y, heading)` per input frame, in the current ego frame.
    pub ego_poses: Vec<Pose>,
}

/// An RGB image, row-major `[H * W * 3]` bytes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RgbFrame {
    pub height: usize,
    pub width: usize,
    pub data: Vec<u8>,
}

impl RgbFrame {
    pub fn to_image(&self) -> Option<RgbImage> {
        RgbImage::from_raw(self.width as u32, self.height as u32, self.data.clone())
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PredictedFrame {
    /// `[tokens, channels]`, the generated latent z (ego token last).
    pub latent_shape: [usize; 2],
    pub latent: Vec<f32>,
    pub image: RgbFrame,
    pub geometry: FrameGeometry,
    /// The decoded ego pose of the frame, in the current ego frame.
    pub ego_pose: Pose,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PredictResponse {
    pub frames: Vec<PredictedFrame>,
    pub trajectory: Trajectory,
}

/// A history after the static and dynamic encoders.
pub struct EncodedHistory {
    /// z: `[1, n, l + 1, c]`.
    pub latent: Tensor,
    /// The command one-hot `[1, 4]`.
    pub command: Tensor,
    /// The ego status the latent was encoded with, `[1, n, 8]`.
    pub ego_status: Tensor,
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
        ModelLimits::new(self.config().history_frames)
    }

    fn device(&self) -> &Device {
        &self.model.device
    }

    /// Static encoder: images to static tokens `[1, n, l, c]`.
    pub fn static_tokens(&self, frames: &[RgbImage]) -> Result<Tensor> {
        Ok(self.static_tokens_batch(&[frames])?.remove(0))
    }

    /// Static encoder over the frames of several requests in one forward pass (the server's
    /// dynamic batching): tokens `[1, n_i, l, c]` for each request.
    pub fn static_tokens_batch(&self, frame_sets: &[&[RgbImage]]) -> Result<Vec<Tensor>> {
        let cfg = self.config();
        let (h, w) = (cfg.input.height, cfg.input.width);
        let all: Vec<RgbImage> = frame_sets.iter().flat_map(|f| f.iter().cloned()).collect();
        let enc = &self.model.static_encoder;
        let features = enc.encode_images(&all, h, w, self.device())?.features;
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
            StaticEncoder::DcAe(m) => m.latent_to_tokens(features)?,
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
        self.encode_window(tokens, history.ego(), history.command())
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
        })
    }

    /// Geometry decoder on z `[1, n, T, c]`.
    pub fn geometry(&self, z: &Tensor) -> Result<Vec<FrameGeometry>> {
        let cfg = self.config();
        let (h, w) = (cfg.input.height, cfg.input.width);
        let Geometry {
            depth,
            depth_conf,
            points,
            points_conf,
        } = self.model.geometry_decoder.forward(z, cfg.grid(), (h, w))?;
        let n = z.dim(1)?;
        (0..n)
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
                let img = m.decode(&m.tokens_to_latent(&tokens, cfg.grid())?)?;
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
        let (z, command) = (&enc.latent, &enc.command);
        let cfg = self.config();
        let dit = &self.model.trajectory_dit;
        let steps = sampling.steps().unwrap_or(cfg.sampling.trajectory_steps);
        let n = z.dim(1)?;
        let ctx = dit.context(&z.get(0)?.narrow(0, n - 1, 1)?, &enc.ego_status)?;
        let poses = cfg.trajectory_dit.poses;
        let noise = (seeded_noise(
            (1, poses, 3),
            sampling.seed() ^ TRAJECTORY_NOISE_STREAM,
            self.device(),
        )? * f64::from(cfg.sampling.trajectory_temperature))?;
        let x = euler_sample(noise, steps, |x, tau| {
            dit.velocity(x, &[tau], command, &ctx)
        })?;
        let scale = Tensor::new(&cfg.trajectory.pose_scale, self.device())?;
        let rows = x.broadcast_mul(&scale)?.get(0)?.to_vec2::<f32>()?;
        let poses: Vec<Pose> = rows.into_iter().map(|p| [p[0], p[1], p[2]]).collect();
        if poses.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::internal(
                "the trajectory DiT produced non-finite poses",
            ));
        }
        Ok(Trajectory {
            poses,
            interval_s: cfg.trajectory.interval_s,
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
        let cfg = self.config();
        let dit = &self.model.frame_dit;
        let steps = sampling.steps().unwrap_or(cfg.sampling.frame_steps);
        let (_, _, t, c) = z.dims4()?;
        let mut window = z.clone();
        let mut out = Vec::with_capacity(count);
        for k in 0..count {
            let ctx = dit.context(&window, command)?;
            let noise = (seeded_noise(
                (1, 1, t, c),
                sampling.seed().wrapping_add(k as u64),
                self.device(),
            )? * f64::from(cfg.sampling.frame_temperature))?;
            let next = euler_sample(noise, steps, |x, tau| dit.velocity(x, tau, command, &ctx))?;
            window = Tensor::cat(&[&window, &next], 1)?;
            let n = window.dim(1)?;
            if n > cfg.history_frames {
                window = window.narrow(1, n - cfg.history_frames, cfg.history_frames)?;
            }
            out.push(next);
        }
        Ok(out)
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
        Ok(ReconstructResponse {
            frames: self.geometry(&enc.latent)?,
            ego_poses: self.ego_poses(&enc.latent)?,
        })
    }

    /// The next frames (latent, image, geometry, ego pose) and the trajectory.
    pub fn predict(&self, request: &PredictRequest) -> Result<PredictResponse> {
        self.predict_encoded(&self.encode(&request.history)?, request)
    }

    /// [`Pipeline::predict`] after [`Pipeline::encode`]. The plan samples with the model's
    /// default steps and the request's seed.
    pub fn predict_encoded(
        &self,
        enc: &EncodedHistory,
        request: &PredictRequest,
    ) -> Result<PredictResponse> {
        let future = request.horizon();
        let sampling = &request.sampling;
        let plan_sampling = Sampling::new(None, sampling.seed())?;
        let trajectory = self.trajectory(enc, &plan_sampling)?;
        let next = self.rollout(&enc.latent, &enc.command, future, sampling)?;
        let future_z = Tensor::cat(&next, 1)?; // [1, k, T, c]
        let geometry = self.geometry(&future_z)?;
        let images = self.rgb(&future_z)?;
        let poses = self.generated_ego_poses(&enc.latent, &future_z)?;
        let (_, t, c) = next[0].squeeze(0)?.dims3()?;
        let mut frames = Vec::with_capacity(future);
        for (k, geometry) in geometry.into_iter().enumerate() {
            frames.push(PredictedFrame {
                latent_shape: [t, c],
                latent: to_vec(&next[k])?,
                image: to_rgb(&images.get(0)?.get(k)?)?,
                geometry,
                ego_pose: poses[k],
            });
        }
        Ok(PredictResponse { frames, trajectory })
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
