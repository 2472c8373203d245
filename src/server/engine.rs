//! The engine: one worker thread owns an already-built pipeline. Validated requests wait in a
//! bounded queue; the worker takes the first, gathers more arriving within the batch window (up
//! to the max batch), runs the static encoder of compatible requests as one forward pass and
//! answers each request with its task's own reply type.
//!
//! The engine never loads a model and never ends the process: `serve` loads the model and
//! decides what a failure means. [`Engine::new`] returns the queue side and the [`Worker`]
//! apart, so tests can fill the queue before any work runs.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use candle_core::Tensor;
use tokio::sync::oneshot;

use super::error::{ApiError, ErrorKind};
use super::sessions::{PushReply, PushRequest};
use super::statistics::InferenceStatistics;
use super::telemetry::{
    BATCHES, BATCH_SIZE, DROPPED, QUEUE_DEPTH, QUEUE_SECONDS, REJECTED, STAGE_SECONDS,
};
use crate::error::panic_message;
use crate::pipeline::{Pipeline, PlanResponse, PredictResponse, ReconstructResponse};
use crate::request::{History, ModelLimits, PlanRequest, PredictRequest, ReconstructRequest};

/// The name the model is served under (OIP `/v2/models/{name}`).
pub const MODEL_NAME: &str = "unidwm";

/// How often an idle worker looks whether the engine is closing.
const IDLE_POLL: Duration = Duration::from_millis(50);

/// What the served model is.
#[derive(Clone, Debug)]
pub struct ModelInfo {
    pub name: String,
    pub preset: String,
    pub trained: bool,
    /// `embedded` or the model directory.
    pub source: String,
    pub height: usize,
    pub width: usize,
    pub history_frames: usize,
    pub poses: usize,
    pub interval_s: f32,
    /// GEMM precision: `f32` or `bf16` (see `unidwm::bf16`), and its kernel.
    pub precision: String,
    pub kernel: String,
}

impl ModelInfo {
    /// The info of a loaded pipeline; `source` is `embedded` or the model directory.
    pub fn of(pipeline: &Pipeline, preset: &str, source: &str) -> Self {
        let cfg = pipeline.config();
        Self {
            name: MODEL_NAME.to_string(),
            preset: preset.to_string(),
            trained: cfg.trained,
            source: source.to_string(),
            height: cfg.input.height,
            width: cfg.input.width,
            history_frames: cfg.history_frames,
            poses: cfg.trajectory_dit.poses,
            interval_s: cfg.trajectory.interval_s,
            precision: crate::bf16::global().precision_name().to_string(),
            kernel: crate::bf16::global().kernel_name().to_string(),
        }
    }

    /// What the request contract checks requests against, with the default pixel limit.
    pub fn limits(&self) -> ModelLimits {
        ModelLimits::new(self.history_frames)
    }
}

#[derive(Clone, Debug)]
pub struct EngineSettings {
    /// `--max-image-pixels`.
    pub max_image_pixels: u64,
    /// `--max-batch-items`: most items one request (an OIP batch) may queue.
    pub max_batch_items: usize,
    pub max_batch: usize,
    pub batch_window: Duration,
    pub queue_size: usize,
    pub timeout: Duration,
}

type Reply<T> = oneshot::Sender<Result<T, ApiError>>;

/// A queued request and where its answer goes.
pub enum Work {
    Plan(PlanRequest, Reply<PlanResponse>),
    Reconstruct(ReconstructRequest, Reply<ReconstructResponse>),
    Predict(PredictRequest, Reply<PredictResponse>),
    /// One frame of a streaming session ([`super::sessions`]).
    Push(PushRequest, Reply<PushReply>),
}

/// A request the engine runs, with the reply it answers.
pub trait Submit: Send + 'static {
    type Reply: Send + 'static;
    fn work(self, reply: Reply<Self::Reply>) -> Work;
}

impl Submit for PlanRequest {
    type Reply = PlanResponse;
    fn work(self, reply: Reply<PlanResponse>) -> Work {
        Work::Plan(self, reply)
    }
}

impl Submit for ReconstructRequest {
    type Reply = ReconstructResponse;
    fn work(self, reply: Reply<ReconstructResponse>) -> Work {
        Work::Reconstruct(self, reply)
    }
}

impl Submit for PredictRequest {
    type Reply = PredictResponse;
    fn work(self, reply: Reply<PredictResponse>) -> Work {
        Work::Predict(self, reply)
    }
}

/// Requests batch together when their keys are equal.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum BatchKey {
    Plan,
    Reconstruct,
    Predict { horizon: usize },
    Push,
}

impl BatchKey {
    fn name(self) -> &'static str {
        match self {
            BatchKey::Plan => "plan",
            BatchKey::Reconstruct => "reconstruct",
            BatchKey::Predict { .. } => "predict",
            BatchKey::Push => "session_frame",
        }
    }
}

impl Work {
    fn key(&self) -> BatchKey {
        match self {
            Work::Plan(..) => BatchKey::Plan,
            Work::Reconstruct(..) => BatchKey::Reconstruct,
            Work::Predict(r, _) => BatchKey::Predict {
                horizon: r.horizon(),
            },
            Work::Push(..) => BatchKey::Push,
        }
    }

    fn history(&self) -> &History {
        match self {
            Work::Plan(r, _) => &r.history,
            Work::Reconstruct(r, _) => &r.history,
            Work::Predict(r, _) => &r.history,
            Work::Push(r, _) => &r.frame,
        }
    }

    /// The client has gone (disconnected or timed out): nobody would read the answer.
    fn abandoned(&self) -> bool {
        match self {
            Work::Plan(_, tx) => tx.is_closed(),
            Work::Reconstruct(_, tx) => tx.is_closed(),
            Work::Predict(_, tx) => tx.is_closed(),
            Work::Push(_, tx) => tx.is_closed(),
        }
    }

    /// Runs the rest of the request after its static tokens (computed here when `None`) and
    /// answers it; true when the answer is a success. The client may have left meanwhile;
    /// nobody to answer then.
    fn run(self, pipeline: &Pipeline, tokens: Option<&Tensor>) -> bool {
        let encode = |history: &History| match tokens {
            Some(t) => pipeline.encode_tokens(history, t),
            None => pipeline.encode(history),
        };
        fn answer<T>(tx: Reply<T>, result: Result<T, ApiError>) -> bool {
            let ok = result.is_ok();
            let _ = tx.send(result);
            ok
        }
        match self {
            Work::Plan(r, tx) => answer(
                tx,
                guarded(|| pipeline.plan_encoded(&encode(&r.history)?, &r.sampling)),
            ),
            Work::Reconstruct(r, tx) => answer(
                tx,
                guarded(|| pipeline.reconstruct_encoded(&encode(&r.history)?)),
            ),
            Work::Predict(r, tx) => answer(
                tx,
                guarded(|| pipeline.predict_encoded(&encode(&r.history)?, &r)),
            ),
            Work::Push(r, tx) => answer(tx, guarded(|| r.run(pipeline, tokens))),
        }
    }
}

/// Runs model code, turning its errors and panics into API errors. A panic answers 500 with a
/// generic message (the detail goes to the log) and leaves the engine running.
fn guarded<T>(f: impl FnOnce() -> crate::Result<T>) -> Result<T, ApiError> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(result) => result.map_err(ApiError::from_library),
        Err(panic) => {
            tracing::error!("the model panicked: {}", panic_message(panic.as_ref()));
            Err(ApiError::internal("the model failed on this request"))
        }
    }
}

struct Job {
    work: Work,
    enqueued: Instant,
}

/// Counts of what the worker did, for tests and the statistics endpoints.
#[derive(Default)]
struct Counters {
    batches: AtomicU64,
    requests: AtomicU64,
    dropped: AtomicU64,
    largest_batch: AtomicU64,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EngineStats {
    /// Batches run (one per group of compatible requests).
    pub batches: u64,
    /// Requests run.
    pub requests: u64,
    /// Requests whose client had left before they ran.
    pub dropped: u64,
    pub largest_batch: u64,
}

/// Shared between the queue side and the worker.
struct Shared {
    counters: Counters,
    /// What the statistics endpoints report (Triton's statistics extension).
    statistics: Mutex<InferenceStatistics>,
    closing: AtomicBool,
    /// False once the worker has stopped, whether drained or dead.
    running: AtomicBool,
}

impl Shared {
    /// The statistics, even if a panic elsewhere poisoned the lock (they stay consistent: each
    /// update is a few additions).
    fn statistics_lock(&self) -> std::sync::MutexGuard<'_, InferenceStatistics> {
        self.statistics
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

/// The request side of the engine; cheap to clone.
#[derive(Clone)]
pub struct Engine {
    queue: SyncSender<Job>,
    timeout: Duration,
    max_image_pixels: u64,
    max_batch_items: usize,
    settings: Arc<EngineSettings>,
    info: Arc<ModelInfo>,
    shared: Arc<Shared>,
}

/// The work side: run it on a thread of its own with [`Worker::run`].
pub struct Worker {
    jobs: Receiver<Job>,
    settings: EngineSettings,
    shared: Arc<Shared>,
}

/// An accepted request, answered by awaiting [`Pending::wait`]. Dropping it drops the work
/// if the engine has not started it.
pub struct Pending<T> {
    reply: oneshot::Receiver<Result<T, ApiError>>,
    timeout: Duration,
}

impl<T> Pending<T> {
    pub async fn wait(self) -> Result<T, ApiError> {
        match tokio::time::timeout(self.timeout, self.reply).await {
            Ok(Ok(result)) => result,
            Ok(Err(_)) => Err(ApiError::new(
                ErrorKind::Unavailable,
                None,
                "the engine stopped before answering",
            )),
            Err(_) => Err(ApiError::new(
                ErrorKind::Timeout,
                None,
                format!(
                    "the request took longer than the {:.1} s timeout",
                    self.timeout.as_secs_f64()
                ),
            )),
        }
    }
}

impl Engine {
    /// The queue and the worker that drains it, not yet running.
    pub fn new(info: ModelInfo, settings: EngineSettings) -> (Engine, Worker) {
        let (queue, jobs) = sync_channel(settings.queue_size);
        let shared = Arc::new(Shared {
            counters: Counters::default(),
            statistics: Mutex::default(),
            closing: AtomicBool::new(false),
            running: AtomicBool::new(true),
        });
        let engine = Engine {
            queue,
            timeout: settings.timeout,
            max_image_pixels: settings.max_image_pixels,
            max_batch_items: settings.max_batch_items,
            settings: Arc::new(settings.clone()),
            info: Arc::new(info),
            shared: shared.clone(),
        };
        let worker = Worker {
            jobs,
            settings,
            shared,
        };
        (engine, worker)
    }

    /// The engine with its worker running on the `unidwm-engine` thread, which owns the pipeline.
    pub fn start(
        pipeline: Pipeline,
        info: ModelInfo,
        settings: EngineSettings,
    ) -> std::io::Result<(Engine, std::thread::JoinHandle<()>)> {
        let (engine, worker) = Engine::new(info, settings);
        let thread = std::thread::Builder::new()
            .name("unidwm-engine".into())
            .spawn(move || worker.run(&pipeline))?;
        Ok((engine, thread))
    }

    pub fn info(&self) -> &ModelInfo {
        &self.info
    }

    /// Most items one request may queue (OIP's `B`).
    pub fn max_batch_items(&self) -> usize {
        self.max_batch_items
    }

    /// What every request to this engine is validated against.
    pub fn limits(&self) -> ModelLimits {
        ModelLimits {
            max_image_pixels: self.max_image_pixels,
            ..self.info.limits()
        }
    }

    pub fn stats(&self) -> EngineStats {
        let c = &self.shared.counters;
        EngineStats {
            batches: c.batches.load(Ordering::SeqCst),
            requests: c.requests.load(Ordering::SeqCst),
            dropped: c.dropped.load(Ordering::SeqCst),
            largest_batch: c.largest_batch.load(Ordering::SeqCst),
        }
    }

    pub fn settings(&self) -> &EngineSettings {
        &self.settings
    }

    /// Per-request statistics since the engine started.
    pub fn statistics(&self) -> InferenceStatistics {
        self.shared.statistics_lock().clone()
    }

    /// True while the worker runs (it stops once closed and drained, or if it died).
    pub fn is_running(&self) -> bool {
        self.shared.running.load(Ordering::SeqCst)
    }

    /// Refuses new requests; the worker answers those already queued, then stops.
    pub fn close(&self) {
        self.shared.closing.store(true, Ordering::SeqCst);
    }

    /// Queues a request; a full queue answers at once.
    pub fn enqueue<R: Submit>(&self, request: R) -> Result<Pending<R::Reply>, ApiError> {
        if self.shared.closing.load(Ordering::SeqCst) || !self.is_running() {
            return Err(ApiError::new(
                ErrorKind::Unavailable,
                None,
                "the engine has stopped",
            ));
        }
        let (reply, rx) = oneshot::channel();
        let job = Job {
            work: request.work(reply),
            enqueued: Instant::now(),
        };
        match self.queue.try_send(job) {
            Ok(()) => {
                metrics::gauge!(QUEUE_DEPTH).increment(1.0);
                Ok(Pending {
                    reply: rx,
                    timeout: self.timeout,
                })
            }
            Err(TrySendError::Full(_)) => {
                metrics::counter!(REJECTED).increment(1);
                Err(ApiError::new(
                    ErrorKind::QueueFull,
                    None,
                    "the request queue is full; retry later",
                ))
            }
            Err(TrySendError::Disconnected(_)) => Err(ApiError::new(
                ErrorKind::Unavailable,
                None,
                "the engine has stopped",
            )),
        }
    }

    /// Queues a request and waits for its answer.
    pub async fn submit<R: Submit>(&self, request: R) -> Result<R::Reply, ApiError> {
        self.enqueue(request)?.wait().await
    }
}

/// Marks the engine stopped when the worker returns or unwinds.
struct RunningGuard(Arc<Shared>);

impl Drop for RunningGuard {
    fn drop(&mut self) {
        self.0.running.store(false, Ordering::SeqCst);
        if std::thread::panicking() {
            tracing::error!("the engine worker died");
        }
    }
}

impl Worker {
    /// Answers queued requests until the engine is closed and drained, or every [`Engine`]
    /// handle is gone.
    pub fn run(self, pipeline: &Pipeline) {
        let _running = RunningGuard(self.shared.clone());
        loop {
            let first = match self.jobs.recv_timeout(IDLE_POLL) {
                Ok(job) => job,
                Err(RecvTimeoutError::Timeout) => {
                    if self.shared.closing.load(Ordering::SeqCst) {
                        return;
                    }
                    continue;
                }
                Err(RecvTimeoutError::Disconnected) => return,
            };
            let batch = self.gather(first);
            metrics::gauge!(QUEUE_DEPTH).decrement(batch.len() as f64);
            // Work whose client left (disconnect, timeout) is not run.
            let (live, gone): (Vec<Job>, Vec<Job>) =
                batch.into_iter().partition(|j| !j.work.abandoned());
            if !gone.is_empty() {
                metrics::counter!(DROPPED).increment(gone.len() as u64);
                let c = &self.shared.counters;
                c.dropped.fetch_add(gone.len() as u64, Ordering::SeqCst);
                let mut stats = self.shared.statistics_lock();
                for job in &gone {
                    stats.record_dropped(job.enqueued.elapsed());
                }
            }
            // Compatible requests run as one batch, in arrival order.
            let mut rest = live;
            while let Some(key) = rest.first().map(|j| j.work.key()) {
                let (group, others): (Vec<Job>, Vec<Job>) =
                    rest.into_iter().partition(|j| j.work.key() == key);
                rest = others;
                self.run_batch(pipeline, key, group);
            }
        }
    }

    /// The first job and what arrives within the batch window, up to the max batch.
    fn gather(&self, first: Job) -> Vec<Job> {
        let mut batch = vec![first];
        let deadline = Instant::now() + self.settings.batch_window;
        while batch.len() < self.settings.max_batch {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.jobs.recv_timeout(left) {
                Ok(job) => batch.push(job),
                Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => break,
            }
        }
        batch
    }

    fn run_batch(&self, pipeline: &Pipeline, key: BatchKey, jobs: Vec<Job>) {
        let start = Instant::now();
        for job in &jobs {
            metrics::histogram!(QUEUE_SECONDS).record((start - job.enqueued).as_secs_f64());
        }
        let task = key.name();
        metrics::histogram!(BATCH_SIZE, "task" => task).record(jobs.len() as f64);
        metrics::counter!(BATCHES, "task" => task).increment(1);
        let c = &self.shared.counters;
        c.batches.fetch_add(1, Ordering::SeqCst);
        c.requests.fetch_add(jobs.len() as u64, Ordering::SeqCst);
        c.largest_batch
            .fetch_max(jobs.len() as u64, Ordering::SeqCst);
        // The static encoder over every request's frames at once. If the joint pass fails,
        // each request encodes alone, so one bad request fails alone.
        let tokens = if jobs.len() > 1 {
            let frame_sets: Vec<&[image::RgbImage]> =
                jobs.iter().map(|j| j.work.history().frames()).collect();
            guarded(|| pipeline.static_tokens_batch(&frame_sets)).ok()
        } else {
            None
        };
        let size = jobs.len();
        let mut outcomes = Vec::with_capacity(size);
        for (i, job) in jobs.into_iter().enumerate() {
            let ok = job.work.run(pipeline, tokens.as_ref().map(|t| &t[i]));
            outcomes.push((ok, start - job.enqueued, start.elapsed()));
        }
        let compute = start.elapsed();
        metrics::histogram!(STAGE_SECONDS, "stage" => "inference", "task" => task)
            .record(compute.as_secs_f64());
        let mut stats = self.shared.statistics_lock();
        for (ok, queue, compute) in outcomes {
            stats.record_request(ok, queue, compute);
        }
        stats.record_batch(size, compute);
    }
}
