//! `unidwm::eval::run` on the embedded default model: every key of the report exists and
//! every value is finite; `--pictures` writes one picture per sequence.

mod common;

use candle_core::Device;

use unidwm::embedded::load_model;
use unidwm::eval::{self, EvalOptions, TRAIN_SEEDS};
use unidwm::pipeline::Pipeline;

#[test]
fn eval_reports_every_metric() {
    let pipeline =
        Pipeline::new(load_model(None, &Device::Cpu, unidwm::precision::Compute::F32).unwrap());
    let pictures =
        std::env::temp_dir().join(format!("unidwm-eval-pictures-{}", std::process::id()));
    let opts = EvalOptions {
        pictures: Some(pictures.clone()),
        frame_steps: Some(2),
        trajectory_steps: Some(2),
        ego_mlp_train_seeds: 0..200,
        ego_mlp_steps: 50,
        horizon: 2,
        progress: true,
        ..EvalOptions::default()
    };
    let start = TRAIN_SEEDS.end;
    let report = eval::run(&pipeline, start..start + 2, &opts).unwrap();
    let json = serde_json::to_value(&report).unwrap();
    assert_eq!(json["seeds"], serde_json::json!([start, start + 2]));
    assert_eq!(json["sequences"], 2);
    for path in [
        "planning.ade",
        "planning.fde",
        "planning.baselines.constant_velocity.ade",
        "planning.baselines.constant_velocity.fde",
        "planning.baselines.ego_mlp.ade",
        "planning.baselines.ego_mlp.fde",
        "depth.abs_rel",
        "depth.delta1",
        "points.accuracy",
        "points.completeness",
        "points.overall",
        "next_frame.psnr",
        "next_frame.edge_f1",
        "next_frame.copy_last.psnr",
        "next_frame.copy_last.ssim",
        "next_frame.copy_last.edge_f1",
        "next_frame.steps.0.predicted.psnr",
        "next_frame.steps.1.predicted.edge_f1",
        "next_frame.steps.1.copy_last.ssim",
        "next_frame.reconstruction_psnr",
        "next_frame.ssim",
        "next_frame.sharpness",
        "next_frame.colorfulness",
        "next_frame.ego_pose_error_m",
        "reconstruction.psnr",
        "reconstruction.ssim",
        "reconstruction.sharpness",
        "reconstruction.colorfulness",
    ] {
        let value = path
            .split('.')
            .fold(&json, |v, k| match k.parse::<usize>() {
                Ok(i) => &v[i],
                Err(_) => &v[k],
            });
        let x = value
            .as_f64()
            .unwrap_or_else(|| panic!("{path}: {value} is not a number in {json}"));
        assert!(x.is_finite(), "{path} = {x}");
    }
    let delta1 = json["depth"]["delta1"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&delta1));
    for part in ["next_frame", "reconstruction"] {
        let q = &json[part];
        let ssim = q["ssim"].as_f64().unwrap();
        assert!((-1.0..=1.0).contains(&ssim), "{part}.ssim = {ssim}");
        for ratio in ["sharpness", "colorfulness"] {
            assert!(q[ratio].as_f64().unwrap() > 0.0, "{part}.{ratio} in {json}");
        }
    }
    assert!(json["next_frame"]["ego_pose_error_m"].as_f64().unwrap() >= 0.0);
    // Scored at the camera's size: the sim's frames, twice the model's.
    let (h, w) = (
        2 * pipeline.config().input.height as u32,
        2 * pipeline.config().input.width as u32,
    );
    assert_eq!(json["next_frame"]["resolution"], serde_json::json!([h, w]));
    let steps = json["next_frame"]["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 2);
    assert_eq!(steps[1]["seconds"], 1.0);
    assert_eq!(steps[0]["predicted"]["psnr"], json["next_frame"]["psnr"]);
    // One picture per sequence: four panels at the camera's size, enlarged, with gaps.
    let scale = eval::pictures::SCALE;
    for seed in start..start + 2 {
        let path = pictures.join(format!("seed-{seed}.png"));
        let img = image::open(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let gaps = 3 * eval::pictures::GAP;
        assert_eq!(
            (img.width(), img.height()),
            (4 * w * scale + gaps, h * scale)
        );
    }
    std::fs::remove_dir_all(&pictures).unwrap();
    // The PDM score and its sub-scores of the model, the baselines and the reference.
    for planner in [
        "planning",
        "planning.baselines.constant_velocity",
        "planning.baselines.ego_mlp",
        "planning.reference",
    ] {
        let p = planner.split('.').fold(&json, |v, k| &v[k]);
        for key in ["pdms", "nc", "dac", "ep", "ttc", "c", "ade", "fde"] {
            let x = p[key]
                .as_f64()
                .unwrap_or_else(|| panic!("{planner}.{key}: {} in {json}", p[key]));
            assert!(
                x.is_finite() && (key.ends_with("de") || (0.0..=1.0).contains(&x)),
                "{planner}.{key} = {x}"
            );
        }
    }
    // The reference is the ground-truth drive.
    assert_eq!(json["planning"]["reference"]["ade"], 0.0);
}

#[test]
fn eval_refuses_training_seeds() {
    let pipeline =
        Pipeline::new(load_model(None, &Device::Cpu, unidwm::precision::Compute::F32).unwrap());
    let e = eval::run(&pipeline, 10..12, &EvalOptions::default()).unwrap_err();
    assert!(e.to_string().contains("training seeds"), "{e}");
    // The Ego-MLP trains on training seeds only, so it never sees the held-out ones.
    let opts = EvalOptions {
        ego_mlp_train_seeds: TRAIN_SEEDS.end - 5..TRAIN_SEEDS.end + 5,
        ..EvalOptions::default()
    };
    let e = eval::run(&pipeline, 2_000_000..2_000_002, &opts).unwrap_err();
    assert!(e.to_string().contains("Ego-MLP's training seeds"), "{e}");
}

#[test]
fn eval_cli_rejects_bad_seed_ranges() {
    for (seeds, expected) in [
        ("5", "expected A..B"),
        ("9..3", "range is empty"),
        ("x..3", "not a non-negative integer"),
        ("10..20", "overlap the training seeds"),
    ] {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_unidwm"))
            .args(["eval", "--seeds", seeds])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{seeds}: succeeded");
        assert!(stderr.contains(expected), "{seeds}: {stderr}");
        assert!(out.stdout.is_empty(), "{seeds}: printed to stdout");
    }
}

#[test]
fn eval_autoencoder_scores_reconstruction_as_eval_does() {
    let pipeline =
        Pipeline::new(load_model(None, &Device::Cpu, unidwm::precision::Compute::F32).unwrap());
    let opts = EvalOptions {
        frame_steps: Some(1),
        trajectory_steps: Some(1),
        ego_mlp_train_seeds: 0..50,
        ego_mlp_steps: 5,
        progress: false,
        ..EvalOptions::default()
    };
    let seeds = TRAIN_SEEDS.end..TRAIN_SEEDS.end + 2;
    let full = eval::run(&pipeline, seeds.clone(), &opts).unwrap();
    let cfg = pipeline.config();
    let size = (cfg.input.height, cfg.input.width);
    let encoder = &pipeline.model().static_encoder;
    let alone = eval::run_autoencoder(encoder, size, seeds.clone(), false).unwrap();
    assert_eq!(alone.reconstruction, full.reconstruction);
    assert_eq!(
        (alone.seeds, alone.sequences),
        ([seeds.start, seeds.end], 2)
    );
    let e = eval::run_autoencoder(encoder, size, 10..12, false).unwrap_err();
    assert!(e.to_string().contains("training seeds"), "{e}");
}

#[test]
fn eval_autoencoder_cli_prints_the_latent_grid() {
    let encoder = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/weights/default/static_encoder"
    );
    let seeds = format!("{}..{}", TRAIN_SEEDS.end, TRAIN_SEEDS.end + 1);
    let run = common::unidwm(&["eval-autoencoder", "--encoder", encoder, "--seeds", &seeds]);
    assert_eq!(run.code, Some(0), "{}", run.stderr);
    let json: serde_json::Value = serde_json::from_str(&run.stdout).unwrap();
    assert_eq!(json["sequences"], 1);
    assert!(
        // The shipped f8 autoencoder: 28.4 dB on this sequence (the f16 one it replaced: 18.9).
        json["reconstruction"]["psnr"].as_f64().unwrap() > 24.0,
        "{json}"
    );
    assert_eq!(
        json["latent"],
        serde_json::json!({"channels": 32, "grid": [8, 14], "tokens_per_frame": 112})
    );
}
