//! Tuning a trained model's planner (the trajectory DiT) alone on planner items, with every
//! other component as it is: the DAgger-style step of the closed loop (`unidwm tune-planner`),
//! where the items are the states the model's own driving visits, labelled by a privileged
//! teacher. The world state z the items hold is the served model's own, so the rest of the model
//! must stay exactly as it was: only `trajectory_dit.safetensors` changes.

use std::path::Path;

use candle_core::{DType, Device, Tensor};

use unidwm_core::error::{Error, Result};
use unidwm_kernels::precision::Compute;
use unidwm_models::trajectory_dit::TrajectoryDit;
use unidwm_models::world_model::{Component, WorldModel, WorldModelConfig};

use crate::flow_losses::{trajectory_flow_loss, PlannerItems};
use crate::params::{AdamW, AdamWConfig, Params};
use crate::schedule::learning_rate;

/// How the planner is tuned.
#[derive(Debug, Clone, Copy)]
pub struct PlannerTuning {
    pub steps: usize,
    /// Items per update.
    pub batch: usize,
    /// Peak learning rate (warm-up, then cosine decay to a tenth, as the stages' schedules).
    pub lr: f64,
    pub seed: u64,
}

impl PlannerTuning {
    fn validate(&self) -> Result<()> {
        if self.steps == 0 || self.batch == 0 {
            return Err(Error::invalid(
                "planner tuning needs at least one step and one item per batch",
            ));
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(Error::invalid(format!(
                "planner tuning: the learning rate must be positive and finite, not {}",
                self.lr
            )));
        }
        Ok(())
    }
}

/// The trajectory DiT's weights in `model_dir`, as f32 variables (a packed model keeps f16).
fn planner_params(model_dir: &Path, device: &Device) -> Result<Params> {
    let path = model_dir.join(format!("{}.safetensors", Component::TrajectoryDit.name()));
    let params = Params::load(&path, device)?;
    let as_f32: Vec<(String, Tensor)> = params
        .vars()
        .map(|(name, var)| Ok((name.clone(), var.as_tensor().to_dtype(DType::F32)?)))
        .collect::<Result<_>>()?;
    Params::from_tensors(as_f32, device)
}

/// Items per batch from each set of `weights`: the batch shared out in proportion, at least
/// one each.
fn batch_shares(weights: &[f64], batch: usize) -> Result<Vec<usize>> {
    let total: f64 = weights.iter().sum();
    if weights.is_empty()
        || batch < weights.len()
        || weights.iter().any(|w| !(w.is_finite() && *w > 0.0))
    {
        return Err(Error::invalid(format!(
            "planner tuning: {} sets of items (weights {weights:?}) for batches of {batch}",
            weights.len()
        )));
    }
    Ok(weights
        .iter()
        .map(|w| ((batch as f64 * w / total).round() as usize).max(1))
        .collect())
}

/// Tunes the trajectory DiT of `model_dir` on `sets` of items, each `(items, weight)` a share
/// of every batch in proportion to its weight, and writes the model, the tuned planner in f32
/// and every other file copied unchanged, to `out`. Returns each step's loss.
pub fn tune_planner(
    model_dir: &Path,
    out: &Path,
    sets: &[(&PlannerItems, f64)],
    opts: &PlannerTuning,
    device: &Device,
) -> Result<Vec<f32>> {
    opts.validate()?;
    let weights: Vec<f64> = sets.iter().map(|(_, w)| *w).collect();
    let shares = batch_shares(&weights, opts.batch)?;
    let config = WorldModelConfig::read(model_dir)?;
    let params = planner_params(model_dir, device)?;
    let mut adam = AdamW::new(
        AdamWConfig {
            lr: opts.lr,
            ..AdamWConfig::default()
        },
        &[(Component::TrajectoryDit.name(), &params)],
    )?;
    let pose_scale = Tensor::new(&config.trajectory.pose_scale, device)?;
    let mut losses = Vec::with_capacity(opts.steps);
    for step in 0..opts.steps {
        let seed = opts.seed.wrapping_add(step as u64);
        let parts = sets
            .iter()
            .zip(&shares)
            .enumerate()
            .map(|(i, ((set, _), &share))| set.draw(share, seed ^ ((i as u64) << 48)))
            .collect::<Result<Vec<_>>>()?;
        let batch = PlannerItems::cat(&parts.iter().collect::<Vec<_>>())?;
        let dit = TrajectoryDit::new(&config.trajectory_dit, params.var_builder())?;
        let loss = trajectory_flow_loss(&dit, &pose_scale, &batch, seed)?;
        let value = loss.to_scalar::<f32>()?;
        if !value.is_finite() {
            return Err(Error::internal(format!(
                "planner tuning step {}: the loss is not finite",
                step + 1
            )));
        }
        adam.step(&loss.backward()?, learning_rate(opts.lr, step, opts.steps))?;
        losses.push(value);
    }
    write_tuned(model_dir, out, &params, device)?;
    Ok(losses)
}

/// `model_dir` copied to `out` with the tuned planner in place of its own; the result must load
/// as served.
fn write_tuned(model_dir: &Path, out: &Path, planner: &Params, device: &Device) -> Result<()> {
    copy_dir(model_dir, out)?;
    planner.save(&out.join(format!("{}.safetensors", Component::TrajectoryDit.name())))?;
    WorldModel::load(out, device, Compute::F32)?;
    Ok(())
}

fn copy_dir(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to).map_err(|e| Error::io(to, e))?;
    for entry in std::fs::read_dir(from).map_err(|e| Error::io(from, e))? {
        let entry = entry.map_err(|e| Error::io(from, e))?;
        let (src, dst) = (entry.path(), to.join(entry.file_name()));
        if src.is_dir() {
            copy_dir(&src, &dst)?;
        } else {
            std::fs::copy(&src, &dst).map_err(|e| Error::io(&src, e))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::options::TrainOptions;
    use crate::trainer::Trainer;
    use unidwm_models::flow::seeded_noise;

    /// Random items of the planner's shapes for `config`.
    fn items(config: &WorldModelConfig, count: usize, seed: u64) -> PlannerItems {
        let cpu = Device::Cpu;
        let tokens = 6;
        let history = config.trajectory_dit.ego_history.max(1);
        PlannerItems {
            z: seeded_noise(
                (count, tokens, config.trajectory_dit.latent_dim),
                seed,
                &cpu,
            )
            .unwrap(),
            ego: seeded_noise((count, history, 8), seed + 1, &cpu).unwrap(),
            command: Tensor::ones((count, 4), DType::F32, &cpu).unwrap(),
            future: seeded_noise((count, config.trajectory_dit.poses, 3), seed + 2, &cpu).unwrap(),
        }
    }

    /// Tuning fits the items it is given, writes a model that loads, and changes the planner's
    /// file only; items survive a save and a load.
    #[test]
    fn tuning_fits_its_items_and_changes_only_the_planner() {
        let dir = tempfile::tempdir().unwrap();
        let base = dir.path().join("base");
        let trainer = Trainer::new(TrainOptions::small(&base), &Device::Cpu).unwrap();
        trainer.write_model().unwrap();
        let a = items(&trainer.config, 8, 1);
        let b = items(&trainer.config, 4, 9);
        let path = dir.path().join("items.safetensors");
        a.save(&path).unwrap();
        let loaded = PlannerItems::load(&path, &Device::Cpu).unwrap();
        assert_eq!(
            loaded.z.to_vec3::<f32>().unwrap(),
            a.z.to_vec3::<f32>().unwrap()
        );

        let out = dir.path().join("tuned");
        let opts = PlannerTuning {
            steps: 60,
            batch: 8,
            lr: 3e-3,
            seed: 5,
        };
        let sets = [(&loaded, 1.0), (&b, 1.0)];
        let losses = tune_planner(&base, &out, &sets, &opts, &Device::Cpu).unwrap();
        let mean = |s: &[f32]| s.iter().sum::<f32>() / s.len() as f32;
        let (first, last) = (mean(&losses[..10]), mean(&losses[50..]));
        assert!(last < 0.8 * first, "the loss went from {first} to {last}");
        let planner = format!("{}.safetensors", Component::TrajectoryDit.name());
        for entry in std::fs::read_dir(&base).unwrap() {
            let name = entry.unwrap().file_name().into_string().unwrap();
            let (before, after) = (base.join(&name), out.join(&name));
            if before.is_dir() {
                assert!(after.is_dir(), "{name}");
                continue;
            }
            let same = std::fs::read(&before).unwrap() == std::fs::read(&after).unwrap();
            assert_eq!(same, name != planner, "{name}");
        }
        let bad = PlannerTuning { batch: 1, ..opts };
        assert!(tune_planner(&base, &out, &[(&a, 1.0), (&b, 1.0)], &bad, &Device::Cpu).is_err());
        assert!(tune_planner(&base, &out, &[(&a, 0.0)], &opts, &Device::Cpu).is_err());
    }

    #[test]
    fn batches_are_shared_out_by_weight() {
        assert_eq!(batch_shares(&[1.0, 1.0], 64).unwrap(), vec![32, 32]);
        assert_eq!(batch_shares(&[1.0, 2.0], 63).unwrap(), vec![21, 42]);
        assert_eq!(batch_shares(&[100.0, 1.0], 8).unwrap(), vec![8, 1]);
        assert!(batch_shares(&[1.0, 1.0, 1.0], 2).is_err());
        assert!(batch_shares(&[], 8).is_err());
        assert!(batch_shares(&[f64::NAN], 8).is_err());
    }
}
