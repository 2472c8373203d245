//! What the engine tests share: a tiny random model, engine settings, requests whose content
//! depends on a key, and the check that batched answers equal serial ones.

#![allow(dead_code)] // each test binary uses a part

use std::time::Duration;

use candle_core::Device;
use image::RgbImage;

use unidwm::domain::{DrivingCommand, EgoInput, EgoStatus};
use unidwm::models::world_model::{preset_static_encoder, WorldModel, WorldModelConfig};
use unidwm::pipeline::Pipeline;
use unidwm::precision::Compute;
use unidwm::request::{History, PlanRequest, PredictRequest, ReconstructRequest, Sampling};
use unidwm::server::engine::{Engine, EngineSettings, ModelInfo, Worker};

const SEED: u64 = 21;

pub fn tiny() -> Pipeline {
    tiny_at(Compute::F32)
}

/// The tiny model with its layers built to run at `compute`.
pub fn tiny_at(compute: Compute) -> Pipeline {
    let arch = preset_static_encoder("tiny").unwrap();
    let camera = Some(unidwm::sim::FRONT_CAMERA);
    let cfg = WorldModelConfig::preset("tiny", &arch, "static_encoder", camera).unwrap();
    Pipeline::new(
        WorldModel::random(cfg, &arch, None, SEED, &Device::Cpu, compute)
            .unwrap()
            .model,
    )
}

pub fn settings(queue_size: usize, batch_window_ms: u64, timeout: Duration) -> EngineSettings {
    EngineSettings {
        max_image_pixels: unidwm::request::DEFAULT_MAX_IMAGE_PIXELS,
        max_answer_pixels: unidwm::request::DEFAULT_MAX_ANSWER_PIXELS,
        max_batch_items: 16,
        max_batch: 8,
        batch_window: Duration::from_millis(batch_window_ms),
        queue_size,
        max_queued_work: 1 << 20,
        timeout,
    }
}

/// An engine over a tiny model and its (not yet running) worker, with a reference pipeline
/// of the same weights for serial answers.
pub fn engine(settings: EngineSettings) -> (Engine, Worker, Pipeline) {
    engine_at(settings, Compute::F32)
}

/// [`engine`] over the tiny model at `compute`.
pub fn engine_at(settings: EngineSettings, compute: Compute) -> (Engine, Worker, Pipeline) {
    let reference = tiny_at(compute);
    let info = ModelInfo::of(&reference, "tiny", "test");
    let (engine, worker) = Engine::new(info, settings);
    (engine, worker, reference)
}

pub fn start(worker: Worker) -> std::thread::JoinHandle<()> {
    start_at(worker, Compute::F32)
}

/// Runs the worker over the tiny model at `compute`.
pub fn start_at(worker: Worker, compute: Compute) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || worker.run(&tiny_at(compute)))
}

/// `n` frames (at the tiny preset's input size) whose content depends on `k`.
pub fn history(pipeline: &Pipeline, n: usize, k: u8, command: DrivingCommand) -> History {
    let cfg = pipeline.config();
    let (h, w) = (cfg.input.height as u32, cfg.input.width as u32);
    let frames: Vec<RgbImage> = (0..n)
        .map(|i| {
            RgbImage::from_fn(w, h, |x, y| {
                image::Rgb([
                    (x * 7) as u8 ^ k,
                    ((y * 5) as u8).wrapping_add(i as u8),
                    k.wrapping_mul(31),
                ])
            })
        })
        .collect();
    let ego = EgoInput::One(EgoStatus::from_values([f32::from(k), 0.0, 0.1, 0.0]));
    History::from_images(&frames, ego, command, &pipeline.limits()).unwrap()
}

pub fn plan(
    pipeline: &Pipeline,
    n: usize,
    k: u8,
    command: DrivingCommand,
    seed: u64,
) -> PlanRequest {
    PlanRequest {
        history: history(pipeline, n, k, command),
        sampling: Sampling::new(Some(2), seed).unwrap(),
    }
}

pub fn predict(
    pipeline: &Pipeline,
    n: usize,
    k: u8,
    horizon: usize,
    steps: usize,
) -> PredictRequest {
    PredictRequest::new(
        history(pipeline, n, k, DrivingCommand::Left),
        horizon,
        Sampling::new(Some(steps), u64::from(k)).unwrap(),
    )
    .unwrap()
}

/// Plans, predicts and reconstructs of different lengths, commands, seeds, horizons and step
/// counts share every stage (encoders, trajectory and frame DiT steps, decoders), and each
/// answer is bit for bit the one the request gets alone, with the model's layers at `compute`.
pub async fn mixed_requests_share_every_stage_with_serial_results(compute: Compute) {
    let (engine, worker, reference) = engine_at(settings(32, 0, Duration::from_secs(120)), compute);
    let plans = [
        plan(&reference, 1, 1, DrivingCommand::Left, 3),
        plan(&reference, 3, 2, DrivingCommand::Right, 4),
        plan(&reference, 3, 3, DrivingCommand::Straight, 5),
    ];
    let predicts = [
        predict(&reference, 2, 4, 3, 3),
        predict(&reference, 2, 5, 2, 5),
        predict(&reference, 1, 6, 2, 3),
    ];
    let reconstructs = [
        ReconstructRequest {
            history: history(&reference, 2, 7, DrivingCommand::Left),
        },
        ReconstructRequest {
            history: history(&reference, 1, 8, DrivingCommand::Right),
        },
    ];
    let pending_plans: Vec<_> = plans
        .iter()
        .map(|r| engine.enqueue(r.clone()).unwrap())
        .collect();
    let pending_predicts: Vec<_> = predicts
        .iter()
        .map(|r| engine.enqueue(r.clone()).unwrap())
        .collect();
    let pending_reconstructs: Vec<_> = reconstructs
        .iter()
        .map(|r| engine.enqueue(r.clone()).unwrap())
        .collect();
    let thread = start_at(worker, compute);
    for (p, r) in pending_plans.into_iter().zip(&plans) {
        assert_eq!(p.wait().await.unwrap(), reference.plan(r).unwrap());
    }
    for (p, r) in pending_predicts.into_iter().zip(&predicts) {
        assert_eq!(p.wait().await.unwrap(), reference.predict(r).unwrap());
    }
    for (p, r) in pending_reconstructs.into_iter().zip(&reconstructs) {
        assert_eq!(p.wait().await.unwrap(), reference.reconstruct(r).unwrap());
    }
    let stats = engine.stats();
    assert_eq!((stats.batches, stats.largest_batch), (1, 8), "{stats:?}");
    assert_eq!(engine.queued_work(), 0, "every answer gives its cost back");
    engine.close();
    thread.join().unwrap();
}
