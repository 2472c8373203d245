//! The UniDWM world model: its directory format, presets and the assembled networks.
//!
//! A model directory holds `config.json` ([`WorldModelConfig`]) and one safetensors file per
//! trained component (`dynamic_encoder`, `geometry_decoder`, `rgb_decoder` for the ViT pixel
//! decoder, `ego_decoder`, `frame_dit`, `trajectory_dit`). The frozen static encoder (and, for
//! the DC-AE variant, the RGB decoder) is an unmodified Hugging Face folder named by
//! `static_encoder.path`, relative to the model directory (embedded) or absolute. Tensor
//! names are documented in `docs/weights.md`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::checkpoint::Checkpoint;
use crate::error::{Error, Result};
use crate::models::dcae::{DcAe, DcAeConfig};
use crate::models::dinov3::{Dinov3, Dinov3Config};
use crate::models::dynamic_encoder::{DynamicEncoder, DynamicEncoderConfig};
use crate::models::ego_decoder::{EgoDecoder, EgoDecoderConfig};
use crate::models::frame_dit::{FrameDit, FrameDitConfig};
use crate::models::geometry_decoder::{GeometryDecoder, GeometryDecoderConfig};
use crate::models::pixel_decoder::{PixelDecoder, PixelDecoderConfig};
use crate::models::trajectory_dit::{TrajectoryDit, TrajectoryDitConfig};
use crate::rng::Rng;
use crate::static_encoder::{weight_files, StaticEncoder};
use crate::weights::WeightRecorder;

pub const FORMAT: &str = "unidwm";
pub const FORMAT_VERSION: u32 = 1;
/// `sim` is the architecture of the trained default (`weights/`): a small DC-AE-layout
/// autoencoder trained on the synthetic world, at 64x112 input.
pub const PRESETS: &[&str] = &["tiny", "sim", "unidwm-dinov3-b", "unidwm-dcae"];

/// The trained components, in the order `unidwm info` lists them; each is one safetensors file
/// `{name}.safetensors` in the model directory (the DC-AE RGB decoder excepted).
pub const COMPONENTS: &[&str] = &[
    "static_encoder",
    "dynamic_encoder",
    "geometry_decoder",
    "rgb_decoder",
    "ego_decoder",
    "frame_dit",
    "trajectory_dit",
];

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
    /// Pixels per latent token side (DINOv3 patch 16, DC-AE f32: 32).
    pub stride: usize,
    /// Channels `c` of the static tokens.
    pub channels: usize,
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
        let path = dir.join("config.json");
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let value: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| Error::config(&path, format!("invalid JSON ({e})")))?;
        Self::from_json(value).map_err(|e| Error::config(&path, e))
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
    pub fn build(&self, vb: VarBuilder) -> Result<(StaticEncoder, Vec<String>)> {
        match self {
            Self::Dinov3(c) => Ok((
                StaticEncoder::Dinov3(Dinov3::new(c, vb)?),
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

fn dinov3_hf_config(c: &Dinov3Config) -> serde_json::Value {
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

/// `mit-han-lab/dc-ae-f32c32-in-1.0-diffusers`'s `config.json`.
fn dcae_f32c32_hf_config() -> serde_json::Value {
    serde_json::json!({
        "_class_name": "AutoencoderDC",
        "_diffusers_version": "0.32.0",
        "attention_head_dim": 32,
        "decoder_act_fns": ["relu", "relu", "relu", "silu", "silu", "silu"],
        "decoder_block_out_channels": [128, 256, 512, 512, 1024, 1024],
        "decoder_block_types": ["ResBlock", "ResBlock", "ResBlock", "EfficientViTBlock",
                                 "EfficientViTBlock", "EfficientViTBlock"],
        "decoder_layers_per_block": [0, 5, 10, 2, 2, 2],
        "decoder_norm_types": ["batch_norm", "batch_norm", "batch_norm", "rms_norm",
                               "rms_norm", "rms_norm"],
        "decoder_qkv_multiscales": [[], [], [], [], [], []],
        "downsample_block_type": "pixel_unshuffle",
        "encoder_block_out_channels": [128, 256, 512, 512, 1024, 1024],
        "encoder_block_types": ["ResBlock", "ResBlock", "ResBlock", "EfficientViTBlock",
                                 "EfficientViTBlock", "EfficientViTBlock"],
        "encoder_layers_per_block": [0, 4, 8, 2, 2, 2],
        "encoder_qkv_multiscales": [[], [], [], [], [], []],
        "in_channels": 3,
        "latent_channels": 32,
        "scaling_factor": 0.3189,
        "upsample_block_type": "pixel_shuffle",
        "encoder_out_shortcut": true,
        "decoder_in_shortcut": true,
        "decoder_conv_act_fn": "relu"
    })
}

/// The trained default's static encoder: a DC-AE layout (ResBlocks, f16, 32 latent channels)
/// small enough to train from scratch on this project's synthetic world.
fn sim_dcae_hf_config() -> serde_json::Value {
    let stages = 5;
    serde_json::json!({
        "_class_name": "AutoencoderDC",
        "attention_head_dim": 32,
        "decoder_act_fns": vec!["silu"; stages],
        "decoder_block_out_channels": [16, 32, 64, 128, 128],
        "decoder_block_types": vec!["ResBlock"; stages],
        "decoder_layers_per_block": vec![1; stages],
        "decoder_norm_types": vec!["rms_norm"; stages],
        "decoder_qkv_multiscales": vec![Vec::<usize>::new(); stages],
        "downsample_block_type": "pixel_unshuffle",
        "encoder_block_out_channels": [16, 32, 64, 128, 128],
        "encoder_block_types": vec!["ResBlock"; stages],
        "encoder_layers_per_block": vec![1; stages],
        "encoder_qkv_multiscales": vec![Vec::<usize>::new(); stages],
        "in_channels": 3,
        "latent_channels": 32,
        "scaling_factor": 1.0,
        "upsample_block_type": "pixel_shuffle",
        "encoder_out_shortcut": true,
        "decoder_in_shortcut": true,
        "decoder_conv_act_fn": "relu"
    })
}

fn tiny_dinov3() -> Dinov3Config {
    Dinov3Config {
        hidden_size: 64,
        intermediate_size: 128,
        num_hidden_layers: 2,
        num_attention_heads: 2,
        num_register_tokens: 1,
        ..Dinov3Config::vit_b16()
    }
}

/// The static encoder a preset is built with.
pub fn preset_static_encoder(preset: &str) -> Result<StaticEncoderArch> {
    match preset {
        "tiny" => Ok(StaticEncoderArch::Dinov3(tiny_dinov3())),
        "sim" => StaticEncoderArch::from_json(sim_dcae_hf_config())
            .map_err(|e| Error::invalid(format!("built-in sim DC-AE config: {e}"))),
        "unidwm-dinov3-b" => Ok(StaticEncoderArch::Dinov3(Dinov3Config::vit_b16())),
        "unidwm-dcae" => StaticEncoderArch::from_json(dcae_f32c32_hf_config())
            .map_err(|e| Error::invalid(format!("built-in DC-AE config: {e}"))),
        other => Err(unknown_preset(other)),
    }
}

fn unknown_preset(name: &str) -> Error {
    Error::invalid(format!(
        "unknown preset `{name}` (available: {})",
        PRESETS.join(", ")
    ))
}

impl WorldModelConfig {
    /// A preset's configuration for the given static encoder (stride, channels) and its folder.
    pub fn preset(name: &str, encoder: &StaticEncoderArch, encoder_path: &str) -> Result<Self> {
        if !PRESETS.contains(&name) {
            return Err(unknown_preset(name));
        }
        let c = encoder.channels();
        let paper = !matches!(name, "tiny" | "sim");
        let sim = name == "sim";
        // Paper sizes (Sec. 4.1): dynamic encoder 12 layers / 170M, frame DiT 12 layers / 459M,
        // trajectory DiT 16 layers / 33M.
        let (dyn_w, dyn_d, dyn_h) = match (paper, sim) {
            (true, _) => (768, 12, 12),
            (false, true) => (128, 4, 4),
            (false, false) => (64, 2, 2),
        };
        let (geo_w, geo_h) = if paper { (768, 12) } else { (64, 2) };
        let (feat, oc, hidden) = if paper {
            (256, [256, 512, 1024, 1024], 32)
        } else {
            (32, [16, 32, 64, 64], 16)
        };
        let (ego_w, ego_h) = if paper { (512, 8) } else { (64, 2) };
        let (fd_w, fd_d, fd_h) = match (paper, sim) {
            (true, _) => (1024, 12, 16),
            (false, true) => (128, 4, 4),
            (false, false) => (64, 2, 2),
        };
        let (td_w, td_d, td_h) = match (paper, sim) {
            (true, _) => (336, 16, 8),
            (false, true) => (128, 4, 4),
            (false, false) => (64, 2, 2),
        };
        let rgb_decoder = match encoder.kind() {
            StaticEncoderKind::Dinov3 => RgbDecoderSection {
                kind: RgbDecoderKind::PixelVit,
                pixel_vit: Some(PixelDecoderConfig {
                    latent_dim: c,
                    width: if paper { 768 } else { 64 },
                    depth: if paper { 12 } else { 2 },
                    heads: if paper { 12 } else { 2 },
                    mlp_ratio: 4.0,
                    patch_size: encoder.stride(),
                }),
            },
            StaticEncoderKind::Dcae => RgbDecoderSection {
                kind: RgbDecoderKind::Dcae,
                pixel_vit: None,
            },
        };
        Ok(Self {
            format: FORMAT.into(),
            version: FORMAT_VERSION,
            preset: name.into(),
            trained: false,
            seed: None,
            // NAVSIM's 224x384 (paper Sec. 4.1); the sim default trains at a quarter of the area.
            input: if sim {
                InputSize {
                    height: 64,
                    width: 112,
                }
            } else {
                InputSize {
                    height: 224,
                    width: 384,
                }
            },
            history_frames: 4,
            static_encoder: StaticEncoderSection {
                kind: encoder.kind(),
                path: encoder_path.into(),
                stride: encoder.stride(),
                channels: c,
            },
            dynamic_encoder: DynamicEncoderConfig {
                static_dim: c,
                width: dyn_w,
                depth: dyn_d,
                heads: dyn_h,
                mlp_ratio: 4.0,
            },
            geometry_decoder: GeometryDecoderConfig {
                latent_dim: c,
                width: geo_w,
                heads: geo_h,
                mlp_ratio: 4.0,
                features: feat,
                out_channels: oc,
                head_hidden: hidden,
            },
            rgb_decoder,
            ego_decoder: EgoDecoderConfig {
                latent_dim: c,
                width: ego_w,
                depth: 4,
                heads: ego_h,
                mlp_ratio: 4.0,
            },
            frame_dit: FrameDitConfig {
                latent_dim: c,
                width: fd_w,
                depth: fd_d,
                heads: fd_h,
                mlp_ratio: 4.0,
            },
            trajectory_dit: TrajectoryDitConfig {
                latent_dim: c,
                width: td_w,
                depth: td_d,
                heads: td_h,
                mlp_ratio: 4.0,
                poses: 8,
                ego_history: 4,
            },
            sampling: SamplingConfig {
                frame_steps: 100,
                trajectory_steps: 5,
                frame_temperature: 1.0,
                trajectory_temperature: 1.0,
            },
            trajectory: TrajectorySection {
                interval_s: 0.5,
                pose_scale: [20.0, 5.0, 0.5],
            },
        })
    }

    /// Checks the sections against each other; the message names the field at fault.
    pub fn validate(&self) -> std::result::Result<(), String> {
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
        let c = s.channels;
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
        self.dynamic_encoder.validate()?;
        self.geometry_decoder.validate()?;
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

    /// The token grid `(H / stride, W / stride)`.
    pub fn grid(&self) -> (usize, usize) {
        let s = self.static_encoder.stride;
        (self.input.height / s, self.input.width / s)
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

/// The RGB decoder: the ViT pixel decoder, or the frozen DC-AE decoder of the static encoder.
pub enum RgbDecoder {
    PixelVit(PixelDecoder),
    StaticDcAe,
}

/// All networks of a world model.
pub struct WorldModel {
    pub config: WorldModelConfig,
    pub static_encoder: StaticEncoder,
    pub dynamic_encoder: DynamicEncoder,
    pub geometry_decoder: GeometryDecoder,
    pub rgb_decoder: RgbDecoder,
    pub ego_decoder: EgoDecoder,
    pub frame_dit: FrameDit,
    pub trajectory_dit: TrajectoryDit,
    pub device: Device,
}

/// Where component weights come from while building a model.
enum Weights<'a> {
    /// `{name}.safetensors` in a model directory, loaded strictly.
    Dir(&'a Path),
    /// Created (random or shape-only), one recorder per component.
    Created {
        make: fn(u64) -> WeightRecorder,
        seed: u64,
        recorders: &'a mut BTreeMap<String, WeightRecorder>,
    },
}

impl Weights<'_> {
    fn build<T>(
        &mut self,
        name: &str,
        device: &Device,
        f: impl FnOnce(VarBuilder) -> Result<T>,
    ) -> Result<T> {
        match self {
            Weights::Dir(dir) => {
                let file = dir.join(format!("{name}.safetensors"));
                let mut ckpt = Checkpoint::open(std::slice::from_ref(&file), &file)?;
                let model = f(ckpt.var_builder(candle_core::DType::F32, device))?;
                ckpt.finish(&[])?;
                Ok(model)
            }
            Weights::Created {
                make,
                seed,
                recorders,
            } => {
                // Components share tensor names, so each gets its own stream of the seed.
                let rec = make(Rng::for_name(*seed, name).next_u64());
                let model = f(rec.var_builder(device))?;
                recorders.insert(name.to_string(), rec);
                Ok(model)
            }
        }
    }
}

/// A model built from created weights, with the recorders that hold them.
pub struct CreatedModel {
    pub model: WorldModel,
    /// Per component (and `static_encoder` when it was created too).
    pub recorders: BTreeMap<String, WeightRecorder>,
}

impl WorldModel {
    fn assemble(
        config: WorldModelConfig,
        static_encoder: StaticEncoder,
        weights: &mut Weights,
        device: &Device,
    ) -> Result<Self> {
        let cfg = &config;
        let dynamic_encoder = weights.build("dynamic_encoder", device, |vb| {
            DynamicEncoder::new(&cfg.dynamic_encoder, vb)
        })?;
        let geometry_decoder = weights.build("geometry_decoder", device, |vb| {
            GeometryDecoder::new(&cfg.geometry_decoder, vb)
        })?;
        let rgb_decoder = match (&cfg.rgb_decoder.kind, &cfg.rgb_decoder.pixel_vit) {
            (RgbDecoderKind::PixelVit, Some(p)) => {
                RgbDecoder::PixelVit(
                    weights.build("rgb_decoder", device, |vb| PixelDecoder::new(p, vb))?,
                )
            }
            (RgbDecoderKind::PixelVit, None) => {
                return Err(Error::invalid("rgb_decoder: pixel_vit section missing"))
            }
            (RgbDecoderKind::Dcae, _) => {
                if !static_encoder.can_decode() {
                    return Err(Error::invalid(
                        "rgb_decoder `dcae` needs a DC-AE static encoder",
                    ));
                }
                RgbDecoder::StaticDcAe
            }
        };
        let ego_decoder = weights.build("ego_decoder", device, |vb| {
            EgoDecoder::new(&cfg.ego_decoder, vb)
        })?;
        let frame_dit =
            weights.build("frame_dit", device, |vb| FrameDit::new(&cfg.frame_dit, vb))?;
        let trajectory_dit = weights.build("trajectory_dit", device, |vb| {
            TrajectoryDit::new(&cfg.trajectory_dit, vb)
        })?;
        Ok(Self {
            config,
            static_encoder,
            dynamic_encoder,
            geometry_decoder,
            rgb_decoder,
            ego_decoder,
            frame_dit,
            trajectory_dit,
            device: device.clone(),
        })
    }

    /// Loads a model directory strictly.
    pub fn load(dir: &Path, device: &Device) -> Result<Self> {
        let config = WorldModelConfig::read(dir)?;
        let enc_dir = config.static_encoder_dir(dir);
        let static_encoder = StaticEncoder::load(&enc_dir, device)?;
        let arch = StaticEncoderArch::read(&enc_dir)?;
        check_static(&config, &arch, &dir.join("config.json"))?;
        Self::assemble(config, static_encoder, &mut Weights::Dir(dir), device)
    }

    /// A model with seeded random weights for `config`. The static encoder is loaded from
    /// `static_dir` when given, else created from `static_arch` with random weights too.
    pub fn random(
        config: WorldModelConfig,
        static_arch: &StaticEncoderArch,
        static_dir: Option<&Path>,
        seed: u64,
        device: &Device,
    ) -> Result<CreatedModel> {
        config
            .validate()
            .map_err(|e| Error::invalid(format!("model config: {e}")))?;
        check_static(&config, static_arch, Path::new("static encoder"))?;
        let mut recorders = BTreeMap::new();
        let static_encoder = match static_dir {
            Some(dir) => StaticEncoder::load(dir, device)?,
            None => {
                let rec = WeightRecorder::random(Rng::for_name(seed, "static_encoder").next_u64());
                let (enc, _) = static_arch.build(rec.var_builder(device))?;
                if let StaticEncoderArch::Dinov3(c) = static_arch {
                    // Unused at inference, but part of the transformers layout.
                    rec.insert(
                        "embeddings.mask_token",
                        Tensor::zeros((1, 1, c.hidden_size), candle_core::DType::F32, device)?,
                    );
                }
                recorders.insert("static_encoder".to_string(), rec);
                enc
            }
        };
        let mut weights = Weights::Created {
            make: WeightRecorder::random,
            seed,
            recorders: &mut recorders,
        };
        let model = Self::assemble(config, static_encoder, &mut weights, device)?;
        Ok(CreatedModel { model, recorders })
    }

    /// Writes a complete model directory for a model made by [`WorldModel::random`]:
    /// `config.json`, the component safetensors and, when it was created, the static encoder
    /// folder at `config.static_encoder.path`.
    pub fn save_created(
        created: &CreatedModel,
        static_arch: &StaticEncoderArch,
        dir: &Path,
    ) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let cfg = &created.model.config;
        for (name, rec) in &created.recorders {
            if name == "static_encoder" {
                let enc_dir = cfg.static_encoder_dir(dir);
                std::fs::create_dir_all(&enc_dir).map_err(|e| Error::io(&enc_dir, e))?;
                write_json(&enc_dir.join("config.json"), &static_arch.hf_config())?;
                rec.save(&enc_dir.join(static_arch.weights_name()))?;
            } else {
                rec.save(&dir.join(format!("{name}.safetensors")))?;
            }
        }
        write_json(
            &dir.join("config.json"),
            &serde_json::to_value(cfg).map_err(|e| Error::invalid(e.to_string()))?,
        )
    }
}

/// Writes `value` as pretty JSON with a final newline (model and run files).
pub fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| Error::internal(e.to_string()))?;
    std::fs::write(path, text + "\n").map_err(|e| Error::io(path, e))
}

fn check_static(config: &WorldModelConfig, arch: &StaticEncoderArch, at: &Path) -> Result<()> {
    let s = &config.static_encoder;
    if arch.kind() != s.kind || arch.stride() != s.stride || arch.channels() != s.channels {
        return Err(Error::config(
            at,
            format!(
                "static encoder is {:?} with stride {} and {} channels, but the model config \
                 expects {:?} with stride {} and {} channels",
                arch.kind(),
                arch.stride(),
                arch.channels(),
                s.kind,
                s.stride,
                s.channels
            ),
        ));
    }
    Ok(())
}

/// Parameter counts per component (see [`COMPONENTS`]), from the architectures alone (no
/// weights are allocated). For DC-AE, `static_encoder` counts its encoder and `rgb_decoder`
/// its decoder.
pub fn parameter_counts(
    config: &WorldModelConfig,
    static_arch: &StaticEncoderArch,
) -> Result<BTreeMap<String, usize>> {
    let device = Device::Cpu;
    let enc_rec = WeightRecorder::shape_only();
    let (static_encoder, _) = static_arch.build(enc_rec.var_builder(&device))?;
    let mut recorders = BTreeMap::new();
    let mut weights = Weights::Created {
        make: |_| WeightRecorder::shape_only(),
        seed: 0,
        recorders: &mut recorders,
    };
    WorldModel::assemble(config.clone(), static_encoder, &mut weights, &device)?;
    let mut counts: BTreeMap<String, usize> = recorders
        .iter()
        .map(|(k, r)| (k.clone(), r.parameter_count()))
        .collect();
    let count_prefix = |prefix: &str| -> usize {
        enc_rec
            .shapes()
            .iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    };
    match static_arch {
        StaticEncoderArch::Dinov3(_) => {
            counts.insert("static_encoder".into(), enc_rec.parameter_count());
        }
        StaticEncoderArch::DcAe(_) => {
            counts.insert("static_encoder".into(), count_prefix("encoder."));
            counts.insert("rgb_decoder".into(), count_prefix("decoder."));
        }
    }
    Ok(counts)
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

fn static_weights_name(kind: StaticEncoderKind) -> &'static str {
    match kind {
        StaticEncoderKind::Dinov3 => "model.safetensors",
        StaticEncoderKind::Dcae => "diffusion_pytorch_model.safetensors",
    }
}
