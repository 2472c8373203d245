//! `unidwm serve`: the inference server. HTTP (axum) and gRPC (tonic) front ends are thin
//! layers over one [`engine::Engine`] thread that owns the model; errors map to statuses in
//! [`error`]. See `docs/server.md`.

pub mod config;
pub mod engine;
pub mod error;
mod grpc;
mod http;
pub mod input;
pub mod oip;
mod oip_rest;
mod openapi;
mod tasks;
pub mod telemetry;

/// The generated gRPC code (servers and clients).
pub mod proto {
    pub mod unidwm {
        tonic::include_proto!("unidwm.v1");
    }
    pub mod inference {
        tonic::include_proto!("inference");
    }
}

use std::future::IntoFuture;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use metrics_exporter_prometheus::PrometheusHandle;
use tokio::sync::watch;

use crate::error::{Error, Result};
use config::ServeArgs;
use engine::{Engine, EngineSettings};

/// What every handler shares.
#[derive(Clone)]
pub struct AppState {
    pub engine: Engine,
    draining: Arc<AtomicBool>,
    pub body_limit: usize,
    metrics: PrometheusHandle,
}

impl AppState {
    pub fn is_draining(&self) -> bool {
        self.draining.load(Ordering::SeqCst)
    }

    /// Ready: the model is loaded and the server is not shutting down.
    pub fn serving(&self) -> bool {
        self.engine.is_ready() && !self.is_draining()
    }
}

/// Runs the server until SIGTERM or Ctrl-C, then drains.
pub fn serve(args: ServeArgs) -> Result<()> {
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
        .map_err(|e| Error::invalid(format!("could not start the async runtime: {e}")))?;
    runtime.block_on(run(args))
}

async fn bind(addr: std::net::SocketAddr, flag: &str) -> Result<tokio::net::TcpListener> {
    tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| Error::invalid(format!("{flag} {addr}: cannot listen ({e})")))
}

async fn run(args: ServeArgs) -> Result<()> {
    let metrics = telemetry::metrics_handle();
    // Listen before loading, so that probes see 503 (not refused connections) while loading.
    let http_listener = bind(args.addr, "--addr").await?;
    let grpc_listener = bind(args.grpc_addr, "--grpc-addr").await?;
    let local =
        |l: &tokio::net::TcpListener| l.local_addr().map(|a| a.to_string()).unwrap_or_default();
    let (http_addr, grpc_addr) = (local(&http_listener), local(&grpc_listener));
    let engine = Engine::start(EngineSettings {
        model_dir: args.model.clone(),
        max_batch: args.max_batch as usize,
        batch_window: Duration::from_millis(args.batch_window_ms),
        queue_size: args.queue_size as usize,
        timeout: Duration::from_secs_f64(args.request_timeout_s.max(0.001)),
        warmup_requests: args.warmup_requests,
    });
    let state = AppState {
        engine,
        draining: Arc::new(AtomicBool::new(false)),
        body_limit: args.body_limit_bytes(),
        metrics,
    };
    // One machine-readable line on stdout with the bound addresses (port 0 picks free ports).
    println!(
        "{}",
        serde_json::json!({"event": "listening", "http": http_addr, "grpc": grpc_addr})
    );
    tracing::info!(http = %http_addr, grpc = %grpc_addr, "listening; loading the model");

    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    let draining = state.draining.clone();
    tokio::spawn(async move {
        wait_for_signal().await;
        draining.store(true, Ordering::SeqCst);
        tracing::info!("shutdown requested: refusing new requests, answering accepted ones");
        let _ = shutdown_tx.send(true);
    });

    let http = axum::serve(http_listener, http::router(state.clone()))
        .with_graceful_shutdown(shutdown_signalled(shutdown_rx.clone()))
        .into_future();
    let grpc = grpc::serve(state.clone(), grpc_listener, shutdown_rx.clone());
    let servers = async { tokio::try_join!(async { http.await.map_err(|e| e.to_string()) }, grpc) };
    let grace = Duration::from_secs_f64(args.shutdown_grace_s.max(0.0));
    let deadline = async {
        shutdown_signalled(shutdown_rx.clone()).await;
        tokio::time::sleep(grace).await;
    };
    tokio::select! {
        result = servers => {
            result.map_err(|e| Error::invalid(format!("server failed: {e}")))?;
            tracing::info!("all accepted requests answered; exiting");
        }
        _ = deadline => {
            tracing::warn!(grace_s = grace.as_secs_f64(), "shutdown grace elapsed; exiting with requests unanswered");
        }
    }
    Ok(())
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
