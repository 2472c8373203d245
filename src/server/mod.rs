//! `unidwm serve`: the inference server. HTTP (axum) and gRPC (tonic) front ends are thin
//! layers over one [`engine::Engine`] thread that owns the model; errors map to statuses in
//! [`error`]. See `docs/server.md`.

pub mod auth;
pub mod config;
mod drive_route;
pub mod error;
pub mod fuzzing;
mod grpc;
mod health;
mod http;
mod listener;
pub mod oip;
mod oip_json;
mod oip_rest;
mod openapi;
mod session_routes;
mod tasks;
pub mod telemetry;
mod triton;
mod ui;
pub mod wire;

// The engine and sessions live in the runtime crate; these paths keep the server's API.
pub use unidwm_runtime::{engine, input, sessions, statistics};

/// The generated gRPC code (servers and clients), where the server's modules name it.
pub use crate::proto;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use candle_core::Device;
use image::RgbImage;
use metrics_exporter_prometheus::PrometheusHandle;
use tokio::sync::watch;

use crate::embedded::{load_model, EMBEDDED_PRESET};
use auth::ApiKeys;
use config::ServeArgs;
use engine::{Engine, ModelInfo};
use error::{ApiError, ErrorKind};
use listener::LimitedListener;
use sessions::{SessionSettings, Sessions};
use telemetry::MODEL_INFO;
use unidwm_core::domain::EgoInput;
use unidwm_core::error::{Error, Result};
use unidwm_kernels::selection::KernelChoice;
use unidwm_runtime::info::kernel_report;
use unidwm_runtime::pipeline::Pipeline;
use unidwm_runtime::request::{History, PlanRequest, Sampling};

/// What every handler shares.
#[derive(Clone)]
pub struct AppState {
    /// Set once the model has loaded and warmed up.
    engine: Arc<OnceLock<Engine>>,
    pub sessions: Arc<Sessions>,
    pub keys: ApiKeys,
    draining: Arc<AtomicBool>,
    pub body_limit: usize,
    /// Largest JSON part of an OIP REST request (`--max-json-mb`).
    pub json_limit: usize,
    /// Time a request body may take to arrive (`--body-timeout-s`); 408 after.
    pub body_timeout: Duration,
    metrics: PrometheusHandle,
    /// Episodes `/v1/drive` may drive at once ([`drive_route::MAX_DRIVES`]).
    pub drives: Arc<tokio::sync::Semaphore>,
}

impl AppState {
    pub fn new(body_limit: usize, sessions: SessionSettings, keys: ApiKeys) -> Self {
        Self {
            engine: Arc::new(OnceLock::new()),
            sessions: Arc::new(Sessions::new(sessions)),
            keys,
            draining: Arc::new(AtomicBool::new(false)),
            body_limit,
            json_limit: (config::DEFAULT_MAX_JSON_MB as usize) << 20,
            body_timeout: Duration::from_secs(30),
            metrics: telemetry::metrics_handle(),
            drives: Arc::new(tokio::sync::Semaphore::new(drive_route::MAX_DRIVES)),
        }
    }

    pub fn is_draining(&self) -> bool {
        self.draining.load(Ordering::SeqCst)
    }

    /// The engine, or 503 while the model loads or after the engine stopped.
    pub fn engine(&self) -> Result<&Engine, ApiError> {
        match self.engine.get() {
            Some(engine) if engine.is_running() => Ok(engine),
            Some(_) => Err(ApiError::new(
                ErrorKind::Unavailable,
                None,
                "the engine has stopped",
            )),
            None => Err(ApiError::new(
                ErrorKind::Unavailable,
                None,
                "the model is still loading",
            )),
        }
    }

    /// Ready: the model is loaded, the engine runs and the server is not shutting down.
    pub fn serving(&self) -> bool {
        self.engine().is_ok() && !self.is_draining()
    }

    /// Live: the engine has not died (loading counts as live).
    pub fn live(&self) -> bool {
        self.engine
            .get()
            .is_none_or(|e| e.is_running() || self.is_draining())
    }
}

/// Serves the model of `args`, its layers built to run on the chosen kernel, until SIGTERM or
/// Ctrl-C, then drains.
pub fn serve(args: ServeArgs, kernels: KernelChoice) -> Result<()> {
    telemetry::init_logging(args.log_format);
    if let Some(n) = args.threads.filter(|n| *n > 0) {
        // Candle's CPU kernels size their pools from this variable and rayon's global pool.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
        let _ = rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global();
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("unidwm-io")
        .build()
        .map_err(|e| Error::internal(format!("could not start the async runtime: {e}")))?;
    runtime.block_on(run(args, kernels))
}

async fn bind(addr: std::net::SocketAddr, flag: &str) -> Result<tokio::net::TcpListener> {
    tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| Error::invalid(format!("{flag} {addr}: cannot listen ({e})")))
}

/// Loads the model, runs the warm-up plans and describes it (on a blocking thread).
fn load(args: &ServeArgs, kernels: &KernelChoice) -> Result<(Pipeline, ModelInfo)> {
    let start = Instant::now();
    let model = load_model(args.model.as_deref(), &Device::Cpu, kernels.compute)?;
    let pipeline = Pipeline::new(model);
    let (preset, source) = match &args.model {
        Some(dir) => (pipeline.config().preset.clone(), dir.display().to_string()),
        None => (EMBEDDED_PRESET.to_string(), "embedded".to_string()),
    };
    let mut info = ModelInfo::of(&pipeline, &preset, &source);
    info.kernels = kernel_report(kernels);
    tracing::info!(seconds = start.elapsed().as_secs_f64(), "model loaded");
    metrics::gauge!(MODEL_INFO, "name" => info.name.clone(),
        "preset" => info.preset.clone(),
        "trained" => info.trained.to_string(),
        "source" => info.source.clone(),
        "precision" => info.precision.clone(),
        "kernel" => info.kernel.clone())
    .set(1.0);
    if !info.trained {
        tracing::warn!(
            preset = %info.preset,
            "serving an untrained model (random weights): outputs are not meaningful"
        );
    }
    warm_up(&pipeline, args.warmup_requests)?;
    Ok((pipeline, info))
}

/// Plans on grey frames, so that first-call costs (allocations, thread pools) are paid before
/// readiness.
fn warm_up(pipeline: &Pipeline, requests: usize) -> Result<()> {
    let cfg = pipeline.config();
    let frame = RgbImage::from_pixel(
        cfg.input.width as u32,
        cfg.input.height as u32,
        image::Rgb([128, 128, 128]),
    );
    let history = History::from_images(
        &vec![frame; cfg.history_frames],
        EgoInput::default(),
        Default::default(),
        &pipeline.limits(),
    )?;
    let request = PlanRequest {
        history,
        sampling: Sampling::default(),
    };
    for _ in 0..requests {
        pipeline.plan(&request)?;
    }
    Ok(())
}

/// The bound listeners and the addresses they report (port 0 picks free ports).
struct Listeners {
    http: tokio::net::TcpListener,
    /// `None` in single-port mode: gRPC shares the HTTP listener.
    grpc: Option<tokio::net::TcpListener>,
    http_addr: String,
    grpc_addr: String,
}

/// Binds the ports and says so on stdout in one machine-readable line. Listening comes before
/// loading, so that probes see 503 (not refused connections) while the model loads.
async fn listen(args: &ServeArgs) -> Result<Listeners> {
    let http = bind(args.addr, "--addr").await?;
    let grpc = match args.single_port {
        true => None,
        false => Some(bind(args.grpc_addr, "--grpc-addr").await?),
    };
    let local =
        |l: &tokio::net::TcpListener| l.local_addr().map(|a| a.to_string()).unwrap_or_default();
    let http_addr = local(&http);
    let grpc_addr = grpc.as_ref().map_or(http_addr.clone(), local);
    println!(
        "{}",
        serde_json::json!({"event": "listening", "http": http_addr, "grpc": grpc_addr})
    );
    tracing::info!(http = %http_addr, grpc = %grpc_addr, "listening; loading the model");
    Ok(Listeners {
        http,
        grpc,
        http_addr,
        grpc_addr,
    })
}

/// The shared state, with a warning when the ports are open beyond loopback without a key.
fn app_state(args: &ServeArgs, listeners: &Listeners) -> AppState {
    let keys = ApiKeys::new(&args.api_key, args.metrics_auth);
    let loopback_only =
        args.addr.ip().is_loopback() && (args.single_port || args.grpc_addr.ip().is_loopback());
    if !keys.enabled() && !loopback_only {
        tracing::warn!(
            http = %listeners.http_addr,
            grpc = %listeners.grpc_addr,
            "listening beyond loopback without an API key: anyone who reaches these ports can \
             run inference (set --api-key, or serve behind an authenticating proxy)"
        );
    }
    let mut state = AppState::new(args.body_limit_bytes(), args.session_settings(), keys);
    state.body_timeout = Duration::from_secs_f64(args.body_timeout_s);
    state.json_limit = args.json_limit_bytes();
    state
}

/// Idle sessions are evicted within a second of their TTL, even if nobody asks for them.
fn spawn_session_sweeper(sessions: Arc<Sessions>) {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs(1));
        loop {
            tick.tick().await;
            sessions.sweep();
        }
    });
}

/// Returns the allocator's kept memory to the system every `every` (`--heap-trim-s`), on a
/// thread of its own: `malloc_trim` takes each arena's lock for about a millisecond.
fn spawn_heap_trimmer(every: Option<Duration>) {
    let Some(every) = every else { return };
    let spawned = std::thread::Builder::new()
        .name("unidwm-heap".into())
        .spawn(move || loop {
            std::thread::sleep(every);
            unidwm_core::memory::return_kept_memory();
        });
    if let Err(e) = spawned {
        tracing::warn!("heap trimming not started ({e}): resident memory keeps its peaks");
    }
}

/// On SIGTERM or Ctrl-C: refuse new requests and tell the servers to drain.
fn spawn_signal_handler(state: &AppState, shutdown: watch::Sender<bool>) {
    let draining = state.draining.clone();
    tokio::spawn(async move {
        wait_for_signal().await;
        draining.store(true, Ordering::SeqCst);
        tracing::info!("shutdown requested: refusing new requests, answering accepted ones");
        let _ = shutdown.send(true);
    });
}

/// Serves HTTP and gRPC (on two listeners, or one) until `shutdown` and the drain.
async fn serve_listeners(
    args: &ServeArgs,
    listeners: Listeners,
    state: &AppState,
    shutdown: watch::Receiver<bool>,
) -> Result<(), String> {
    // One bound on open connections over both ports.
    let slots = Arc::new(tokio::sync::Semaphore::new(args.max_connections as usize));
    let limits = args.connection_limits();
    let app = http::router(state.clone(), &args.cors_origin)
        .map_err(|e| format!("--cors-origin: {e}"))?;
    let http_listener = LimitedListener::new(listeners.http, slots.clone());
    let http_done = shutdown_signalled(shutdown.clone());
    match listeners.grpc {
        Some(grpc_listener) => {
            let http = async {
                listener::serve(http_listener, app, limits, http_done).await;
                Ok::<_, String>(())
            };
            let grpc_listener = LimitedListener::new(grpc_listener, slots);
            let grpc = grpc::serve(state.clone(), grpc_listener, limits, shutdown);
            tokio::try_join!(http, grpc).map(|_| ())
        }
        None => {
            let grpc = grpc::routes(state.clone(), shutdown).await?;
            listener::serve(http_listener, single_port(app, grpc), limits, http_done).await;
            Ok(())
        }
    }
}

/// Loads the model, then runs the engine; resolves when the engine stops (an error if it
/// stopped on its own: a server without its model or engine cannot serve).
async fn engine_lifetime(args: ServeArgs, kernels: KernelChoice, state: AppState) -> Result<()> {
    let settings = args.engine_settings();
    let (pipeline, info) = tokio::task::spawn_blocking(move || load(&args, &kernels))
        .await
        .map_err(|e| Error::internal(format!("model loading failed: {e}")))??;
    let (engine, worker) = Engine::start(pipeline, info, settings)
        .map_err(|e| Error::internal(format!("could not start the engine thread: {e}")))?;
    let _ = state.engine.set(engine);
    tracing::info!("model ready");
    let _ = tokio::task::spawn_blocking(move || worker.join()).await;
    if state.draining.load(Ordering::SeqCst) {
        Ok(())
    } else {
        Err(Error::internal("the engine thread died; exiting"))
    }
}

async fn run(args: ServeArgs, kernels: KernelChoice) -> Result<()> {
    let listeners = listen(&args).await?;
    let state = app_state(&args, &listeners);
    spawn_session_sweeper(state.sessions.clone());
    spawn_heap_trimmer(args.heap_trim_every());
    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    spawn_signal_handler(&state, shutdown_tx.clone());
    let servers = serve_listeners(&args, listeners, &state, shutdown_rx.clone());
    let engine = engine_lifetime(args.clone(), kernels, state.clone());
    tokio::pin!(engine);
    let grace = Duration::from_secs_f64(args.shutdown_grace_s.max(0.0));
    let deadline = async {
        shutdown_signalled(shutdown_rx.clone()).await;
        tokio::time::sleep(grace).await;
    };
    let result = tokio::select! {
        result = servers => {
            result.map_err(|e| Error::internal(format!("server failed: {e}")))?;
            tracing::info!("all accepted requests answered; exiting");
            Ok(())
        }
        result = &mut engine => {
            // The engine ended before any shutdown: stop serving and fail.
            let _ = shutdown_tx.send(true);
            result
        }
        _ = deadline => {
            tracing::warn!(grace_s = grace.as_secs_f64(), "shutdown grace elapsed; exiting with requests unanswered");
            Ok(())
        }
    };
    if let Some(engine) = state.engine.get() {
        engine.close();
    }
    if let Err(e) = &result {
        tracing::error!("{e}");
    }
    result
}

/// HTTP and gRPC on one listener: gRPC requests (content type `application/grpc...`, over h2c)
/// go to the gRPC services, the rest to the HTTP router with its middleware.
fn single_port(http: axum::Router, grpc: tonic::service::Routes) -> axum::Router {
    use tower::ServiceExt;
    let grpc = grpc.into_axum_router();
    axum::Router::new().fallback_service(tower::service_fn(move |req: axum::extract::Request| {
        let is_grpc = req
            .headers()
            .get(axum::http::header::CONTENT_TYPE)
            .is_some_and(|v| v.as_bytes().starts_with(b"application/grpc"));
        let target = if is_grpc { grpc.clone() } else { http.clone() };
        target.oneshot(req)
    }))
}

async fn shutdown_signalled(mut rx: watch::Receiver<bool>) {
    // An error means the sender is gone, which only happens after it signalled.
    let _ = rx.wait_for(|stop| *stop).await;
}

async fn wait_for_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}
