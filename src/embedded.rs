//! The embedded default model, served and used when no `--model` directory is given: until a
//! trained default ships in `weights/`, the `tiny` preset with seeded random (untrained) weights.

use std::path::Path;

use candle_core::Device;

use crate::error::Result;
use crate::models::world_model::{preset_static_encoder, WorldModel, WorldModelConfig};

pub const EMBEDDED_PRESET: &str = "tiny";
pub const EMBEDDED_SEED: u64 = 0;

/// The embedded default model.
pub fn embedded_model(device: &Device) -> Result<WorldModel> {
    let arch = preset_static_encoder(EMBEDDED_PRESET)?;
    let mut cfg = WorldModelConfig::preset(EMBEDDED_PRESET, &arch, "static_encoder")?;
    cfg.seed = Some(EMBEDDED_SEED);
    Ok(WorldModel::random(cfg, &arch, None, EMBEDDED_SEED, device)?.model)
}

/// The model in `dir`, or the embedded default when `dir` is `None`.
pub fn load_model(dir: Option<&Path>, device: &Device) -> Result<WorldModel> {
    match dir {
        Some(dir) => WorldModel::load(dir, device),
        None => embedded_model(device),
    }
}
