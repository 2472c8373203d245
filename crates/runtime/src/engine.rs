//! The engine: one worker thread owns an already-built pipeline. Validated requests are
//! admitted by their cost (about how many DiT-sized forward passes they need) against a work
//! budget, then wait in a bounded queue. The worker runs the requests in flight one stage at a
//! time, batching the same stage of different requests ([`crate::scheduler`]), and answers each
//! request with its task's own reply type.
//!
//! The engine never loads a model and never ends the process: `serve` loads the model and
//! decides what a failure means. [`Engine::new`] returns the queue side and the [`Worker`]
//! apart, so tests can fill the queue before any work runs.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use crate::error::{ErrorKind, RuntimeError};
pub use crate::info::{ModelInfo, MODEL_NAME};
use crate::metrics::{
    BATCHES, BATCH_SIZE, DROPPED, QUEUED_WORK, QUEUE_DEPTH, QUEUE_SECONDS, REJECTED, STAGE_SECONDS,
    STEP_SECONDS, STEP_SIZE,
};
use crate::pipeline::Pipeline;
use crate::request::ModelLimits;
use crate::scheduler::{InFlight, StepReport};
use crate::statistics::InferenceStatistics;
pub use crate::work::Submit;
use crate::work::{Admission, Job};

/// How often an idle worker looks whether the engine is closing.
const IDLE_POLL: Duration = Duration::from_millis(50);

#[derive(Clone, Debug)]
pub struct EngineSettings {
    /// `--max-image-pixels`.
    pub max_image_pixels: u64,
    /// `--max-answer-pixels`.
    pub max_answer_pixels: u64,
    /// `--max-batch-items`: most items one request (an OIP batch) may queue.
    pub max_batch_items: usize,
    pub max_batch: usize,
    pub batch_window: Duration,
    pub queue_size: usize,
    /// `--max-queued-work`: the most work, in [`Submit::cost`] units, admitted and not yet
    /// answered; a request over it answers 429.
    pub max_queued_work: u64,
    pub timeout: Duration,
}

/// Why the engine dropped a request that had waited `waited` since it was queued: its
/// handler's clock starts after the job is stamped, so a request past the timeout was answered
/// 504; one dropped earlier lost its client (a disconnect, or a client deadline shorter than
/// ours).
fn drop_reason(waited: Duration, timeout: Duration) -> &'static str {
    if waited >= timeout {
        "timeout"
    } else {
        "client_left"
    }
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
    /// Cost of the requests admitted and not yet answered (each [`Admission`] gives its own
    /// back).
    queued_work: Arc<AtomicU64>,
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
    max_answer_pixels: u64,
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
    /// Marks the engine stopped when the worker goes, however it goes: drained, unwound by a
    /// panic, or dropped with its thread before it ran.
    _running: RunningGuard,
}

/// An accepted request, answered by awaiting [`Pending::wait`]. Dropping it drops the work
/// if the engine has not started it.
pub struct Pending<T> {
    reply: oneshot::Receiver<Result<T, RuntimeError>>,
    timeout: Duration,
}

impl<T> Pending<T> {
    pub async fn wait(self) -> Result<T, RuntimeError> {
        match tokio::time::timeout(self.timeout, self.reply).await {
            Ok(Ok(result)) => result,
            Ok(Err(_)) => Err(RuntimeError::new(
                ErrorKind::Unavailable,
                None,
                "the engine stopped before answering",
            )),
            Err(_) => Err(RuntimeError::new(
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
            queued_work: Arc::new(AtomicU64::new(0)),
        });
        let engine = Engine {
            queue,
            timeout: settings.timeout,
            max_image_pixels: settings.max_image_pixels,
            max_answer_pixels: settings.max_answer_pixels,
            max_batch_items: settings.max_batch_items,
            settings: Arc::new(settings.clone()),
            info: Arc::new(info),
            shared: shared.clone(),
        };
        let worker = Worker {
            jobs,
            settings,
            _running: RunningGuard(shared.clone()),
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
            max_answer_pixels: self.max_answer_pixels,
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
    pub fn enqueue<R: Submit>(&self, request: R) -> Result<Pending<R::Reply>, RuntimeError> {
        if self.shared.closing.load(Ordering::SeqCst) || !self.is_running() {
            return Err(RuntimeError::new(
                ErrorKind::Unavailable,
                None,
                "the engine has stopped",
            ));
        }
        let admission = self.admit(request.cost(&self.info))?;
        let (reply, rx) = oneshot::channel();
        let job = Job {
            work: request.work(reply),
            enqueued: Instant::now(),
            admission,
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
                Err(RuntimeError::new(
                    ErrorKind::QueueFull,
                    None,
                    "the request queue is full; retry later",
                ))
            }
            Err(TrySendError::Disconnected(_)) => Err(RuntimeError::new(
                ErrorKind::Unavailable,
                None,
                "the engine has stopped",
            )),
        }
    }

    /// Takes `cost` from the work budget, or refuses the request when it would not fit.
    fn admit(&self, cost: u64) -> Result<Admission, RuntimeError> {
        let budget = self.settings.max_queued_work;
        let taken =
            self.shared
                .queued_work
                .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |queued| {
                    (queued + cost <= budget).then_some(queued + cost)
                });
        match taken {
            Ok(_) => Ok(Admission {
                cost,
                queued_work: self.shared.queued_work.clone(),
            }),
            Err(queued) => {
                metrics::counter!(REJECTED).increment(1);
                let message = if cost > budget {
                    format!(
                        "the request needs {cost} work units, more than the engine's whole \
                         budget of {budget} (--max-queued-work); ask for fewer frames or steps"
                    )
                } else {
                    format!(
                        "the engine is busy ({queued} of {budget} work units queued, this \
                         request needs {cost}); retry later"
                    )
                };
                Err(RuntimeError::new(ErrorKind::QueueFull, None, message))
            }
        }
    }

    /// Work units admitted and not yet answered.
    pub fn queued_work(&self) -> u64 {
        self.shared.queued_work.load(Ordering::SeqCst)
    }

    /// Queues a request and waits for its answer.
    pub async fn submit<R: Submit>(&self, request: R) -> Result<R::Reply, RuntimeError> {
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
        let mut flight = InFlight::default();
        loop {
            if flight.is_empty() {
                // Idle: wait for a request, then for the batch window.
                match self.jobs.recv_timeout(IDLE_POLL) {
                    Ok(job) => {
                        self.take(&mut flight, job);
                        self.gather(&mut flight);
                    }
                    Err(RecvTimeoutError::Timeout) => {
                        if self.shared.closing.load(Ordering::SeqCst) {
                            return;
                        }
                        continue;
                    }
                    Err(RecvTimeoutError::Disconnected) => return,
                }
            }
            // Requests that arrived while the last step ran join at this one; at most a
            // batch waits for the encoders, the rest stay in the bounded queue.
            while flight.waiting() < self.settings.max_batch {
                match self.jobs.try_recv() {
                    Ok(job) => self.take(&mut flight, job),
                    Err(_) => break,
                }
            }
            self.drop_abandoned(&mut flight);
            let start = Instant::now();
            let report = flight.step(pipeline, self.settings.max_batch);
            self.record(&report, start.elapsed());
            for finished in report.finished {
                finished.answer();
            }
        }
    }

    fn take(&self, flight: &mut InFlight, job: Job) {
        metrics::gauge!(QUEUE_DEPTH).decrement(1.0);
        flight.admit(job);
    }

    /// What arrives within the batch window, up to the max batch.
    fn gather(&self, flight: &mut InFlight) {
        let deadline = Instant::now() + self.settings.batch_window;
        while flight.waiting() < self.settings.max_batch {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.jobs.recv_timeout(left) {
                Ok(job) => self.take(flight, job),
                Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => break,
            }
        }
    }

    /// Work whose client left (disconnect, timeout) stops here, before its next step.
    fn drop_abandoned(&self, flight: &mut InFlight) {
        let gone = flight.take_abandoned();
        if gone.is_empty() {
            return;
        }
        let c = &self.shared.counters;
        c.dropped.fetch_add(gone.len() as u64, Ordering::SeqCst);
        let mut stats = self.shared.statistics_lock();
        for active in &gone {
            let waited = active.job.enqueued.elapsed();
            let reason = drop_reason(waited, self.settings.timeout);
            metrics::counter!(DROPPED, "reason" => reason).increment(1);
            stats.record_dropped(waited);
        }
    }

    /// Counts a step: a new batch when it ran the encoders, and the requests it answered.
    fn record(&self, report: &StepReport, took: Duration) {
        let now = Instant::now();
        if report.size > 0 {
            metrics::histogram!(STEP_SECONDS, "step" => report.step).record(took.as_secs_f64());
            metrics::histogram!(STEP_SIZE, "step" => report.step).record(report.size as f64);
        }
        metrics::gauge!(QUEUED_WORK).set(self.shared.queued_work.load(Ordering::SeqCst) as f64);
        let mut stats = self.shared.statistics_lock();
        if !report.encoded.is_empty() {
            let size = report.encoded.len();
            let c = &self.shared.counters;
            c.batches.fetch_add(1, Ordering::SeqCst);
            c.requests.fetch_add(size as u64, Ordering::SeqCst);
            c.largest_batch.fetch_max(size as u64, Ordering::SeqCst);
            let mut tasks = report.encoded.clone();
            tasks.sort_unstable();
            for task in tasks.chunk_by(|a, b| a == b) {
                metrics::histogram!(BATCH_SIZE, "task" => task[0]).record(task.len() as f64);
                metrics::counter!(BATCHES, "task" => task[0]).increment(1);
            }
            stats.record_batch(size, took);
        }
        for f in &report.finished {
            let (queue, compute) = (f.started - f.enqueued, now - f.started);
            metrics::histogram!(QUEUE_SECONDS).record(queue.as_secs_f64());
            metrics::histogram!(STAGE_SECONDS, "stage" => "inference", "task" => f.task)
                .record(compute.as_secs_f64());
            stats.record_request(f.ok, queue, compute);
        }
    }
}
