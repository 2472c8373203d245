//! The engine in this process, on a tiny random model: batching, a full queue, timeouts,
//! clients that leave, and draining on close. The queue side and the worker are built apart,
//! so a test fills the queue before any work runs and nothing depends on timing races.

use std::time::{Duration, Instant};

use candle_core::Device;
use image::RgbImage;

use unidwm::domain::{DrivingCommand, EgoInput, EgoStatus};
use unidwm::models::world_model::{preset_static_encoder, WorldModel, WorldModelConfig};
use unidwm::pipeline::Pipeline;
use unidwm::request::{History, PlanRequest, PredictRequest, Sampling};
use unidwm::server::engine::{Engine, EngineSettings, ModelInfo, Worker};
use unidwm::server::error::ErrorKind;

const SEED: u64 = 21;

fn tiny() -> Pipeline {
    let arch = preset_static_encoder("tiny").unwrap();
    let cfg = WorldModelConfig::preset("tiny", &arch, "static_encoder").unwrap();
    Pipeline::new(
        WorldModel::random(cfg, &arch, None, SEED, &Device::Cpu)
            .unwrap()
            .model,
    )
}

fn settings(queue_size: usize, batch_window_ms: u64, timeout: Duration) -> EngineSettings {
    EngineSettings {
        max_image_pixels: unidwm::request::DEFAULT_MAX_IMAGE_PIXELS,
        max_batch_items: 16,
        max_batch: 8,
        batch_window: Duration::from_millis(batch_window_ms),
        queue_size,
        timeout,
    }
}

/// An engine over a tiny model and its (not yet running) worker, with a reference pipeline
/// of the same weights for serial answers.
fn engine(settings: EngineSettings) -> (Engine, Worker, Pipeline) {
    let reference = tiny();
    let info = ModelInfo::of(&reference, "tiny", "test");
    let (engine, worker) = Engine::new(info, settings);
    (engine, worker, reference)
}

fn start(worker: Worker) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || worker.run(&tiny()))
}

/// `n` frames (at the tiny preset's input size) whose content depends on `k`.
fn history(pipeline: &Pipeline, n: usize, k: u8, command: DrivingCommand) -> History {
    let cfg = pipeline.config();
    let (h, w) = (cfg.input.height as u32, cfg.input.width as u32);
    let frames = (0..n)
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
    History::new(frames, ego, command, &pipeline.limits()).unwrap()
}

fn plan(pipeline: &Pipeline, n: usize, k: u8, command: DrivingCommand, seed: u64) -> PlanRequest {
    PlanRequest {
        history: history(pipeline, n, k, command),
        sampling: Sampling::new(Some(2), seed).unwrap(),
    }
}

#[tokio::test]
async fn queued_requests_run_as_one_batch_with_serial_results() {
    let (engine, worker, reference) = engine(settings(16, 300, Duration::from_secs(60)));
    let requests = [
        plan(&reference, 1, 1, DrivingCommand::Left, 3),
        plan(&reference, 4, 2, DrivingCommand::Right, 4),
        plan(&reference, 2, 3, DrivingCommand::Straight, 5),
    ];
    let serial: Vec<_> = requests
        .iter()
        .map(|r| reference.plan(r).unwrap())
        .collect();
    let pending: Vec<_> = requests
        .iter()
        .map(|r| engine.enqueue(r.clone()).unwrap())
        .collect();
    let thread = start(worker);
    for (p, expected) in pending.into_iter().zip(&serial) {
        let got = p.wait().await.unwrap();
        // The static encoder ran over all 7 frames at once; the answers are unchanged.
        assert_eq!(&got, expected);
    }
    let stats = engine.stats();
    assert_eq!((stats.batches, stats.requests), (1, 3), "{stats:?}");
    assert_eq!(stats.largest_batch, 3);
    // Another task does not join a plan batch, and answers its own type.
    let predict = PredictRequest::new(
        history(&reference, 2, 9, DrivingCommand::Left),
        2,
        Sampling::new(Some(2), 1).unwrap(),
    )
    .unwrap();
    let expected = reference.predict(&predict).unwrap();
    assert_eq!(engine.submit(predict).await.unwrap(), expected);
    engine.close();
    thread.join().unwrap();
}

#[tokio::test]
async fn a_full_queue_answers_429_and_a_late_answer_504() {
    let (engine, _worker, reference) = engine(settings(1, 0, Duration::from_millis(50)));
    let first = engine
        .enqueue(plan(&reference, 1, 1, DrivingCommand::Left, 0))
        .unwrap();
    let refused = engine
        .enqueue(plan(&reference, 1, 2, DrivingCommand::Left, 0))
        .err()
        .expect("the queue holds one request");
    assert_eq!(refused.kind, ErrorKind::QueueFull);
    assert_eq!(refused.http_status().as_u16(), 429);
    // Nobody runs the queue: the accepted request times out.
    let start = Instant::now();
    let late = first.wait().await.unwrap_err();
    assert_eq!(late.kind, ErrorKind::Timeout);
    assert_eq!(late.http_status().as_u16(), 504);
    assert!(start.elapsed() >= Duration::from_millis(50));
}

#[tokio::test]
async fn work_of_a_client_that_left_is_not_run() {
    let (engine, worker, reference) = engine(settings(8, 0, Duration::from_secs(60)));
    let gone = engine
        .enqueue(plan(&reference, 1, 1, DrivingCommand::Left, 0))
        .unwrap();
    drop(gone);
    let kept = engine
        .enqueue(plan(&reference, 1, 2, DrivingCommand::Left, 0))
        .unwrap();
    let thread = start(worker);
    kept.wait().await.unwrap();
    let stats = engine.stats();
    assert_eq!((stats.requests, stats.dropped), (1, 1), "{stats:?}");
    engine.close();
    thread.join().unwrap();
}

#[tokio::test]
async fn close_answers_what_is_queued_refuses_the_rest_and_stops_the_worker() {
    let (engine, worker, reference) = engine(settings(8, 0, Duration::from_secs(60)));
    let queued: Vec<_> = (0..2)
        .map(|k| {
            engine
                .enqueue(plan(&reference, 2, k, DrivingCommand::Straight, 0))
                .unwrap()
        })
        .collect();
    engine.close();
    let refused = engine
        .enqueue(plan(&reference, 1, 9, DrivingCommand::Left, 0))
        .err()
        .expect("a closed engine takes nothing new");
    assert_eq!(refused.kind, ErrorKind::Unavailable);
    assert!(engine.is_running());
    let thread = start(worker);
    for p in queued {
        p.wait().await.unwrap();
    }
    thread.join().unwrap();
    assert!(!engine.is_running(), "the worker stops once drained");
    assert_eq!(engine.stats().requests, 2);
}
