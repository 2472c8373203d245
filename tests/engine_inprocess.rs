//! The engine in this process, on a tiny random model: batching, a full queue, timeouts,
//! clients that leave, and draining on close. The queue side and the worker are built apart,
//! so a test fills the queue before any work runs and nothing depends on timing races.

use std::time::{Duration, Instant};

use candle_core::Device;
use image::RgbImage;

use unidwm::domain::{DrivingCommand, EgoInput, EgoStatus};
use unidwm::models::world_model::{preset_static_encoder, WorldModel, WorldModelConfig};
use unidwm::pipeline::Pipeline;
use unidwm::request::{History, PlanRequest, PredictRequest, ReconstructRequest, Sampling};
use unidwm::server::engine::{Engine, EngineSettings, ModelInfo, Submit, Worker};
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
        max_queued_work: 1 << 20,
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

fn predict(pipeline: &Pipeline, n: usize, k: u8, horizon: usize, steps: usize) -> PredictRequest {
    PredictRequest::new(
        history(pipeline, n, k, DrivingCommand::Left),
        horizon,
        Sampling::new(Some(steps), u64::from(k)).unwrap(),
    )
    .unwrap()
}

/// Plans, predicts and reconstructs of different lengths, commands, seeds, horizons and step
/// counts share every stage (encoders, trajectory and frame DiT steps, decoders), and each
/// answer is bit for bit the one the request gets alone.
#[tokio::test]
async fn mixed_requests_share_every_stage_with_serial_results() {
    let (engine, worker, reference) = engine(settings(32, 0, Duration::from_secs(120)));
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
    let thread = start(worker);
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

/// A plan queued behind long predicts is answered after a few steps, not after them.
#[tokio::test]
async fn a_plan_behind_long_predicts_is_answered_first() {
    let (engine, worker, reference) = engine(settings(16, 0, Duration::from_secs(120)));
    let order = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let mut tasks = Vec::new();
    for k in 0..3 {
        let pending = engine.enqueue(predict(&reference, 1, k, 3, 8)).unwrap();
        let order = order.clone();
        tasks.push(tokio::spawn(async move {
            pending.wait().await.unwrap();
            order.lock().unwrap().push("predict");
        }));
    }
    let pending = engine
        .enqueue(plan(&reference, 1, 9, DrivingCommand::Left, 1))
        .unwrap();
    let plan_order = order.clone();
    tasks.push(tokio::spawn(async move {
        pending.wait().await.unwrap();
        plan_order.lock().unwrap().push("plan");
    }));
    let thread = start(worker);
    for t in tasks {
        t.await.unwrap();
    }
    assert_eq!(
        order.lock().unwrap()[0],
        "plan",
        "{:?}",
        order.lock().unwrap()
    );
    engine.close();
    thread.join().unwrap();
}

/// A predict whose client leaves stops at its next step: a plan sent after it is answered
/// while the predict (thousands of steps) would still be running, and it counts as dropped.
#[tokio::test]
async fn a_running_predict_whose_client_left_stops_at_the_next_step() {
    let (engine, worker, reference) = engine(settings(16, 0, Duration::from_secs(120)));
    let long = engine.enqueue(predict(&reference, 1, 1, 16, 200)).unwrap();
    let thread = start(worker);
    let deadline = Instant::now() + Duration::from_secs(30);
    while engine.stats().requests == 0 {
        assert!(Instant::now() < deadline, "the predict never started");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    drop(long);
    engine
        .submit(plan(&reference, 1, 2, DrivingCommand::Left, 0))
        .await
        .unwrap();
    let stats = engine.stats();
    assert_eq!((stats.requests, stats.dropped), (2, 1), "{stats:?}");
    assert_eq!(engine.queued_work(), 0);
    engine.close();
    thread.join().unwrap();
}

/// Admission counts work, not requests: a predict too large for the budget is refused with
/// 429 and what it costs, two small predicts fill it so a plan waits, and answers give their
/// cost back.
#[tokio::test]
async fn admission_is_by_cost() {
    let reference = tiny();
    let info = ModelInfo::of(&reference, "tiny", "test");
    let (a, b) = (
        predict(&reference, 1, 2, 2, 20),
        predict(&reference, 1, 3, 2, 20),
    );
    let mut s = settings(16, 0, Duration::from_secs(60));
    s.max_queued_work = a.cost(&info) + b.cost(&info);
    let (engine, worker) = Engine::new(info, s);
    let big = engine
        .enqueue(predict(&reference, 1, 1, 16, 200))
        .err()
        .expect("a predict of 16 x 200 steps does not fit");
    assert_eq!(big.http_status().as_u16(), 429);
    assert!(big.message.contains("whole budget"), "{}", big.message);
    let a = engine.enqueue(a).unwrap();
    let b = engine.enqueue(b).unwrap();
    let refused = engine
        .enqueue(plan(&reference, 1, 4, DrivingCommand::Left, 0))
        .err()
        .expect("the budget is full");
    assert_eq!(refused.kind, ErrorKind::QueueFull);
    assert!(
        refused.message.contains("retry later"),
        "{}",
        refused.message
    );
    let thread = start(worker);
    a.wait().await.unwrap();
    b.wait().await.unwrap();
    assert_eq!(engine.queued_work(), 0);
    engine
        .submit(plan(&reference, 1, 4, DrivingCommand::Left, 0))
        .await
        .unwrap();
    engine.close();
    thread.join().unwrap();
}
