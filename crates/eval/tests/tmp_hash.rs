// THROWAWAY bit-identity check (remove before commit).
use candle_core::Device;
use unidwm_eval::baselines::{EgoMlp, EgoMlpOptions};

#[test]
fn tmp_hash_ego_mlp() {
    let samples = unidwm_eval::ego_samples(0..600).unwrap();
    let mut out = String::new();
    for (seed, opts) in [
        (0u64, EgoMlpOptions { steps: 250, ..EgoMlpOptions::default() }),
        (3u64, EgoMlpOptions { steps: 130, batch: 64, hidden: 32, lr: 3e-3, weight_decay: 1e-2 }),
    ] {
        let mlp = EgoMlp::train_with(&samples, seed, &opts).unwrap();
        let inputs: Vec<_> = samples[..50].iter().map(|s| (s.ego, s.command)).collect();
        let pred = mlp.predict_batch(&inputs).unwrap();
        out += &format!("mlp {seed}: curve {:?}\npred {:?}\n", mlp.loss_curve, pred);
    }
    std::fs::write(std::env::var("TMP_HASH_OUT_MLP").unwrap_or("/tmp/eval_mlp.txt".into()), out).unwrap();
}

#[test]
fn tmp_hash_eval_run() {
    let compute = unidwm_models::vars::Vars::f32(candle_nn::VarBuilder::zeros(
        candle_core::DType::F32,
        &Device::Cpu,
    ))
    .compute();
    let model = unidwm_models::world_model::WorldModel::load(
        std::path::Path::new("/work/main/weights/default"),
        &Device::Cpu,
        compute,
    )
    .unwrap();
    let pipeline = unidwm_runtime::pipeline::Pipeline::new(model);
    let pictures = std::env::temp_dir().join(format!("tmp-hash-pics-{}", std::process::id()));
    let opts = unidwm_eval::EvalOptions {
        pictures: Some(pictures.clone()),
        frame_steps: Some(2),
        trajectory_steps: Some(2),
        ego_mlp_train_seeds: 0..200,
        ego_mlp_steps: 50,
        progress: true,
        allow_train_seeds: false,
        ..unidwm_eval::EvalOptions::default()
    };
    let start = unidwm_eval::VALIDATION_SEEDS.start;
    let report = unidwm_eval::run(&pipeline, start..start + 2, &opts).unwrap();
    let mut out = format!("{report:?}\n");
    for seed in start..start + 2 {
        let bytes = std::fs::read(pictures.join(format!("seed-{seed}.png"))).unwrap();
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in &bytes { h ^= u64::from(*b); h = h.wrapping_mul(0x0100_0000_01b3); }
        out += &format!("picture {seed}: {h:016x}\n");
    }
    std::fs::remove_dir_all(&pictures).unwrap();
    std::fs::write(std::env::var("TMP_HASH_OUT_EVAL").unwrap_or("/tmp/eval_run.txt".into()), out).unwrap();
}
