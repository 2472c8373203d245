//! Writes the world states z of a trained run's cached stage-2 sequences, with their ego status,
//! command and future poses, for probing what a planner can read from them
//! (`tools/probe_planner_inputs.py`).
//!
//!     cargo run --release --example dump_world_states -- MODEL_DIR LATENTS_DIR SEQUENCES OUT.safetensors
//!
//! `LATENTS_DIR` is a run's `checkpoint/stage2_latents` of `SEQUENCES` sequences (its
//! `--stage2-sequences`); `MODEL_DIR` a model trained on the same stage-0 weights (its dynamic
//! encoder computes z).

use std::path::Path;

use candle_core::{Device, Tensor};
use unidwm::models::world_model::WorldModel;
use unidwm::static_encoder::StaticEncoder;
use unidwm::train::latents::{chunk_path, LatentSet};
use unidwm::{Error, Result};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = || Error::invalid("usage: dump_world_states MODEL_DIR LATENTS_DIR SEQUENCES OUT");
    let [model_dir, latents, sequences, out] = args.as_slice() else {
        return Err(usage());
    };
    let (model_dir, latents, out) = (Path::new(model_dir), Path::new(latents), Path::new(out));
    let sequences: usize = sequences.parse().map_err(|_| usage())?;
    let device = Device::Cpu;
    let model = WorldModel::load(model_dir, &device, unidwm::precision::Compute::F32)?;
    let StaticEncoder::DcAe(autoencoder) = &model.static_encoder else {
        return Err(Error::invalid("the model's static encoder is not a DC-AE"));
    };
    // Only cached chunks are read: the placeholder seeds just size the set.
    for index in 0..sequences.div_ceil(64) {
        let chunk = chunk_path(latents, index);
        if !chunk.is_file() {
            return Err(Error::invalid(format!("{} is missing", chunk.display())));
        }
    }
    let seeds: Vec<u64> = (0..sequences as u64).collect();
    let input = (model.config.input.height, model.config.input.width);
    let bar = indicatif::ProgressBar::hidden();
    let patch = model.config.static_encoder.token_patch;
    let set = LatentSet::build_or_load(latents, &seeds, input, autoencoder, patch, &device, &bar)?;
    let z = set.world_states(&model.dynamic_encoder)?;
    eprintln!("z {:?} of {} sequences", z.dims(), set.len());
    let tensors: std::collections::HashMap<String, Tensor> = [
        ("z", z),
        ("ego", set.ego.clone()),
        ("command", set.command.clone()),
        ("future", set.future.clone()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    candle_core::safetensors::save(&tensors, out)?;
    Ok(())
}
