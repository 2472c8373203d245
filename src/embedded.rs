//! The embedded default model, served and used when no `--model` directory is given: the `sim`
//! preset trained on the synthetic driving world (`unidwm train`), stored in f16 under
//! `weights/default` and compiled into the binary, so a fresh install serves it with no files
//! and no downloads.
//!
//! At first use the embedded files are written once to a cache directory named by their content
//! hash, and loaded from there by the same strict loader as any model directory.

use std::path::{Path, PathBuf};

use candle_core::Device;

use unidwm_core::error::{Error, Result};
use unidwm_kernels::precision::Compute;
use unidwm_models::world_model::{WorldModel, WorldModelConfig};

/// The embedded model's architecture preset.
pub const EMBEDDED_PRESET: &str = "sim";

/// The files of `weights/default`, by their path in a model directory.
const FILES: &[(&str, &[u8])] = &[
    (
        "config.json",
        include_bytes!("../weights/default/config.json"),
    ),
    (
        "dynamic_encoder.safetensors",
        include_bytes!("../weights/default/dynamic_encoder.safetensors"),
    ),
    (
        "geometry_decoder.safetensors",
        include_bytes!("../weights/default/geometry_decoder.safetensors"),
    ),
    (
        "ego_decoder.safetensors",
        include_bytes!("../weights/default/ego_decoder.safetensors"),
    ),
    (
        "frame_dit.safetensors",
        include_bytes!("../weights/default/frame_dit.safetensors"),
    ),
    (
        "trajectory_dit.safetensors",
        include_bytes!("../weights/default/trajectory_dit.safetensors"),
    ),
    (
        "static_encoder/config.json",
        include_bytes!("../weights/default/static_encoder/config.json"),
    ),
    (
        "static_encoder/diffusion_pytorch_model.safetensors",
        include_bytes!("../weights/default/static_encoder/diffusion_pytorch_model.safetensors"),
    ),
];

/// 64-bit FNV-1a over every embedded file (names and contents).
fn content_hash() -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for (name, bytes) in FILES {
        for b in name.as_bytes().iter().chain(*bytes) {
            h ^= u64::from(*b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

/// Where unidwm keeps what it writes for itself (the embedded model's files, the kernel
/// timings): `$UNIDWM_CACHE_DIR`, else `$XDG_CACHE_HOME/unidwm`, else `~/.cache/unidwm`, else
/// the system temporary directory.
pub fn cache_root() -> PathBuf {
    let var = |k: &str| {
        std::env::var_os(k)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    var("UNIDWM_CACHE_DIR")
        .or_else(|| var("XDG_CACHE_HOME").map(|p| p.join("unidwm")))
        .or_else(|| var("HOME").map(|p| p.join(".cache").join("unidwm")))
        .unwrap_or_else(|| std::env::temp_dir().join("unidwm"))
}

/// The embedded model as a directory on disk (written on first use).
pub fn embedded_model_dir() -> Result<PathBuf> {
    let root = cache_root();
    let dir = root.join(format!("default-{:016x}", content_hash()));
    if dir.join("config.json").is_file() {
        return Ok(dir);
    }
    // Written to a private directory and renamed into place, so that concurrent first starts
    // never read a half-written model.
    let staging = root.join(format!(
        ".staging-{}-{:x}",
        std::process::id(),
        content_hash()
    ));
    for (name, bytes) in FILES {
        let path = staging.join(name);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
        std::fs::write(&path, bytes).map_err(|e| Error::io(&path, e))?;
    }
    if std::fs::rename(&staging, &dir).is_err() {
        // Another process won the race: its copy is identical.
        let _ = std::fs::remove_dir_all(&staging);
        if !dir.join("config.json").is_file() {
            return Err(Error::io(
                &dir,
                std::io::Error::other("could not write the embedded model"),
            ));
        }
    }
    Ok(dir)
}

/// The embedded default model, its layers to run at `compute`.
pub fn embedded_model(device: &Device, compute: Compute) -> Result<WorldModel> {
    WorldModel::load(&embedded_model_dir()?, device, compute)
}

/// The configuration of the model in `dir`, or of the embedded default when `dir` is `None`,
/// without loading any weights.
pub fn model_config(dir: Option<&Path>) -> Result<WorldModelConfig> {
    match dir {
        Some(dir) => WorldModelConfig::read(dir),
        None => serde_json::from_slice(FILES[0].1)
            .map_err(|e| Error::internal(format!("the embedded model's config.json: {e}"))),
    }
}

/// The model in `dir`, or the embedded default when `dir` is `None`, to run at `compute`.
pub fn load_model(dir: Option<&Path>, device: &Device, compute: Compute) -> Result<WorldModel> {
    match dir {
        Some(dir) => WorldModel::load(dir, device, compute),
        None => embedded_model(device, compute),
    }
}

/// Whether the embedded model is trained (the file in `weights/default` says so).
pub fn embedded_is_trained() -> bool {
    serde_json::from_slice::<serde_json::Value>(FILES[0].1)
        .ok()
        .and_then(|v| v.get("trained").and_then(|t| t.as_bool()))
        .unwrap_or(false)
}
