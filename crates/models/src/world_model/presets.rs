//! The presets: `tiny` (tests), `sim` (the trained default's architecture) and the paper's
//! `unidwm-dinov3-b` and `unidwm-dcae`, with the static encoders they are built with.

use crate::dinov3::Dinov3Config;
use crate::dynamic_encoder::DynamicEncoderConfig;
use crate::ego_decoder::EgoDecoderConfig;
use crate::frame_dit::FrameDitConfig;
use crate::geometry_decoder::GeometryDecoderConfig;
use crate::pixel_decoder::PixelDecoderConfig;
use crate::trajectory_dit::TrajectoryDitConfig;
use unidwm_core::camera::CameraConfig;
use unidwm_core::error::{Error, Result};

use super::format::*;

/// `sim` is the architecture of the trained default (`weights/`): a small DC-AE-layout
/// autoencoder trained on the synthetic world, at 64x112 input.
pub const PRESETS: &[&str] = &["tiny", "sim", "unidwm-dinov3-b", "unidwm-dcae"];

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

/// The trained default's static encoder: a DC-AE layout (ResBlocks, f8, 32 latent channels)
/// small enough to train from scratch on this project's synthetic world. The world
/// components read it in 2x2 tokens ([`preset_token_patch`]). The stage-0 study
/// (docs/training.md) chose f8 over the earlier f16 (`docs/ae-study/f16c32.json`): a 4x7 grid
/// cannot hold lane marks, poles or building edges.
fn sim_dcae_hf_config() -> serde_json::Value {
    let stages = 4;
    serde_json::json!({
        "_class_name": "AutoencoderDC",
        "attention_head_dim": 32,
        "decoder_act_fns": vec!["silu"; stages],
        "decoder_block_out_channels": [16, 32, 64, 128],
        "decoder_block_types": vec!["ResBlock"; stages],
        "decoder_layers_per_block": vec![1; stages],
        "decoder_norm_types": vec!["rms_norm"; stages],
        "decoder_qkv_multiscales": vec![Vec::<usize>::new(); stages],
        "downsample_block_type": "pixel_unshuffle",
        "encoder_block_out_channels": [16, 32, 64, 128],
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

/// The world components of `sim` are sized for static tokens at stride 16 (a 4x7 grid at
/// 64x112): a DC-AE of a finer stride is read in squares of `16 / stride` latent cells. Every
/// other preset, and a stride that does not divide 16, reads one cell per token.
pub fn preset_token_patch(preset: &str, encoder: &StaticEncoderArch) -> usize {
    let stride = encoder.stride();
    let dcae = encoder.kind() == StaticEncoderKind::Dcae;
    if preset == "sim" && dcae && stride > 0 && 16 % stride == 0 {
        16 / stride
    } else {
        1
    }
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
    /// A preset's configuration for the given static encoder (stride, channels) and its
    /// folder, with the preset's token patch ([`preset_token_patch`]). `camera` describes the
    /// camera the model will see (the synthetic world's for the models trained on it), or
    /// `None` where the user describes theirs per request.
    pub fn preset(
        name: &str,
        encoder: &StaticEncoderArch,
        encoder_path: &str,
        camera: Option<CameraConfig>,
    ) -> Result<Self> {
        let patch = preset_token_patch(name, encoder);
        Self::preset_with_token_patch(name, encoder, patch, encoder_path, camera)
    }

    /// [`WorldModelConfig::preset`] with tokens of `token_patch` x `token_patch` latent cells
    /// (DC-AE encoders only).
    pub fn preset_with_token_patch(
        name: &str,
        encoder: &StaticEncoderArch,
        token_patch: usize,
        encoder_path: &str,
        camera: Option<CameraConfig>,
    ) -> Result<Self> {
        let scale = Scale::of(name).ok_or_else(|| unknown_preset(name))?;
        let c = encoder.channels() * token_patch * token_patch;
        let config = Self {
            format: FORMAT.into(),
            version: FORMAT_VERSION,
            preset: name.into(),
            trained: false,
            seed: None,
            input: scale.input(),
            history_frames: 4,
            static_encoder: StaticEncoderSection {
                kind: encoder.kind(),
                path: encoder_path.into(),
                stride: encoder.stride() * token_patch,
                channels: c,
                token_patch,
            },
            dynamic_encoder: scale.dynamic_encoder(c),
            geometry_decoder: scale.geometry_decoder(c),
            rgb_decoder: scale.rgb_decoder(encoder, c),
            ego_decoder: scale.ego_decoder(c),
            frame_dit: scale.frame_dit(c),
            trajectory_dit: scale.trajectory_dit(c),
            sampling: scale.sampling(),
            trajectory: TrajectorySection {
                interval_s: 0.5,
                pose_scale: [20.0, 5.0, 0.5],
            },
            camera,
            plan_guard: None,
        };
        config.validate().map_err(Error::invalid)?;
        Ok(config)
    }
}

/// The sizes a preset's networks come in: the paper's (Sec. 4.1: dynamic encoder 12 layers /
/// 170M, frame DiT 12 layers / 459M, trajectory DiT 16 layers / 33M), the synthetic world's
/// default, or the tiny one the tests build.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Scale {
    Paper,
    Sim,
    Tiny,
}

impl Scale {
    fn of(preset: &str) -> Option<Self> {
        match preset {
            "tiny" => Some(Scale::Tiny),
            "sim" => Some(Scale::Sim),
            p if PRESETS.contains(&p) => Some(Scale::Paper),
            _ => None,
        }
    }

    /// `(width, depth, heads)` of a transformer: the paper's size, the sim's, the tiny one.
    fn transformer(self, paper: (usize, usize, usize)) -> (usize, usize, usize) {
        match self {
            Scale::Paper => paper,
            Scale::Sim => (128, 4, 4),
            Scale::Tiny => (64, 2, 2),
        }
    }

    fn input(self) -> InputSize {
        // NAVSIM's 224x384 (paper Sec. 4.1); the sim default trains at a quarter of the area.
        match self {
            Scale::Sim => InputSize {
                height: 64,
                width: 112,
            },
            _ => InputSize {
                height: 224,
                width: 384,
            },
        }
    }

    fn dynamic_encoder(self, c: usize) -> DynamicEncoderConfig {
        let (width, depth, heads) = self.transformer((768, 12, 12));
        DynamicEncoderConfig {
            static_dim: c,
            width,
            depth,
            heads,
            mlp_ratio: 4.0,
        }
    }

    fn geometry_decoder(self, c: usize) -> GeometryDecoderConfig {
        let paper = self == Scale::Paper;
        let (features, out_channels, head_hidden) = if paper {
            (256, [256, 512, 1024, 1024], 32)
        } else {
            (32, [16, 32, 64, 64], 16)
        };
        GeometryDecoderConfig {
            latent_dim: c,
            width: if paper { 768 } else { 64 },
            heads: if paper { 12 } else { 2 },
            mlp_ratio: 4.0,
            features,
            out_channels,
            head_hidden,
        }
    }

    fn rgb_decoder(self, encoder: &StaticEncoderArch, c: usize) -> RgbDecoderSection {
        let paper = self == Scale::Paper;
        match encoder.kind() {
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
        }
    }

    fn ego_decoder(self, c: usize) -> EgoDecoderConfig {
        let paper = self == Scale::Paper;
        EgoDecoderConfig {
            latent_dim: c,
            width: if paper { 512 } else { 64 },
            depth: 4,
            heads: if paper { 8 } else { 2 },
            mlp_ratio: 4.0,
        }
    }

    fn frame_dit(self, c: usize) -> FrameDitConfig {
        let (width, depth, heads) = self.transformer((1024, 12, 16));
        FrameDitConfig {
            latent_dim: c,
            width,
            depth,
            heads,
            mlp_ratio: 4.0,
        }
    }

    fn trajectory_dit(self, c: usize) -> TrajectoryDitConfig {
        let (width, depth, heads) = self.transformer((336, 16, 8));
        TrajectoryDitConfig {
            latent_dim: c,
            width,
            depth,
            heads,
            mlp_ratio: 4.0,
            poses: 8,
            ego_history: 4,
        }
    }

    fn sampling(self) -> SamplingConfig {
        match self {
            // Chosen on the validation seeds for the trained default (docs/training.md): 2
            // frame steps beat 10 on the next frame's PSNR on every validation slice (in a
            // fifth of the DiT evaluations), scaled-down noise beats both 0 and 1 on the next
            // frame, the second step at tau 2/3 (shift 0.5) instead of 1/2 sharpens the frame
            // at no cost in PSNR, and deterministic plans beat sampled ones, more so at 10
            // steps than 5.
            Scale::Sim => SamplingConfig {
                frame_steps: 2,
                trajectory_steps: 10,
                frame_temperature: 0.2,
                trajectory_temperature: 0.0,
                frame_time_shift: 0.5,
            },
            _ => SamplingConfig {
                frame_steps: 100,
                trajectory_steps: 5,
                frame_temperature: 1.0,
                trajectory_temperature: 1.0,
                frame_time_shift: 1.0,
            },
        }
    }
}
