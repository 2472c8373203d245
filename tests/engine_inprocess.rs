//! The engine in this process, on a tiny random model: batching, a full queue, timeouts,
//! clients that leave, and draining on close. The queue side and the worker are built apart,
//! so a test fills the queue before any work runs and nothing depends on timing races.

use std::time::{Duration, Instant};

use unidwm::domain::DrivingCommand;
use unidwm::precision::{Compute, Precision};
use unidwm::request::{PredictRequest, Sampling};
use unidwm::server::engine::{Engine, ModelInfo, Submit};
use unidwm::server::error::{ApiError, ErrorKind};

mod engine_support;
use engine_support::{engine, history, plan, predict, settings, start, tiny};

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
    assert_eq!(ApiError::from(refused.clone()).http_status().as_u16(), 429);
    // Nobody runs the queue: the accepted request times out.
    let start = Instant::now();
    let late = first.wait().await.unwrap_err();
    assert_eq!(late.kind, ErrorKind::Timeout);
    assert_eq!(ApiError::from(late.clone()).http_status().as_u16(), 504);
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

#[tokio::test]
async fn mixed_requests_share_every_stage_with_serial_results() {
    engine_support::mixed_requests_share_every_stage_with_serial_results(Compute::F32).await;
}

/// The same under bf16 GEMMs (the default where the CPU has AMX or AVX512-BF16): batched
/// answers are still bit for bit the serial ones. The precision is the model's own, so this
/// runs beside the f32 tests in one process.
#[tokio::test]
async fn mixed_requests_share_every_stage_with_serial_results_under_bf16() {
    match Precision::Bf16.resolve() {
        Ok(compute) => {
            engine_support::mixed_requests_share_every_stage_with_serial_results(compute).await
        }
        Err(why) => eprintln!("skipped: this CPU has no bf16 GEMM ({why})"),
    }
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
    assert_eq!(ApiError::from(big.clone()).http_status().as_u16(), 429);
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

/// If the engine thread dies, the engine says so (readiness and liveness read it) and refuses
/// work with 503 instead of queueing it for nobody.
#[tokio::test]
async fn a_dead_worker_stops_the_engine() {
    let (engine, worker, reference) = engine(settings(8, 0, Duration::from_secs(60)));
    assert!(engine.is_running());
    let died = std::thread::spawn(move || {
        let _owned = worker;
        panic!("the engine thread dies");
    })
    .join();
    assert!(died.is_err());
    assert!(!engine.is_running());
    let refused = engine
        .enqueue(plan(&reference, 1, 1, DrivingCommand::Left, 0))
        .err()
        .expect("a dead engine takes nothing");
    assert_eq!(refused.kind, ErrorKind::Unavailable);
    assert_eq!(ApiError::from(refused.clone()).http_status().as_u16(), 503);
}
