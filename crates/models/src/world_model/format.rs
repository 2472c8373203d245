//! The model directory format: `config.json` ([`WorldModelConfig`]) with its sections, the
//! static encoder's architecture as its Hugging Face `config.json` describes it, and the checks
//! between them.

use std::path::{Path, PathBuf};

use crate::vars::Vars;
use serde::{Deserialize, Serialize};

use crate::dcae::{DcAe, DcAeConfig};
use crate::dinov3::{Dinov3, Dinov3Config};
use crate::dynamic_encoder::DynamicEncoderConfig;
use crate::ego_decoder::EgoDecoderConfig;
use crate::frame_dit::FrameDitConfig;
use crate::geometry_decoder::GeometryDecoderConfig;
use crate::pixel_decoder::PixelDecoderConfig;
use crate::static_encoder::{weight_files, StaticEncoder};
use crate::trajectory_dit::TrajectoryDitConfig;
use unidwm_core::camera::CameraConfig;
use unidwm_core::error::{Error, Result};
use unidwm_core::plan_guard::PlanGuardConfig;
use unidwm_kernels::selection::GemmShape;

pub const FORMAT: &str = "unidwm";
pub const FORMAT_VERSION: u32 = 1;

/// The components of a world model, in the order `unidwm info` lists them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Component {
    StaticEncoder,
    DynamicEncoder,
    GeometryDecoder,
    RgbDecoder,
    EgoDecoder,
    FrameDit,
    TrajectoryDit,
}

impl Component {
    pub const ALL: [Component; 7] = [
        Component::StaticEncoder,
        Component::DynamicEncoder,
        Component::GeometryDecoder,
        Component::RgbDecoder,
        Component::EgoDecoder,
        Component::FrameDit,
        Component::TrajectoryDit,
    ];

    /// The components built on the static tokens that training learns in stages 1 and 2 (the
    /// RGB decoder of the trained default is the static DC-AE's), each one safetensors file.
    pub const WORLD: [Component; 5] = [
        Component::DynamicEncoder,
        Component::GeometryDecoder,
        Component::EgoDecoder,
        Component::FrameDit,
        Component::TrajectoryDit,
    ];

    /// The name in `unidwm info`, the docs and the model directory (`{name}.safetensors`).
    pub fn name(self) -> &'static str {
        match self {
            Component::StaticEncoder => "static_encoder",
            Component::DynamicEncoder => "dynamic_encoder",
            Component::GeometryDecoder => "geometry_decoder",
            Component::RgbDecoder => "rgb_decoder",
            Component::EgoDecoder => "ego_decoder",
            Component::FrameDit => "frame_dit",
            Component::TrajectoryDit => "trajectory_dit",
        }
    }

    pub fn is_dit(self) -> bool {
        matches!(self, Component::FrameDit | Component::TrajectoryDit)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StaticEncoderKind {
    Dinov3,
    Dcae,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StaticEncoderSection {
    pub kind: StaticEncoderKind,
    /// A Hugging Face folder: relative to the model directory, or absolute.
    pub path: String,
    /// Pixels per latent token side (DINOv3 patch 16, DC-AE f32: 32), `token_patch` included.
    pub stride: usize,
    /// Channels `c` of the static tokens (a DC-AE's latent channels x `token_patch`^2).
    pub channels: usize,
    /// DC-AE only: each token is a `token_patch` x `token_patch` square of latent cells, its
    /// channels in pixel-unshuffle order, so a fine latent grid still gives few tokens.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub token_patch: usize,
}

fn one() -> usize {
    1
}

fn is_one(v: &usize) -> bool {
    *v == 1
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RgbDecoderKind {
    /// The ViT pixel decoder ([`PixelDecoder`]), weights in `rgb_decoder.safetensors`.
    PixelVit,
    /// The frozen decoder of the static encoder's DC-AE folder.
    Dcae,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RgbDecoderSection {
    pub kind: RgbDecoderKind,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pixel_vit: Option<PixelDecoderConfig>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputSize {
    pub height: usize,
    pub width: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplingConfig {
    /// Euler steps of the frame DiT (paper: 100).
    pub frame_steps: usize,
    /// Euler steps of the trajectory DiT (paper: 5).
    pub trajectory_steps: usize,
    /// Scale of the initial noise of the frame / trajectory sampler (the sampling temperature;
    /// 1 samples the learned distribution, below 1 trades diversity for the likelier outcome).
    #[serde(default = "unit")]
    pub frame_temperature: f32,
    #[serde(default = "unit")]
    pub trajectory_temperature: f32,
    /// The frame sampler's time shift ([`crate::flow::euler_times`]): 1 takes equal
    /// Euler steps, below 1 moves the later evaluations towards the data.
    #[serde(default = "unit")]
    pub frame_time_shift: f32,
}

fn unit() -> f32 {
    1.0
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrajectorySection {
    /// Seconds between poses (NAVSIM: 0.5).
    pub interval_s: f32,
    /// Per-axis scale of the normalised poses the DiT samples: `(x, y, heading)`.
    pub pose_scale: [f32; 3],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldModelConfig {
    pub format: String,
    pub version: u32,
    pub preset: String,
    /// False for seeded random weights (`unidwm init`).
    pub trained: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    pub input: InputSize,
    /// Frames of history the model sees (NAVSIM: 4 at 2 Hz).
    pub history_frames: usize,
    pub static_encoder: StaticEncoderSection,
    pub dynamic_encoder: DynamicEncoderConfig,
    pub geometry_decoder: GeometryDecoderConfig,
    pub rgb_decoder: RgbDecoderSection,
    pub ego_decoder: EgoDecoderConfig,
    pub frame_dit: FrameDitConfig,
    pub trajectory_dit: TrajectoryDitConfig,
    pub sampling: SamplingConfig,
    pub trajectory: TrajectorySection,
    /// The camera the frames come from. With it, the point maps are the depth head's depth
    /// unprojected through it and placed by the decoded ego poses; without it (a camera the
    /// model does not know), the point head's output.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<CameraConfig>,
    /// The plan checked against the newest frame's predicted depth through `camera`: slowed
    /// to stop short of what stands on its path ([`unidwm_core::plan_guard`]). Absent: the
    /// trajectory DiT's plan as sampled.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plan_guard: Option<PlanGuardConfig>,
}

/// The static encoder's architecture, as its Hugging Face `config.json` describes it.
#[derive(Debug, Clone)]
pub enum StaticEncoderArch {
    Dinov3(Dinov3Config),
    DcAe(Box<DcAeConfig>),
}

impl StaticEncoderArch {
    /// Reads a Hugging Face folder's `config.json`.
    pub fn read(dir: &Path) -> Result<Self> {
        Self::read_config(&dir.join("config.json"))
    }

    /// Reads a `config.json` file (of any name).
    pub fn read_config(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let value: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| Error::config(path, format!("invalid JSON ({e})")))?;
        Self::from_json(value).map_err(|e| Error::config(path, e))
    }

    pub fn from_json(value: serde_json::Value) -> std::result::Result<Self, String> {
        if value.get("_class_name").and_then(|v| v.as_str()) == Some("AutoencoderDC") {
            let cfg: DcAeConfig = serde_json::from_value(value).map_err(|e| e.to_string())?;
            cfg.validate()?;
            return Ok(Self::DcAe(Box::new(cfg)));
        }
        match value.get("model_type").and_then(|v| v.as_str()) {
            Some("dinov3_vit") => {
                let cfg: Dinov3Config = serde_json::from_value(value).map_err(|e| e.to_string())?;
                cfg.validate()?;
                Ok(Self::Dinov3(cfg))
            }
            _ => Err("not a supported static encoder (dinov3_vit or AutoencoderDC)".into()),
        }
    }

    pub fn kind(&self) -> StaticEncoderKind {
        match self {
            Self::Dinov3(_) => StaticEncoderKind::Dinov3,
            Self::DcAe(_) => StaticEncoderKind::Dcae,
        }
    }

    pub fn stride(&self) -> usize {
        match self {
            Self::Dinov3(c) => c.patch_size,
            Self::DcAe(c) => c.spatial_compression(),
        }
    }

    pub fn channels(&self) -> usize {
        match self {
            Self::Dinov3(c) => c.hidden_size,
            Self::DcAe(c) => c.latent_channels,
        }
    }

    /// The folder's `config.json`, in the layout transformers / diffusers write.
    pub fn hf_config(&self) -> serde_json::Value {
        match self {
            Self::Dinov3(c) => dinov3_hf_config(c),
            Self::DcAe(c) => {
                let mut v = serde_json::to_value(c).unwrap_or_default();
                v["_class_name"] = "AutoencoderDC".into();
                v
            }
        }
    }

    pub fn weights_name(&self) -> &'static str {
        match self {
            Self::Dinov3(_) => "model.safetensors",
            Self::DcAe(_) => "diffusion_pytorch_model.safetensors",
        }
    }

    /// Builds the encoder from `vb`; returns it with the checkpoint tensors it may leave unread.
    pub fn build(&self, vb: Vars) -> Result<(StaticEncoder, Vec<String>)> {
        match self {
            Self::Dinov3(c) => Ok((
                StaticEncoder::Dinov3(Box::new(Dinov3::new(c, vb)?)),
                Dinov3::TRAINING_ONLY_TENSORS
                    .iter()
                    .map(|s| s.to_string())
                    .collect(),
            )),
            Self::DcAe(c) => {
                let (m, unused) = DcAe::new(c, vb)?;
                Ok((StaticEncoder::DcAe(Box::new(m)), unused))
            }
        }
    }
}

pub(super) fn dinov3_hf_config(c: &Dinov3Config) -> serde_json::Value {
    serde_json::json!({
        "architectures": ["DINOv3ViTModel"],
        "model_type": "dinov3_vit",
        "patch_size": c.patch_size,
        "hidden_size": c.hidden_size,
        "intermediate_size": c.intermediate_size,
        "num_hidden_layers": c.num_hidden_layers,
        "num_attention_heads": c.num_attention_heads,
        "hidden_act": c.hidden_act,
        "layer_norm_eps": c.layer_norm_eps,
        "rope_theta": c.rope_theta,
        "num_channels": c.num_channels,
        "query_bias": c.query_bias,
        "key_bias": c.key_bias,
        "value_bias": c.value_bias,
        "proj_bias": c.proj_bias,
        "mlp_bias": c.mlp_bias,
        "use_gated_mlp": c.use_gated_mlp,
        "num_register_tokens": c.num_register_tokens,
        "image_size": 224,
        "layerscale_value": 1.0,
        "drop_path_rate": 0.0,
        "initializer_range": 0.02,
        "pos_embed_shift": null,
        "pos_embed_jitter": null,
        "pos_embed_rescale": 2.0,
        "torch_dtype": "float32"
    })
}

impl WorldModelConfig {
    /// Checks the sections against each other; the message names the field at fault.
    pub fn validate(&self) -> std::result::Result<(), String> {
        self.validate_format()?;
        self.validate_static_encoder()?;
        self.validate_sampling()?;
        self.validate_latent_dims()?;
        self.validate_rgb_decoder()?;
        self.dynamic_encoder.validate()?;
        self.geometry_decoder.validate()?;
        if let Some(camera) = &self.camera {
            camera.validate()?;
        }
        if let Some(guard) = &self.plan_guard {
            guard.validate()?;
            if self.camera.is_none() {
                return Err(
                    "plan_guard needs the camera section: it reads depth through it".into(),
                );
            }
        }
        self.ego_decoder.validate()?;
        self.frame_dit.validate()?;
        self.trajectory_dit.validate()?;
        if self
            .trajectory
            .pose_scale
            .iter()
            .any(|v| v.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater))
            || self.trajectory.interval_s.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater)
        {
            return Err("`trajectory` scales and interval must be positive".into());
        }
        Ok(())
    }

    fn validate_format(&self) -> std::result::Result<(), String> {
        if self.format != FORMAT {
            return Err(format!(
                "`format` is `{}`, expected `{FORMAT}`",
                self.format
            ));
        }
        if self.version != FORMAT_VERSION {
            return Err(format!(
                "`version` {} is not supported (expected {FORMAT_VERSION})",
                self.version
            ));
        }
        Ok(())
    }

    /// The input must tile into the encoder's stride; DINOv3 takes no token patches.
    fn validate_static_encoder(&self) -> std::result::Result<(), String> {
        let s = &self.static_encoder;
        if s.stride == 0
            || !self.input.height.is_multiple_of(s.stride)
            || !self.input.width.is_multiple_of(s.stride)
        {
            return Err(format!(
                "input {}x{} is not a multiple of the static encoder stride {}",
                self.input.height, self.input.width, s.stride
            ));
        }
        if s.token_patch == 0 || (s.kind == StaticEncoderKind::Dinov3 && s.token_patch != 1) {
            return Err(format!(
                "`static_encoder.token_patch` is {}; it must be 1 for DINOv3 and at least 1 \
                 for a DC-AE",
                s.token_patch
            ));
        }
        Ok(())
    }

    /// The history length and the samplers' settings.
    fn validate_sampling(&self) -> std::result::Result<(), String> {
        if self.history_frames == 0 {
            return Err("`history_frames` must be at least 1".into());
        }
        if self.sampling.frame_steps == 0 || self.sampling.trajectory_steps == 0 {
            return Err("`sampling` steps must be at least 1".into());
        }
        let temperatures = [
            self.sampling.frame_temperature,
            self.sampling.trajectory_temperature,
        ];
        if temperatures.iter().any(|t| !(t.is_finite() && *t >= 0.0)) {
            return Err("`sampling` temperatures must be finite and non-negative".into());
        }
        let shift = self.sampling.frame_time_shift;
        if !(shift.is_finite() && shift > 0.0) {
            return Err(format!(
                "`sampling.frame_time_shift` is {shift}; it must be finite and positive"
            ));
        }
        Ok(())
    }

    /// Every network that reads the latent reads it at the static encoder's channels.
    fn validate_latent_dims(&self) -> std::result::Result<(), String> {
        let c = self.static_encoder.channels;
        let dims = [
            (
                "dynamic_encoder.static_dim",
                self.dynamic_encoder.static_dim,
            ),
            (
                "geometry_decoder.latent_dim",
                self.geometry_decoder.latent_dim,
            ),
            ("ego_decoder.latent_dim", self.ego_decoder.latent_dim),
            ("frame_dit.latent_dim", self.frame_dit.latent_dim),
            ("trajectory_dit.latent_dim", self.trajectory_dit.latent_dim),
        ];
        for (name, d) in dims {
            if d != c {
                return Err(format!(
                    "`{name}` is {d}, but the static encoder has {c} channels"
                ));
            }
        }
        Ok(())
    }

    fn validate_rgb_decoder(&self) -> std::result::Result<(), String> {
        let s = &self.static_encoder;
        let c = s.channels;
        match (self.rgb_decoder.kind, &self.rgb_decoder.pixel_vit, s.kind) {
            (RgbDecoderKind::PixelVit, Some(p), _) => {
                if p.latent_dim != c || p.patch_size != s.stride {
                    return Err(format!(
                        "`rgb_decoder.pixel_vit` needs latent_dim {c} and patch_size {}",
                        s.stride
                    ));
                }
                p.validate()?;
            }
            (RgbDecoderKind::PixelVit, None, _) => {
                return Err("`rgb_decoder.kind` pixel_vit needs a `pixel_vit` section".into())
            }
            (RgbDecoderKind::Dcae, _, StaticEncoderKind::Dcae) => {}
            (RgbDecoderKind::Dcae, _, StaticEncoderKind::Dinov3) => {
                return Err("`rgb_decoder.kind` dcae needs a DC-AE static encoder".into())
            }
        }
        Ok(())
    }

    /// The token grid `(H / stride, W / stride)`.
    pub fn grid(&self) -> (usize, usize) {
        let s = self.static_encoder.stride;
        (self.input.height / s, self.input.width / s)
    }

    /// The shapes of the transformer GEMMs that a plan runs most (attention projections and
    /// MLPs of the dynamic encoder, the frame DiT and the trajectory DiT, at their token
    /// counts), for `--precision auto` to time its kernels on.
    pub fn gemm_shapes(&self) -> Vec<GemmShape> {
        let (gh, gw) = self.grid();
        let frame_tokens = gh * gw;
        // The dynamic encoder sees every history frame's tokens and its ego token.
        let world_tokens = self.history_frames * (frame_tokens + 1);
        let blocks = [
            (
                world_tokens,
                self.dynamic_encoder.width,
                self.dynamic_encoder.mlp_ratio,
            ),
            (frame_tokens, self.frame_dit.width, self.frame_dit.mlp_ratio),
            (
                self.trajectory_dit.poses,
                self.trajectory_dit.width,
                self.trajectory_dit.mlp_ratio,
            ),
        ];
        blocks
            .into_iter()
            .flat_map(|(m, width, ratio)| {
                let hidden = (width as f64 * ratio).round() as usize;
                [(width, 3 * width), (width, hidden), (hidden, width)].map(|(k, n)| GemmShape {
                    m,
                    k,
                    n,
                })
            })
            .collect()
    }

    pub fn read(dir: &Path) -> Result<Self> {
        let path = dir.join("config.json");
        if !dir.is_dir() {
            return Err(Error::config(dir, "model directory not found"));
        }
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let cfg: Self = serde_json::from_str(&text)
            .map_err(|e| Error::config(&path, format!("invalid model config ({e})")))?;
        cfg.validate().map_err(|e| Error::config(&path, e))?;
        Ok(cfg)
    }

    /// Where the static encoder folder is, for a model in `dir`.
    pub fn static_encoder_dir(&self, dir: &Path) -> PathBuf {
        let p = Path::new(&self.static_encoder.path);
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            dir.join(p)
        }
    }
}

/// Writes `value` as pretty JSON with a final newline (model and run files).
pub fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| Error::internal(e.to_string()))?;
    std::fs::write(path, text + "\n").map_err(|e| Error::io(path, e))
}

pub(super) fn check_static(
    config: &WorldModelConfig,
    arch: &StaticEncoderArch,
    at: &Path,
) -> Result<()> {
    let s = &config.static_encoder;
    let p = s.token_patch;
    if arch.kind() != s.kind
        || arch.stride() * p != s.stride
        || arch.channels() * p * p != s.channels
    {
        return Err(Error::config(
            at,
            format!(
                "static encoder is {:?} with stride {} and {} channels (tokens of {p} x {p} \
                 latent cells: stride {}, {} channels), but the model config expects {:?} with \
                 stride {} and {} channels",
                arch.kind(),
                arch.stride(),
                arch.channels(),
                arch.stride() * p,
                arch.channels() * p * p,
                s.kind,
                s.stride,
                s.channels
            ),
        ));
    }
    Ok(())
}

/// The static encoder architecture of a model directory.
pub fn model_static_arch(dir: &Path) -> Result<(WorldModelConfig, StaticEncoderArch)> {
    let config = WorldModelConfig::read(dir)?;
    let enc_dir = config.static_encoder_dir(dir);
    weight_files(&enc_dir, static_weights_name(config.static_encoder.kind))?;
    let arch = StaticEncoderArch::read(&enc_dir)?;
    check_static(&config, &arch, &dir.join("config.json"))?;
    Ok((config, arch))
}

pub(super) fn static_weights_name(kind: StaticEncoderKind) -> &'static str {
    match kind {
        StaticEncoderKind::Dinov3 => "model.safetensors",
        StaticEncoderKind::Dcae => "diffusion_pytorch_model.safetensors",
    }
}
