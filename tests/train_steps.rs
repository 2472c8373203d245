//! Training: a few optimiser steps on one batch lower each stage's loss, and a short run
//! writes a model directory that loads and resumes.

use candle_core::Device;
use unidwm::train::{data, TrainOptions, Trainer};

fn options(out: &std::path::Path, steps: [usize; 3]) -> TrainOptions {
    TrainOptions {
        out: out.to_path_buf(),
        preset: "sim".into(),
        seed: 0,
        batch_size: [1, 1, 1],
        steps,
        lr: [2e-3, 1e-3, 1e-3],
        stage2_sequences: 2,
        trajectory_batch2: 2,
        trajectory_updates2: 2,
        checkpoint_every: 1,
        resume: false,
        progress: false,
    }
}

#[test]
fn a_few_steps_on_one_batch_lower_every_stage_loss() {
    let dir = tempfile::tempdir().unwrap();
    let mut trainer = Trainer::new(options(dir.path(), [1, 1, 1]), &Device::Cpu).unwrap();
    let batch = data::batch(&[11, 12], 64, 112, &Device::Cpu).unwrap();
    for stage in 0..3 {
        if stage == 1 {
            // As after stage 0: latents scaled to unit variance.
            trainer.calibrate_scaling_factor().unwrap();
        }
        // Stage 1 fine-tunes exp-activated heads (touchy); the DiTs start at adaLN-Zero.
        let lr = if stage == 1 { 3e-4 } else { 1e-3 };
        let steps = trainer.fit_batch(&batch, stage, 8, lr).unwrap();
        let losses: Vec<f32> = steps.iter().map(|s| s.total).collect();
        let (first, last) = (losses[0], *losses.last().unwrap());
        assert!(
            losses.iter().all(|l| l.is_finite()) && last < 0.9 * first,
            "stage {stage}: losses {losses:?}"
        );
    }
}

#[test]
fn a_short_run_writes_a_loadable_model_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    // Two stage-2 steps: a mid-stage checkpoint holds both DiTs' optimisers.
    let mut trainer = Trainer::new(options(dir.path(), [2, 1, 2]), &Device::Cpu).unwrap();
    trainer.run().unwrap();
    let model = unidwm::models::world_model::WorldModel::load(dir.path(), &Device::Cpu).unwrap();
    assert!(model.config.trained);
    // Stage 2 rendered its sequences once, into the checkpoint directory.
    let chunk = dir
        .path()
        .join("checkpoint/stage2_latents/chunk-00000.safetensors");
    assert!(chunk.is_file(), "{} is missing", chunk.display());
    assert_eq!(
        (model.config.input.height, model.config.input.width),
        (64, 112)
    );
    // Finished stages leave no optimiser state behind.
    let leftovers: Vec<_> = std::fs::read_dir(dir.path().join("checkpoint"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("optimizer"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    // Everything is done: resuming runs no further step.
    let mut opts = options(dir.path(), [2, 1, 2]);
    opts.resume = true;
    let mut again = Trainer::new(opts, &Device::Cpu).unwrap();
    again.run().unwrap();
    assert!(again.reports.is_empty(), "{:?}", again.reports);
}
