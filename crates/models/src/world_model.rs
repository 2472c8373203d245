//! The UniDWM world model: its directory format, presets and the assembled networks.
//!
//! A model directory holds `config.json` ([`WorldModelConfig`]) and one safetensors file per
//! trained component (`dynamic_encoder`, `geometry_decoder`, `rgb_decoder` for the ViT pixel
//! decoder, `ego_decoder`, `frame_dit`, `trajectory_dit`). The frozen static encoder (and, for
//! the DC-AE variant, the RGB decoder) is an unmodified Hugging Face folder named by
//! `static_encoder.path`, relative to the model directory (embedded) or absolute. Tensor
//! names are documented in `docs/weights.md`.
//!
//! Layers: [`format`] (the directory format and its checks), [`presets`] (the architectures of
//! the presets) and, here, the assembled networks: loading, random initialisation, saving and
//! parameter counts.

mod format;
mod presets;

use format::check_static;
pub use format::{
    model_static_arch, write_json, Component, InputSize, RgbDecoderKind, RgbDecoderSection,
    SamplingConfig, StaticEncoderArch, StaticEncoderKind, StaticEncoderSection, TrajectorySection,
    WorldModelConfig, FORMAT, FORMAT_VERSION,
};
pub use presets::{preset_static_encoder, preset_token_patch, PRESETS};

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use unidwm_kernels::precision::Compute;

use crate::vars::Vars;

use crate::checkpoint::Checkpoint;
use crate::dynamic_encoder::DynamicEncoder;
use crate::ego_decoder::EgoDecoder;
use crate::frame_dit::FrameDit;
use crate::geometry_decoder::GeometryDecoder;
use crate::pixel_decoder::PixelDecoder;
use crate::static_encoder::StaticEncoder;
use crate::trajectory_dit::TrajectoryDit;
use crate::weights::WeightRecorder;
use unidwm_core::error::{Error, Result};
use unidwm_core::rng::Rng;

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
    /// The precision its layers were built to run at.
    pub compute: Compute,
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
        compute: Compute,
        f: impl FnOnce(Vars) -> Result<T>,
    ) -> Result<T> {
        match self {
            Weights::Dir(dir) => {
                let file = dir.join(format!("{name}.safetensors"));
                let mut ckpt = Checkpoint::open(std::slice::from_ref(&file), &file)?;
                let model = f(Vars::new(
                    ckpt.var_builder(candle_core::DType::F32, device),
                    compute,
                ))?;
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
                let model = f(Vars::new(rec.var_builder(device), compute))?;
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
        compute: Compute,
    ) -> Result<Self> {
        let cfg = &config;
        let dynamic_encoder = weights.build("dynamic_encoder", device, compute, |vb| {
            DynamicEncoder::new(&cfg.dynamic_encoder, vb)
        })?;
        let geometry_decoder = weights.build("geometry_decoder", device, compute, |vb| {
            GeometryDecoder::new(&cfg.geometry_decoder, vb)
        })?;
        let rgb_decoder = match (&cfg.rgb_decoder.kind, &cfg.rgb_decoder.pixel_vit) {
            (RgbDecoderKind::PixelVit, Some(p)) => {
                RgbDecoder::PixelVit(weights.build("rgb_decoder", device, compute, |vb| {
                    PixelDecoder::new(p, vb)
                })?)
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
        let ego_decoder = weights.build("ego_decoder", device, compute, |vb| {
            EgoDecoder::new(&cfg.ego_decoder, vb)
        })?;
        let frame_dit = weights.build("frame_dit", device, compute, |vb| {
            FrameDit::new(&cfg.frame_dit, vb)
        })?;
        // The planner's head keeps f32 under int8: its sampler carries the rounding of 7-bit
        // rows into the plan (validation seeds 2000000..2000300: ADE 0.223 m against f32's
        // 0.202 with it quantised, 0.2018 without), and it is a small part of a plan's time.
        let trajectory_compute = compute.unquantized();
        let trajectory_dit = weights.build("trajectory_dit", device, trajectory_compute, |vb| {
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
            compute,
            device: device.clone(),
        })
    }

    /// Loads a model directory strictly, every layer to run at `compute`.
    pub fn load(dir: &Path, device: &Device, compute: Compute) -> Result<Self> {
        let config = WorldModelConfig::read(dir)?;
        let enc_dir = config.static_encoder_dir(dir);
        let static_encoder = StaticEncoder::load(&enc_dir, device, compute)?;
        let arch = StaticEncoderArch::read(&enc_dir)?;
        check_static(&config, &arch, &dir.join("config.json"))?;
        Self::assemble(
            config,
            static_encoder,
            &mut Weights::Dir(dir),
            device,
            compute,
        )
    }

    /// A model with seeded random weights for `config`. The static encoder is loaded from
    /// `static_dir` when given, else created from `static_arch` with random weights too; its
    /// layers run at `compute`.
    pub fn random(
        config: WorldModelConfig,
        static_arch: &StaticEncoderArch,
        static_dir: Option<&Path>,
        seed: u64,
        device: &Device,
        compute: Compute,
    ) -> Result<CreatedModel> {
        config
            .validate()
            .map_err(|e| Error::invalid(format!("model config: {e}")))?;
        check_static(&config, static_arch, Path::new("static encoder"))?;
        let mut recorders = BTreeMap::new();
        let static_encoder = match static_dir {
            Some(dir) => StaticEncoder::load(dir, device, compute)?,
            None => {
                let rec = WeightRecorder::random(Rng::for_name(seed, "static_encoder").next_u64());
                let (enc, _) = static_arch.build(Vars::new(rec.var_builder(device), compute))?;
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
        let model = Self::assemble(config, static_encoder, &mut weights, device, compute)?;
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

/// Parameter counts per component (see [`Component`]), from the architectures alone (no
/// weights are allocated). For DC-AE, `static_encoder` counts its encoder and `rgb_decoder`
/// its decoder.
pub fn parameter_counts(
    config: &WorldModelConfig,
    static_arch: &StaticEncoderArch,
) -> Result<BTreeMap<String, usize>> {
    let device = Device::Cpu;
    let enc_rec = WeightRecorder::shape_only();
    let (static_encoder, _) = static_arch.build(Vars::f32(enc_rec.var_builder(&device)))?;
    let mut recorders = BTreeMap::new();
    let mut weights = Weights::Created {
        make: |_| WeightRecorder::shape_only(),
        seed: 0,
        recorders: &mut recorders,
    };
    WorldModel::assemble(
        config.clone(),
        static_encoder,
        &mut weights,
        &device,
        Compute::F32,
    )?;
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
