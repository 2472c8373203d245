//! The engine: one thread owns the pipeline. Requests wait in a bounded queue; the thread takes
//! the first, gathers more arriving within the batch window (up to the max batch), runs the
//! static encoder of compatible requests as one forward pass and answers each request.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use candle_core::Device;
use image::RgbImage;
use tokio::sync::oneshot;

use super::error::{ApiError, ErrorKind};
use super::telemetry::{
    BATCHES, BATCH_SIZE, DROPPED, MODEL_INFO, QUEUE_DEPTH, QUEUE_SECONDS, REJECTED, STAGE_SECONDS,
};
use crate::embedded::{load_model, EMBEDDED_PRESET};
use crate::pipeline::{
    DrivingCommand, EgoInput, Pipeline, PlanResponse, PredictResponse, ReconstructResponse,
    Request, SamplingOptions,
};

/// What a request asks of the model. Requests batch together when their tasks are equal.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Task {
    Plan,
    Reconstruct,
    Predict { horizon: usize },
}

impl Task {
    pub fn name(self) -> &'static str {
        match self {
            Task::Plan => "plan",
            Task::Reconstruct => "reconstruct",
            Task::Predict { .. } => "predict",
        }
    }
}

pub enum Output {
    Plan(PlanResponse),
    Reconstruct(ReconstructResponse),
    Predict(PredictResponse),
}

/// What the served model is, known once it has loaded.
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
}

/// The name the model is served under (OIP `/v2/models/{name}`).
pub const MODEL_NAME: &str = "unidwm";

pub struct EngineSettings {
    pub model_dir: Option<std::path::PathBuf>,
    pub max_batch: usize,
    pub batch_window: Duration,
    pub queue_size: usize,
    pub timeout: Duration,
    pub warmup_requests: usize,
}

struct Job {
    task: Task,
    request: Request,
    enqueued: Instant,
    reply: oneshot::Sender<Result<Output, ApiError>>,
}

/// The request side of the engine; cheap to clone.
#[derive(Clone)]
pub struct Engine {
    queue: SyncSender<Job>,
    timeout: Duration,
    ready: Arc<AtomicBool>,
    info: Arc<OnceLock<ModelInfo>>,
}

/// An accepted request, answered by awaiting [`Pending::wait`]. Dropping it drops the work
/// if the engine has not started it.
pub struct Pending {
    reply: oneshot::Receiver<Result<Output, ApiError>>,
    timeout: Duration,
}

impl Pending {
    pub async fn wait(self) -> Result<Output, ApiError> {
        match tokio::time::timeout(self.timeout, self.reply).await {
            Ok(Ok(result)) => result,
            Ok(Err(_)) => Err(ApiError::internal("the engine stopped before answering")),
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
    /// Starts the engine thread, which loads the model, runs the warm-up requests, then marks
    /// itself ready. A load failure ends the process: a server without its model cannot serve.
    pub fn start(settings: EngineSettings) -> Engine {
        let (queue, jobs) = sync_channel(settings.queue_size);
        let ready = Arc::new(AtomicBool::new(false));
        let info = Arc::new(OnceLock::new());
        let engine = Engine {
            queue,
            timeout: settings.timeout,
            ready: ready.clone(),
            info: info.clone(),
        };
        std::thread::Builder::new()
            .name("unidwm-engine".into())
            .spawn(move || {
                let pipeline = match load(&settings) {
                    Ok(p) => p,
                    Err(e) => {
                        tracing::error!("model load failed: {e}");
                        eprintln!("error: {e}");
                        std::process::exit(1);
                    }
                };
                let model_info = describe(&pipeline, &settings);
                metrics::gauge!(MODEL_INFO, "name" => model_info.name.clone(),
                    "preset" => model_info.preset.clone(),
                    "trained" => model_info.trained.to_string(),
                    "source" => model_info.source.clone())
                .set(1.0);
                if !model_info.trained {
                    tracing::warn!(
                        preset = %model_info.preset,
                        "serving an untrained model (random weights): outputs are not meaningful"
                    );
                }
                let _ = info.set(model_info);
                warm_up(&pipeline, settings.warmup_requests);
                ready.store(true, Ordering::SeqCst);
                tracing::info!("model ready");
                run(&pipeline, jobs, settings.max_batch, settings.batch_window);
            })
            .expect("spawning the engine thread");
        engine
    }

    /// True once the model is loaded and warmed up.
    pub fn is_ready(&self) -> bool {
        self.ready.load(Ordering::SeqCst)
    }

    pub fn info(&self) -> Option<&ModelInfo> {
        self.info.get()
    }

    /// The model info, or 503 while the model loads.
    pub fn ready_info(&self) -> Result<&ModelInfo, ApiError> {
        match self.info() {
            Some(info) if self.is_ready() => Ok(info),
            _ => Err(ApiError::new(
                ErrorKind::Unavailable,
                None,
                "the model is still loading",
            )),
        }
    }

    /// Queues a request; a full queue answers at once.
    pub fn enqueue(&self, task: Task, request: Request) -> Result<Pending, ApiError> {
        self.ready_info()?;
        let (reply, rx) = oneshot::channel();
        let job = Job {
            task,
            request,
            enqueued: Instant::now(),
            reply,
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
    pub async fn submit(&self, task: Task, request: Request) -> Result<Output, ApiError> {
        self.enqueue(task, request)?.wait().await
    }
}

fn load(settings: &EngineSettings) -> crate::Result<Pipeline> {
    let start = Instant::now();
    let model = load_model(settings.model_dir.as_deref(), &Device::Cpu)?;
    tracing::info!(seconds = start.elapsed().as_secs_f64(), "model loaded");
    Ok(Pipeline::new(model))
}

fn describe(pipeline: &Pipeline, settings: &EngineSettings) -> ModelInfo {
    let cfg = pipeline.config();
    ModelInfo {
        name: MODEL_NAME.to_string(),
        preset: if settings.model_dir.is_none() {
            EMBEDDED_PRESET.to_string()
        } else {
            cfg.preset.clone()
        },
        trained: cfg.trained,
        source: match &settings.model_dir {
            Some(dir) => dir.display().to_string(),
            None => "embedded".to_string(),
        },
        height: cfg.input.height,
        width: cfg.input.width,
        history_frames: cfg.history_frames,
        poses: cfg.trajectory_dit.poses,
        interval_s: cfg.trajectory.interval_s,
    }
}

/// Plans on grey frames, so that first-call costs (allocations, thread pools) are paid before
/// readiness.
fn warm_up(pipeline: &Pipeline, requests: usize) {
    let cfg = pipeline.config();
    let frame = RgbImage::from_pixel(
        cfg.input.width as u32,
        cfg.input.height as u32,
        image::Rgb([128, 128, 128]),
    );
    let request = Request {
        frames: vec![frame; cfg.history_frames],
        ego: EgoInput::default(),
        command: DrivingCommand::Unknown,
        sampling: SamplingOptions::default(),
    };
    for _ in 0..requests {
        if let Err(e) = pipeline.plan(&request) {
            tracing::warn!("warm-up request failed: {e}");
        }
    }
}

fn run(pipeline: &Pipeline, jobs: Receiver<Job>, max_batch: usize, window: Duration) {
    while let Ok(first) = jobs.recv() {
        let mut batch = vec![first];
        let deadline = Instant::now() + window;
        while batch.len() < max_batch {
            let left = deadline.saturating_duration_since(Instant::now());
            match jobs.recv_timeout(left) {
                Ok(job) => batch.push(job),
                Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => break,
            }
        }
        metrics::gauge!(QUEUE_DEPTH).decrement(batch.len() as f64);
        // Work whose client left (disconnect, timeout) is not run.
        let (live, gone): (Vec<Job>, Vec<Job>) =
            batch.into_iter().partition(|j| !j.reply.is_closed());
        if !gone.is_empty() {
            metrics::counter!(DROPPED).increment(gone.len() as u64);
        }
        // Compatible requests (the same task) run as one batch, in arrival order.
        let mut rest = live;
        while let Some(task) = rest.first().map(|j| j.task) {
            let (group, others): (Vec<Job>, Vec<Job>) =
                rest.into_iter().partition(|j| j.task == task);
            rest = others;
            run_batch(pipeline, task, group);
        }
    }
}

fn run_batch(pipeline: &Pipeline, task: Task, jobs: Vec<Job>) {
    let start = Instant::now();
    for job in &jobs {
        metrics::histogram!(QUEUE_SECONDS).record((start - job.enqueued).as_secs_f64());
    }
    metrics::histogram!(BATCH_SIZE, "task" => task.name()).record(jobs.len() as f64);
    metrics::counter!(BATCHES, "task" => task.name()).increment(1);
    let requests: Vec<&Request> = jobs.iter().map(|j| &j.request).collect();
    // A panic in the model answers this batch with 500 and leaves the engine running.
    let results = catch_unwind(AssertUnwindSafe(|| infer_batch(pipeline, task, &requests)))
        .unwrap_or_else(|panic| {
            let what = panic
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("unknown panic");
            tracing::error!("the model panicked: {what}");
            requests
                .iter()
                .map(|_| Err(ApiError::internal(format!("the model panicked: {what}"))))
                .collect()
        });
    metrics::histogram!(STAGE_SECONDS, "stage" => "inference", "task" => task.name())
        .record(start.elapsed().as_secs_f64());
    for (job, result) in jobs.into_iter().zip(results) {
        // The client may have left meanwhile; nobody to answer then.
        let _ = job.reply.send(result);
    }
}

/// One batch: the static encoder over every request's frames at once, then the rest per
/// request. If the joint pass fails, each request runs alone so one bad request fails alone.
fn infer_batch(
    pipeline: &Pipeline,
    task: Task,
    requests: &[&Request],
) -> Vec<Result<Output, ApiError>> {
    let frame_sets: Vec<&[RgbImage]> = requests.iter().map(|r| r.frames.as_slice()).collect();
    let tokens = if requests.len() > 1 {
        pipeline.static_tokens_batch(&frame_sets).ok()
    } else {
        None
    };
    requests
        .iter()
        .enumerate()
        .map(|(i, request)| {
            let encoded = match &tokens {
                Some(tokens) => pipeline.encode_tokens(request, &tokens[i]),
                None => pipeline.encode(request),
            };
            let output = encoded.and_then(|enc| match task {
                Task::Plan => pipeline.plan_encoded(request, &enc).map(Output::Plan),
                Task::Reconstruct => pipeline.reconstruct_encoded(&enc).map(Output::Reconstruct),
                Task::Predict { horizon } => pipeline
                    .predict_encoded(request, &enc, horizon)
                    .map(Output::Predict),
            });
            output.map_err(|e| ApiError::from_library(e, None))
        })
        .collect()
}
