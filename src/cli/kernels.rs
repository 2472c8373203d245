//! The compute path each command runs on: resolved once, from `--precision`, by
//! [`unidwm_kernels::selection::choose`] on the GEMM shapes of the model the command will
//! load (timed once per machine and cached: [`super::kernel_cache`]), and passed down as a
//! value.

use std::path::Path;

use unidwm::embedded::model_config;
use unidwm::{Error, Result};
use unidwm_kernels::precision::Precision;
use unidwm_kernels::selection::{choose_timed, GemmShape, KernelChoice};

use super::kernel_cache::KernelCache;
use unidwm_models::world_model::WorldModelConfig;

/// The shapes `auto` times: those of the model in `dir` (the embedded default when `None`),
/// or of `preset`; the embedded default's when neither can be read (the command itself then
/// reports why).
pub fn shapes_of(dir: Option<&Path>, preset: Option<&str>) -> Vec<GemmShape> {
    let config = match (dir, preset) {
        (None, Some(p)) => super::world::preset_config(p).map(|(cfg, _)| cfg),
        _ => model_config(dir),
    };
    config
        .or_else(|_| model_config(None))
        .map(|cfg| distinct_shapes(&cfg))
        .unwrap_or_default()
}

fn distinct_shapes(cfg: &WorldModelConfig) -> Vec<GemmShape> {
    let mut shapes = cfg.gemm_shapes();
    shapes.sort_by_key(|s| (s.m, s.k, s.n));
    shapes.dedup();
    shapes
}

/// Chooses the compute path, `auto` from the timings `cache` keeps for this machine or timed
/// now, and logs the choice (and any fallback, as a warning).
pub fn choose_logged(
    precision: Precision,
    shapes: &[GemmShape],
    cache: &KernelCache,
) -> Result<KernelChoice> {
    let mut cached_in = None;
    let mut choice = choose_timed(precision, |paths| {
        let (candidates, from) = cache.candidates(paths, shapes);
        cached_in = from;
        candidates
    })
    .map_err(Error::invalid)?;
    choice.timings_from = cached_in.map(|p| p.display().to_string());
    let measured: Vec<String> = choice
        .candidates
        .iter()
        .map(|c| format!("{} {:.1} GFLOP/s", c.compute.kernel_name(), c.gflops))
        .collect();
    tracing::info!(
        compute = %choice.compute,
        cpu = %choice.cpu.model,
        measured = %measured.join(", "),
        self_check = choice.self_check.passed,
        timings_from = choice.timings_from.as_deref().unwrap_or("timed now"),
        "precision"
    );
    if let Some(why) = &choice.fallback {
        tracing::warn!("{why}");
    }
    Ok(choice)
}
