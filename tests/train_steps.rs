//! Training: a few optimiser steps on one batch lower each stage's loss, and a short run
//! writes a model directory that loads and resumes.

use candle_core::Device;
use unidwm::models::world_model::StaticEncoderArch;
use unidwm::train::{data, TrainOptions, Trainer};

fn options(out: &std::path::Path, steps: [usize; 3]) -> TrainOptions {
    TrainOptions {
        steps,
        lr: [2e-3, 1e-3, 1e-3],
        trajectory_updates2: 2,
        // Below the early-update cap (1 + t) / (10 + t), so each decay is the one used.
        ema_decays: vec![0.05, 0.0],
        ..TrainOptions::small(out)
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
    let model = unidwm::models::world_model::WorldModel::load(
        dir.path(),
        &Device::Cpu,
        unidwm::precision::Compute::F32,
    )
    .unwrap();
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
    // The preset's f8 autoencoder, read in 2x2 tokens: the 4x7 grid.
    assert_eq!(model.config.static_encoder.token_patch, 2);
    assert_eq!(model.config.grid(), (4, 7));
    // Finished stages leave no optimiser state behind.
    let leftovers: Vec<_> = std::fs::read_dir(dir.path().join("checkpoint"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("optimizer"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    // The model's DiTs are the first moving average, which differs from the raw weights kept in
    // the checkpoint; an average of decay 0 is the raw weights.
    let read = |path: std::path::PathBuf| {
        let t = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
        t["final_layer.linear.weight"]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    let ck = dir.path().join("checkpoint");
    let served = read(dir.path().join("frame_dit.safetensors"));
    let raw = read(ck.join("frame_dit.safetensors"));
    assert_eq!(served, read(ck.join("ema-0.05/frame_dit.safetensors")));
    assert_ne!(served, raw);
    assert_eq!(raw, read(ck.join("ema-0/frame_dit.safetensors")));
    // Everything is done: resuming runs no further step.
    let mut opts = options(dir.path(), [2, 1, 2]);
    opts.resume = true;
    let mut again = Trainer::new(opts, &Device::Cpu).unwrap();
    again.run().unwrap();
    assert!(again.reports.is_empty(), "{:?}", again.reports);
    // The checkpoint keeps each part's time, and a resumed run adds the time it records for a
    // part to its own (stage 2 from its start here: mid-stage, a finished run keeps no
    // optimiser state to resume from).
    let state_path = ck.join("state.json");
    let seconds_of = |path: &std::path::Path| {
        let text = std::fs::read_to_string(path).unwrap();
        serde_json::from_str::<serde_json::Value>(&text).unwrap()["seconds"].clone()
    };
    let finished = seconds_of(&state_path);
    for part in ["0/autoencoder", "1/world", "2/flows"] {
        assert!(finished[part].as_f64().unwrap() > 0.0, "{part}: {finished}");
    }
    let mut earlier = finished.clone();
    earlier["2/flows"] = 1000.0.into();
    let state = serde_json::json!({"stage": 2, "step": 0, "seconds": earlier});
    std::fs::write(&state_path, state.to_string()).unwrap();
    let mut opts = options(dir.path(), [2, 1, 2]);
    opts.resume = true;
    let mut resumed = Trainer::new(opts, &Device::Cpu).unwrap();
    resumed.run().unwrap();
    let part = &resumed.reports[0];
    assert_eq!((part.stage, part.objective, part.steps), (2, "flows", 2));
    assert_eq!(part.total_seconds, 1000.0 + part.seconds, "{part:?}");
    let after = seconds_of(&state_path);
    // Recorded at the last checkpoint, just before the report.
    let recorded = after["2/flows"].as_f64().unwrap();
    assert!(
        recorded > 1000.0 && recorded <= part.total_seconds,
        "{recorded} {part:?}"
    );
    assert_eq!(after["0/autoencoder"], finished["0/autoencoder"]);
    // Resumed mid-stage-2 with a decay the run did not keep: refused, saying which flag.
    std::fs::write(ck.join("state.json"), r#"{"stage":2,"step":1}"#).unwrap();
    let mut opts = options(dir.path(), [2, 1, 2]);
    opts.resume = true;
    opts.ema_decays = vec![0.5];
    let e = Trainer::new(opts, &Device::Cpu).unwrap().run().unwrap_err();
    assert!(e.to_string().contains("--ema-decay"), "{e}");
}

/// The sim preset's autoencoder (f8) with `latent` channels.
fn f8(latent: usize) -> StaticEncoderArch {
    let mut cfg = unidwm::models::world_model::preset_static_encoder("sim")
        .unwrap()
        .hf_config();
    cfg["latent_channels"] = latent.into();
    StaticEncoderArch::from_json(cfg).unwrap()
}

#[test]
fn a_stage_zero_run_of_another_autoencoder_writes_it_and_resumes_into_the_world_model() {
    let dir = tempfile::tempdir().unwrap();
    let steps = [2, 1, 1];
    // One latent cell per token (the preset would read 2x2).
    let options = |dir: &std::path::Path, steps| TrainOptions {
        static_token_patch: Some(1),
        ..options(dir, steps)
    };
    let mut trainer =
        Trainer::with_static_encoder(options(dir.path(), steps), Some(f8(16)), &Device::Cpu)
            .unwrap();
    trainer.run_until(0).unwrap();
    assert_eq!(trainer.reports.len(), 1);
    // Only the autoencoder is written, with its calibrated scaling factor.
    let enc_dir = dir.path().join("static_encoder");
    let arch = StaticEncoderArch::read(&enc_dir).unwrap();
    assert_eq!((arch.stride(), arch.channels()), (8, 16));
    let StaticEncoderArch::DcAe(cfg) = &arch else {
        panic!("not a DC-AE")
    };
    assert_ne!(cfg.scaling_factor, 1.0);
    unidwm::static_encoder::StaticEncoder::load(
        &enc_dir,
        &Device::Cpu,
        unidwm::precision::Compute::F32,
    )
    .unwrap();
    assert!(!dir.path().join("config.json").exists());
    // Resuming with another autoencoder is refused: the checkpoint is not its.
    let mut opts = options(dir.path(), steps);
    opts.resume = true;
    let mut other = Trainer::with_static_encoder(opts.clone(), Some(f8(32)), &Device::Cpu).unwrap();
    let e = other.run().unwrap_err();
    assert!(e.to_string().contains("--static-encoder-config"), "{e}");
    // With the same one it goes on with stages 1 and 2, on an 8x14 grid.
    let mut again = Trainer::with_static_encoder(opts, Some(f8(16)), &Device::Cpu).unwrap();
    again.run().unwrap();
    let stages: Vec<usize> = again.reports.iter().map(|r| r.stage).collect();
    assert_eq!(stages, [1, 2]);
    let model = unidwm::models::world_model::WorldModel::load(
        dir.path(),
        &Device::Cpu,
        unidwm::precision::Compute::F32,
    )
    .unwrap();
    assert_eq!(model.config.grid(), (8, 14));
    assert_eq!(model.config.static_encoder.channels, 16);
}

#[test]
fn a_learning_rate_that_is_not_positive_is_refused_naming_its_flag() {
    let dir = tempfile::tempdir().unwrap();
    for (lr, refine_lr, frame_lr, flag) in [
        ([1e-3, -1e-3, 1e-3], 1e-4, 2e-4, "--lr1"),
        ([1e-3; 3], f64::NAN, 2e-4, "--geometry-refine-lr"),
        ([1e-3; 3], 0.0, 2e-4, "--geometry-refine-lr"),
        ([1e-3; 3], 1e-4, -2e-4, "--frame-refine-lr"),
    ] {
        let opts = TrainOptions {
            lr,
            geometry_refine_lr: refine_lr,
            frame_refine_lr: frame_lr,
            ..options(dir.path(), [1, 1, 1])
        };
        let e = Trainer::new(opts, &Device::Cpu).err().expect("refused");
        assert!(e.to_string().starts_with(flag), "{e}");
    }
}

#[test]
fn a_frame_sampler_share_outside_zero_to_one_is_refused_naming_its_flag() {
    let dir = tempfile::tempdir().unwrap();
    for share in [-0.1, 1.5, f64::NAN] {
        let opts = TrainOptions {
            frame_sampler_times: share,
            ..options(dir.path(), [1, 1, 1])
        };
        let e = Trainer::new(opts, &Device::Cpu).err().expect("refused");
        assert!(e.to_string().starts_with("--frame-sampler-times"), "{e}");
    }
}

#[test]
fn run_until_refuses_a_stage_past_the_last() {
    let dir = tempfile::tempdir().unwrap();
    let mut trainer = Trainer::new(options(dir.path(), [1, 1, 1]), &Device::Cpu).unwrap();
    let e = trainer.run_until(3).unwrap_err();
    assert!(e.to_string().contains("not 3"), "{e}");
}

#[test]
fn an_f8_autoencoder_read_in_2x2_tokens_has_the_f16_grid_and_predicts_frames() {
    let dir = tempfile::tempdir().unwrap();
    let mut opts = options(dir.path(), [1, 1, 1]);
    opts.static_token_patch = Some(2);
    let mut trainer =
        Trainer::with_static_encoder(opts.clone(), Some(f8(16)), &Device::Cpu).unwrap();
    trainer.run_until(1).unwrap();
    // A resume that would read the latent in other tokens is refused, naming the flag.
    opts.resume = true;
    let mut other = opts.clone();
    other.static_token_patch = Some(1);
    let e = Trainer::with_static_encoder(other, Some(f8(16)), &Device::Cpu)
        .unwrap()
        .run()
        .unwrap_err();
    assert!(e.to_string().contains("--static-token-patch"), "{e}");
    Trainer::with_static_encoder(opts, Some(f8(16)), &Device::Cpu)
        .unwrap()
        .run()
        .unwrap();
    let model = unidwm::models::world_model::WorldModel::load(
        dir.path(),
        &Device::Cpu,
        unidwm::precision::Compute::F32,
    )
    .unwrap();
    // 8x14 latent cells of 16 channels: 4x7 tokens of 64.
    assert_eq!(model.config.grid(), (4, 7));
    assert_eq!(model.config.static_encoder.channels, 64);
    assert_eq!(model.config.static_encoder.token_patch, 2);
    let pipeline = unidwm::pipeline::Pipeline::new(model);
    let frames: Vec<image::RgbImage> = unidwm::sim::sample(5, 64, 112)
        .unwrap()
        .images
        .into_iter()
        .take(4)
        .collect();
    let history = unidwm::request::History::from_images(
        &frames,
        unidwm::domain::EgoInput::default(),
        unidwm::domain::DrivingCommand::Straight,
        &pipeline.limits(),
    )
    .unwrap();
    let sampling = unidwm::request::Sampling::new(Some(2), 0).unwrap();
    let request = unidwm::request::PredictRequest::new(history, 1, sampling).unwrap();
    let predicted = pipeline.predict(&request).unwrap();
    assert_eq!(predicted.frames.len(), 1);
}

/// The tensors of a checkpoint file, flattened.
fn tensors_of(path: &std::path::Path) -> std::collections::BTreeMap<String, Vec<f32>> {
    candle_core::safetensors::load(path, &Device::Cpu)
        .unwrap()
        .into_iter()
        .map(|(name, t)| (name, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect()
}

#[test]
fn the_geometry_refinement_trains_the_geometry_decoder_alone_and_resumes_from_a_finished_stage_one()
{
    let steps = [1, 1, 1];
    let run = |refine: usize, dir: &std::path::Path| {
        let opts = TrainOptions {
            geometry_refine_steps: refine,
            ..options(dir, steps)
        };
        Trainer::new(opts, &Device::Cpu)
            .unwrap()
            .run_until(1)
            .unwrap();
    };
    let (plain, refined) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    run(0, plain.path());
    run(2, refined.path());
    let file = |dir: &tempfile::TempDir, name: &str| {
        tensors_of(&dir.path().join(format!("checkpoint/{name}.safetensors")))
    };
    // z's encoder and the ego decoder are as stage 1's joint steps left them.
    for name in ["dynamic_encoder", "ego_decoder"] {
        assert_eq!(file(&plain, name), file(&refined, name), "{name}");
    }
    assert_ne!(
        file(&plain, "geometry_decoder"),
        file(&refined, "geometry_decoder")
    );
    // A finished stage 1 (the state is stage 2's step 0) resumed at the refinement's first
    // step, with no optimiser state, refines exactly as the run straight through did.
    let state = plain.path().join("checkpoint/state.json");
    std::fs::write(&state, r#"{"stage":1,"step":1}"#).unwrap();
    let opts = TrainOptions {
        geometry_refine_steps: 2,
        resume: true,
        ..options(plain.path(), steps)
    };
    let mut resumed = Trainer::new(opts, &Device::Cpu).unwrap();
    resumed.run_until(1).unwrap();
    assert_eq!(resumed.reports.len(), 1);
    assert_eq!(resumed.reports[0].steps, 2);
    assert_eq!(resumed.reports[0].objective, "geometry_refinement");
    for name in ["dynamic_encoder", "ego_decoder", "geometry_decoder"] {
        assert_eq!(file(&plain, name), file(&refined, name), "{name}");
    }
}

#[test]
fn the_frame_refinement_trains_the_frame_dit_alone_from_its_average_and_resumes() {
    let steps = [1, 1, 2];
    let run = |refine: usize, lr: f64, dir: &std::path::Path| {
        let opts = TrainOptions {
            frame_refine_steps: refine,
            frame_refine_lr: lr,
            // Large enough that the raw weights leave their average within two steps.
            lr: [2e-3, 1e-3, 3e-2],
            ..options(dir, steps)
        };
        let mut trainer = Trainer::new(opts, &Device::Cpu).unwrap();
        trainer.run().unwrap();
        trainer.reports
    };
    let dirs: Vec<_> = (0..3).map(|_| tempfile::tempdir().unwrap()).collect();
    run(0, 2e-4, dirs[0].path());
    // Stage 2's joint steps and its refinement are reported apart, each with its own steps.
    let parts: Vec<_> = run(2, 2e-4, dirs[1].path())
        .into_iter()
        .filter(|r| r.stage == 2)
        .map(|r| (r.objective, r.steps))
        .collect();
    assert_eq!(parts, [("flows", 2), ("frame_refinement", 2)]);
    // A rate too small to move anything: the refined weights are where it started.
    run(2, 1e-12, dirs[2].path());
    let file = |dir: &tempfile::TempDir, name: &str| tensors_of(&dir.path().join(name));
    let (plain, refined, still) = (&dirs[0], &dirs[1], &dirs[2]);
    // The trajectory DiT, its average and the shipped copy are as the joint steps left them.
    for name in [
        "checkpoint/trajectory_dit.safetensors",
        "checkpoint/ema-0.05/trajectory_dit.safetensors",
        "trajectory_dit.safetensors",
    ] {
        assert_eq!(file(plain, name), file(refined, name), "{name}");
    }
    for name in ["checkpoint/frame_dit.safetensors", "frame_dit.safetensors"] {
        assert_ne!(file(plain, name), file(refined, name), "{name}");
    }
    // It starts from the joint steps' first average (decay 0.05), not their raw weights.
    let gap = |a: &std::collections::BTreeMap<String, Vec<f32>>,
               b: &std::collections::BTreeMap<String, Vec<f32>>| {
        a.iter()
            .flat_map(|(name, x)| x.iter().zip(&b[name]).map(|(p, q)| (p - q).abs()))
            .fold(0f32, f32::max)
    };
    let average = file(plain, "checkpoint/ema-0.05/frame_dit.safetensors");
    let raw = file(plain, "checkpoint/frame_dit.safetensors");
    let started = file(still, "checkpoint/frame_dit.safetensors");
    assert!(gap(&raw, &average) > 1e-4, "{}", gap(&raw, &average));
    assert!(
        gap(&started, &average) < 1e-6,
        "{}",
        gap(&started, &average)
    );
    // A finished joint stage 2 resumed at the refinement's first step, with no optimiser
    // state, refines exactly as the run straight through did.
    let state = plain.path().join("checkpoint/state.json");
    std::fs::write(&state, r#"{"stage":2,"step":2}"#).unwrap();
    let opts = TrainOptions {
        frame_refine_steps: 2,
        lr: [2e-3, 1e-3, 3e-2],
        resume: true,
        ..options(plain.path(), steps)
    };
    let mut resumed = Trainer::new(opts, &Device::Cpu).unwrap();
    resumed.run().unwrap();
    assert_eq!(resumed.reports.len(), 1);
    assert_eq!(resumed.reports[0].steps, 2);
    assert_eq!(resumed.reports[0].objective, "frame_refinement");
    for name in [
        "checkpoint/frame_dit.safetensors",
        "checkpoint/ema-0.05/frame_dit.safetensors",
        "frame_dit.safetensors",
        "trajectory_dit.safetensors",
    ] {
        assert_eq!(file(plain, name), file(refined, name), "{name}");
    }
}
