//! The request-level API shared by the CLI and the server: `plan`, `reconstruct` and `predict`
//! on a sequence of frames with their ego status and the current driving command.
//!
//! Stages (each public, so benchmarks can time them): static encoder -> static tokens + ego
//! token -> dynamic encoder (z) -> decoders / trajectory DiT / frame DiT rollout.

use std::str::FromStr;

use candle_core::{Device, Tensor};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::image_input::{images_to_tensor, PixelNorm};
use crate::models::dynamic_encoder::EGO_STATUS_DIM;
use crate::models::flow::{euler_sample, seeded_noise};
use crate::models::frame_dit::COMMAND_DIM;
use crate::models::geometry_decoder::Geometry;
use crate::models::world_model::{RgbDecoder, WorldModel, WorldModelConfig};
use crate::static_encoder::StaticEncoder;

/// NAVSIM's driving command, one-hot in this order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DrivingCommand {
    Left,
    Straight,
    Right,
    #[default]
    Unknown,
}

impl DrivingCommand {
    pub const ALL: [DrivingCommand; 4] = [
        DrivingCommand::Left,
        DrivingCommand::Straight,
        DrivingCommand::Right,
        DrivingCommand::Unknown,
    ];

    pub fn one_hot(self) -> [f32; COMMAND_DIM] {
        let mut v = [0.0; COMMAND_DIM];
        v[self as usize] = 1.0;
        v
    }

    pub fn name(self) -> &'static str {
        match self {
            DrivingCommand::Left => "left",
            DrivingCommand::Straight => "straight",
            DrivingCommand::Right => "right",
            DrivingCommand::Unknown => "unknown",
        }
    }
}

impl FromStr for DrivingCommand {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|c| c.name().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| {
                Error::invalid(format!(
                    "unknown driving command `{s}` (expected left, straight, right or unknown)"
                ))
            })
    }
}

/// Ego status of one frame, in that frame's ego coordinates (x forward, y left).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgoStatus {
    /// m/s.
    #[serde(default)]
    pub velocity: [f32; 2],
    /// m/s^2.
    #[serde(default)]
    pub acceleration: [f32; 2],
    /// The command at this frame; the request's command when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub command: Option<DrivingCommand>,
}

/// The `ego` field of a request: one status for every frame, or one per frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum EgoInput {
    One(EgoStatus),
    PerFrame(Vec<EgoStatus>),
}

impl Default for EgoInput {
    fn default() -> Self {
        EgoInput::One(EgoStatus::default())
    }
}

impl EgoInput {
    /// Parses the JSON form; `what` names the source in errors.
    pub fn from_json(text: &str, what: &str) -> Result<Self> {
        let value: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| Error::invalid(format!("{what}: invalid JSON ({e})")))?;
        let parse_one = |v: serde_json::Value, at: String| {
            serde_json::from_value::<EgoStatus>(v)
                .map_err(|e| Error::invalid(format!("{what}: {at}{e}")))
        };
        match value {
            serde_json::Value::Array(items) => Ok(EgoInput::PerFrame(
                items
                    .into_iter()
                    .enumerate()
                    .map(|(i, v)| parse_one(v, format!("entry {i}: ")))
                    .collect::<Result<_>>()?,
            )),
            v @ serde_json::Value::Object(_) => Ok(EgoInput::One(parse_one(v, String::new())?)),
            _ => Err(Error::invalid(format!(
                "{what}: expected an ego status object or an array of them"
            ))),
        }
    }

    fn per_frame(&self, frames: usize) -> Result<Vec<EgoStatus>> {
        match self {
            EgoInput::One(s) => Ok(vec![*s; frames]),
            EgoInput::PerFrame(v) if v.len() == frames => Ok(v.clone()),
            EgoInput::PerFrame(v) => Err(Error::invalid(format!(
                "ego: {} statuses for {frames} frames (give one, or one per frame)",
                v.len()
            ))),
        }
    }
}

/// Sampling options of a request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplingOptions {
    /// Seed of the diffusion noise: the same seed gives the same outputs.
    #[serde(default)]
    pub seed: u64,
    /// Euler steps of the frame DiT; the model's default when absent.
    #[serde(default)]
    pub frame_steps: Option<usize>,
    /// Euler steps of the trajectory DiT; the model's default when absent.
    #[serde(default)]
    pub trajectory_steps: Option<usize>,
}

/// One request: history frames, oldest first, with their ego status and the current command.
#[derive(Debug, Clone)]
pub struct Request {
    pub frames: Vec<RgbImage>,
    pub ego: EgoInput,
    pub command: DrivingCommand,
    pub sampling: SamplingOptions,
}

/// `poses[i]` = `(x forward, y left, heading rad)` at `(i + 1) * interval_s` seconds, in the
/// current ego frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    pub poses: Vec<[f32; 3]>,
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
    pub ego_poses: Vec<[f32; 3]>,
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
    pub ego_pose: [f32; 3],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PredictResponse {
    pub frames: Vec<PredictedFrame>,
    pub trajectory: Trajectory,
}

/// The inputs after the static and dynamic encoders.
pub struct Encoded {
    /// z: `[1, n, l + 1, c]`.
    pub latent: Tensor,
    /// The command one-hot `[1, 4]`.
    pub command: Tensor,
    /// The ego status the latent was encoded with, `[1, n, 8]`.
    pub ego_status: Tensor,
}

/// The world model behind the request API.
pub struct Pipeline {
    model: WorldModel,
}

fn to_vec(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.flatten_all()?.to_vec1::<f32>()?)
}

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

    fn device(&self) -> &Device {
        &self.model.device
    }

    /// Static encoder: images to static tokens `[1, n, l, c]`.
    pub fn static_tokens(&self, frames: &[RgbImage]) -> Result<Tensor> {
        Ok(self.static_tokens_batch(&[frames])?.remove(0))
    }

    /// The frame count a request may have.
    pub fn check_frame_count(&self, frames: usize) -> Result<()> {
        let max = self.config().history_frames;
        if frames == 0 || frames > max {
            return Err(Error::invalid(format!(
                "{frames} frames given; the model takes 1 to {max} history frames"
            )));
        }
        Ok(())
    }

    /// Static encoder over the frames of several requests in one forward pass (the server's
    /// dynamic batching): tokens `[1, n_i, l, c]` for each request.
    pub fn static_tokens_batch(&self, frame_sets: &[&[RgbImage]]) -> Result<Vec<Tensor>> {
        for frames in frame_sets {
            self.check_frame_count(frames.len())?;
        }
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
    /// tokens dropped), or the DC-AE latent times its scaling factor, flattened row-major.
    pub fn features_to_tokens(&self, features: &Tensor) -> Result<Tensor> {
        let (gh, gw) = self.config().grid();
        let l = gh * gw;
        let tokens = match &self.model.static_encoder {
            StaticEncoder::Dinov3(_) => {
                let (_, t, _) = features.dims3()?;
                features.narrow(1, t - l, l)?
            }
            StaticEncoder::DcAe(m) => {
                let (n, c, _, _) = features.dims4()?;
                (features.reshape((n, c, l))?.transpose(1, 2)? * m.scaling_factor())?
            }
        };
        Ok(tokens.unsqueeze(0)?.contiguous()?)
    }

    /// Ego status vectors `[1, n, 8]` and the command one-hot `[1, 4]`.
    pub fn ego_tensors(&self, request: &Request, frames: usize) -> Result<(Tensor, Tensor)> {
        let statuses = request.ego.per_frame(frames)?;
        let mut data = Vec::with_capacity(frames * EGO_STATUS_DIM);
        for (i, s) in statuses.iter().enumerate() {
            let values = [
                s.velocity[0],
                s.velocity[1],
                s.acceleration[0],
                s.acceleration[1],
            ];
            if values.iter().any(|v| !v.is_finite()) {
                return Err(Error::invalid(format!(
                    "ego: frame {i} has a non-finite value"
                )));
            }
            data.extend_from_slice(&values);
            data.extend_from_slice(&s.command.unwrap_or(request.command).one_hot());
        }
        let d = self.device();
        Ok((
            Tensor::from_vec(data, (1, frames, EGO_STATUS_DIM), d)?,
            Tensor::from_vec(request.command.one_hot().to_vec(), (1, COMMAND_DIM), d)?,
        ))
    }

    /// Dynamic encoder on static tokens and ego status: z `[1, n, l + 1, c]`.
    pub fn dynamic(&self, static_tokens: &Tensor, ego_status: &Tensor) -> Result<Tensor> {
        let enc = &self.model.dynamic_encoder;
        enc.forward(&enc.tokens(static_tokens, ego_status)?)
    }

    /// Static and dynamic encoders.
    pub fn encode(&self, request: &Request) -> Result<Encoded> {
        let tokens = self.static_tokens(&request.frames)?;
        self.encode_tokens(request, &tokens)
    }

    /// The dynamic encoder on static tokens already computed for the request.
    pub fn encode_tokens(&self, request: &Request, tokens: &Tensor) -> Result<Encoded> {
        let (ego, command) = self.ego_tensors(request, request.frames.len())?;
        Ok(Encoded {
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
                    return Err(Error::invalid(
                        "the DC-AE RGB decoder needs a DC-AE encoder",
                    ));
                };
                let (b, n, t, c) = z.dims4()?;
                let (gh, gw) = cfg.grid();
                let latent =
                    (z.narrow(2, 0, t - 1)?
                        .transpose(2, 3)?
                        .reshape((b * n, c, gh, gw))?
                        / m.scaling_factor())?;
                let img = m.decode(&latent.contiguous()?)?;
                let (_, ch, h, w) = img.dims4()?;
                Ok(img.reshape((b, n, ch, h, w))?)
            }
        }
    }

    /// Ego decoder on z: `(x, y, heading)` per frame.
    pub fn ego_poses(&self, z: &Tensor) -> Result<Vec<[f32; 3]>> {
        let poses = self
            .model
            .ego_decoder
            .forward(z)?
            .get(0)?
            .to_vec2::<f32>()?;
        Ok(poses.into_iter().map(|p| [p[0], p[1], p[2]]).collect())
    }

    /// Trajectory DiT conditioned on the last frame of z (and the ego status of the history).
    pub fn trajectory(&self, enc: &Encoded, sampling: &SamplingOptions) -> Result<Trajectory> {
        let (z, command) = (&enc.latent, &enc.command);
        let cfg = self.config();
        let dit = &self.model.trajectory_dit;
        let steps = sampling
            .trajectory_steps
            .unwrap_or(cfg.sampling.trajectory_steps);
        let n = z.dim(1)?;
        let ctx = dit.context(&z.get(0)?.narrow(0, n - 1, 1)?, &enc.ego_status)?;
        let poses = cfg.trajectory_dit.poses;
        // Its own noise stream, apart from the frame DiT's.
        let noise = (seeded_noise(
            (1, poses, 3),
            sampling.seed ^ 0x7261_6a65_6374_6f72,
            self.device(),
        )? * f64::from(cfg.sampling.trajectory_temperature))?;
        let x = euler_sample(noise, steps, |x, tau| {
            dit.velocity(x, &[tau], command, &ctx)
        })?;
        let scale = Tensor::new(&cfg.trajectory.pose_scale, self.device())?;
        let rows = x.broadcast_mul(&scale)?.get(0)?.to_vec2::<f32>()?;
        let poses: Vec<[f32; 3]> = rows.into_iter().map(|p| [p[0], p[1], p[2]]).collect();
        if poses.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::invalid(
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
        sampling: &SamplingOptions,
    ) -> Result<Vec<Tensor>> {
        let cfg = self.config();
        let dit = &self.model.frame_dit;
        let steps = sampling.frame_steps.unwrap_or(cfg.sampling.frame_steps);
        let (_, _, t, c) = z.dims4()?;
        let mut window = z.clone();
        let mut out = Vec::with_capacity(count);
        for k in 0..count {
            let ctx = dit.context(&window, command)?;
            let noise = (seeded_noise(
                (1, 1, t, c),
                sampling.seed.wrapping_add(k as u64),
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
    pub fn plan(&self, request: &Request) -> Result<PlanResponse> {
        self.plan_encoded(request, &self.encode(request)?)
    }

    /// [`Pipeline::plan`] after [`Pipeline::encode`].
    pub fn plan_encoded(&self, request: &Request, enc: &Encoded) -> Result<PlanResponse> {
        Ok(PlanResponse {
            trajectory: self.trajectory(enc, &request.sampling)?,
        })
    }

    /// Depth, points, confidences and ego poses of every input frame.
    pub fn reconstruct(&self, request: &Request) -> Result<ReconstructResponse> {
        self.reconstruct_encoded(&self.encode(request)?)
    }

    /// [`Pipeline::reconstruct`] after [`Pipeline::encode`].
    pub fn reconstruct_encoded(&self, enc: &Encoded) -> Result<ReconstructResponse> {
        Ok(ReconstructResponse {
            frames: self.geometry(&enc.latent)?,
            ego_poses: self.ego_poses(&enc.latent)?,
        })
    }

    /// `future` next frames (latent, image, geometry, ego pose) and the trajectory.
    pub fn predict(&self, request: &Request, future: usize) -> Result<PredictResponse> {
        if future == 0 {
            return Err(Error::invalid("predict needs at least one future frame"));
        }
        self.predict_encoded(request, &self.encode(request)?, future)
    }

    /// [`Pipeline::predict`] after [`Pipeline::encode`].
    pub fn predict_encoded(
        &self,
        request: &Request,
        enc: &Encoded,
        future: usize,
    ) -> Result<PredictResponse> {
        if future == 0 {
            return Err(Error::invalid("predict needs at least one future frame"));
        }
        let trajectory = self.trajectory(enc, &request.sampling)?;
        let next = self.rollout(&enc.latent, &enc.command, future, &request.sampling)?;
        let future_z = Tensor::cat(&next, 1)?; // [1, k, T, c]
        let geometry = self.geometry(&future_z)?;
        let images = self.rgb(&future_z)?;
        // Ego poses of the generated frames, decoded with the history as context.
        let all = Tensor::cat(&[&enc.latent, &future_z], 1)?;
        let poses = self.ego_poses(&all)?;
        let n = enc.latent.dim(1)?;
        let (_, t, c) = next[0].squeeze(0)?.dims3()?;
        let mut frames = Vec::with_capacity(future);
        for (k, geometry) in geometry.into_iter().enumerate() {
            frames.push(PredictedFrame {
                latent_shape: [t, c],
                latent: to_vec(&next[k])?,
                image: to_rgb(&images.get(0)?.get(k)?)?,
                geometry,
                ego_pose: poses[n + k],
            });
        }
        Ok(PredictResponse { frames, trajectory })
    }

    /// The input frames resized to the model's input size, `[-1, 1]`, `[n, 3, H, W]`.
    pub fn resized_inputs(&self, frames: &[RgbImage]) -> Result<Tensor> {
        let cfg = self.config();
        images_to_tensor(
            frames,
            cfg.input.height,
            cfg.input.width,
            PixelNorm::SignedUnit,
            self.device(),
        )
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
