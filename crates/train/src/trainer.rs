//! The trainer: the model configuration, the parameters of every component, and their
//! initialisation.

use std::collections::BTreeMap;

use candle_core::Device;

use unidwm_core::error::{Error, Result};
use unidwm_core::rng::Rng;
use unidwm_models::dynamic_encoder::DynamicEncoder;
use unidwm_models::ego_decoder::EgoDecoder;
use unidwm_models::frame_dit::FrameDit;
use unidwm_models::geometry_decoder::GeometryDecoder;
use unidwm_models::trajectory_dit::TrajectoryDit;
use unidwm_models::world_model::{
    preset_static_encoder, preset_token_patch, Component, RgbDecoderKind, StaticEncoderArch,
    WorldModelConfig,
};

use crate::options::TrainOptions;
use crate::params::Params;
use crate::progress::StageReport;

pub(crate) fn dcae_config(arch: &StaticEncoderArch) -> Result<&unidwm_models::dcae::DcAeConfig> {
    match arch {
        StaticEncoderArch::DcAe(c) => Ok(c),
        StaticEncoderArch::Dinov3(_) => Err(Error::invalid(
            "training builds a DC-AE-layout static encoder (stage 0); this preset uses DINOv3",
        )),
    }
}

/// A trainer: the model configuration, the parameters and where they are written.
pub struct Trainer {
    pub(crate) opts: TrainOptions,
    pub(crate) config: WorldModelConfig,
    pub(crate) arch: StaticEncoderArch,
    pub(crate) device: Device,
    pub(crate) static_params: Params,
    pub(crate) world: Vec<(Component, Params)>,
    /// Per entry of `opts.ema_decays`: the moving averages of the DiTs' weights, once stage 2
    /// has started (see [`Trainer::update_averages`]).
    pub(crate) averages: Vec<Vec<(Component, Params)>>,
    pub reports: Vec<StageReport>,
    /// [`StateFile::seconds`](crate::checkpoint::StateFile::seconds) up to the last checkpoint
    /// (loaded on resume).
    pub(crate) part_seconds: BTreeMap<String, f64>,
}

impl Trainer {
    pub fn new(opts: TrainOptions, device: &Device) -> Result<Self> {
        Self::with_static_encoder(opts, None, device)
    }

    /// A trainer whose static encoder is `static_encoder` (a DC-AE layout) instead of the
    /// preset's; the world components are sized for its stride and latent channels. A run
    /// resumed from a checkpoint must use the same one.
    pub fn with_static_encoder(
        opts: TrainOptions,
        static_encoder: Option<StaticEncoderArch>,
        device: &Device,
    ) -> Result<Self> {
        // Training allocates and frees the same few-MiB tensors at every step (also when the
        // trainer runs outside `unidwm`, as in tests).
        unidwm_core::memory::keep_freed_memory();
        opts.validate()?;
        let arch = match static_encoder {
            Some(arch) => arch,
            None => preset_static_encoder(&opts.preset)?,
        };
        dcae_config(&arch)?;
        let patch = opts
            .static_token_patch
            .unwrap_or_else(|| preset_token_patch(&opts.preset, &arch));
        let mut config = WorldModelConfig::preset_with_token_patch(
            &opts.preset,
            &arch,
            patch,
            "static_encoder",
            Some(unidwm_sim::FRONT_CAMERA),
        )?;
        if config.rgb_decoder.kind != RgbDecoderKind::Dcae {
            return Err(Error::invalid("training needs the DC-AE RGB decoder"));
        }
        config.seed = Some(opts.seed);
        config.plan_guard = Some(unidwm_sim::SIM_PLAN_GUARD);
        let static_params = Params::init(
            Rng::for_name(opts.seed, "static_encoder").next_u64(),
            device,
            |vb| arch.build(vb).map(|_| ()),
        )?;
        let mut world = Vec::new();
        for component in Component::WORLD {
            let seed = Rng::for_name(opts.seed, component.name()).next_u64();
            let cfg = &config;
            let p = Params::init(seed, device, |vb| build_check(component, cfg, vb))?;
            if component.is_dit() {
                p.zero_where(|t| {
                    t.contains("adaLN_modulation") || t.starts_with("final_layer.linear")
                })?;
            }
            world.push((component, p));
        }
        Ok(Self {
            opts,
            config,
            arch,
            device: device.clone(),
            static_params,
            world,
            averages: Vec::new(),
            reports: Vec::new(),
            part_seconds: BTreeMap::new(),
        })
    }

    pub(crate) fn params(&self, component: Component) -> &Params {
        &self
            .world
            .iter()
            .find(|(c, _)| *c == component)
            .expect("every world component has parameters")
            .1
    }

    pub(crate) fn dits(&self) -> impl Iterator<Item = (Component, &Params)> {
        self.world
            .iter()
            .filter(|(c, _)| c.is_dit())
            .map(|(c, p)| (*c, p))
    }
}

/// Builds component `name` from `vb` (to create its parameters).
fn build_check(
    component: Component,
    cfg: &WorldModelConfig,
    vb: unidwm_models::vars::Vars,
) -> Result<()> {
    match component {
        Component::DynamicEncoder => DynamicEncoder::new(&cfg.dynamic_encoder, vb).map(|_| ()),
        Component::GeometryDecoder => GeometryDecoder::new(&cfg.geometry_decoder, vb).map(|_| ()),
        Component::EgoDecoder => EgoDecoder::new(&cfg.ego_decoder, vb).map(|_| ()),
        Component::FrameDit => FrameDit::new(&cfg.frame_dit, vb).map(|_| ()),
        Component::TrajectoryDit => TrajectoryDit::new(&cfg.trajectory_dit, vb).map(|_| ()),
        Component::StaticEncoder | Component::RgbDecoder => Err(Error::internal(format!(
            "{} is not trained with the world components",
            component.name()
        ))),
    }
}
