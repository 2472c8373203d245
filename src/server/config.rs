//! `unidwm serve` flags; each also reads an environment variable.

use std::net::SocketAddr;
use std::path::PathBuf;

use std::time::Duration;

use clap::{Args, ValueEnum};

use super::listener::ConnectionLimits;
use unidwm_runtime::engine::EngineSettings;
use unidwm_runtime::sessions::SessionSettings;

/// `--max-json-mb`'s default.
pub const DEFAULT_MAX_JSON_MB: u64 = 16;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Args, Clone, Debug)]
pub struct ServeArgs {
    /// A model directory; the embedded default (the trained `sim` model) when absent.
    #[arg(long, env = "UNIDWM_MODEL")]
    pub model: Option<PathBuf>,
    /// HTTP listen address (task endpoints, Open Inference Protocol REST, health, metrics).
    #[arg(long, env = "UNIDWM_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: SocketAddr,
    /// gRPC listen address (unidwm.v1.WorldModel, inference.GRPCInferenceService, health).
    #[arg(long, env = "UNIDWM_GRPC_ADDR", default_value = "127.0.0.1:8081")]
    pub grpc_addr: SocketAddr,
    /// Serve gRPC (h2c) on `--addr` beside HTTP/1.1, and no `--grpc-addr`: for platforms that
    /// expose one port per container (KServe).
    #[arg(long, env = "UNIDWM_SINGLE_PORT")]
    pub single_port: bool,
    /// Most new requests encoded together in one engine batch (later steps batch every request
    /// in flight).
    #[arg(long, env = "UNIDWM_MAX_BATCH", default_value_t = 8, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_batch: u64,
    /// How long an idle engine waits for more requests after the first. At 0 it still batches
    /// the requests that queued meanwhile, and a busy engine takes arrivals at every step; on
    /// CPU a wait costs latency and buys little throughput (docs/server.md, Load).
    #[arg(long, env = "UNIDWM_BATCH_WINDOW_MS", default_value_t = 0)]
    pub batch_window_ms: u64,
    /// Requests waiting for the engine; one more is answered 429 / RESOURCE_EXHAUSTED.
    #[arg(long, env = "UNIDWM_QUEUE_SIZE", default_value_t = 64, value_parser = clap::value_parser!(u64).range(1..))]
    pub queue_size: u64,
    /// Most work admitted and not yet answered, in units of about one DiT forward pass over
    /// one frame (a frame encoded, an Euler step, a frame decoded): a plan of one frame costs
    /// 6, a predict of 16 frames at 200 steps about 3240. A request over it answers 429 /
    /// RESOURCE_EXHAUSTED.
    #[arg(long, env = "UNIDWM_MAX_QUEUED_WORK", default_value_t = 16384, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_queued_work: u64,
    /// Largest JSON part of an Open Inference Protocol REST request (the whole body, less any
    /// binary tensor data), in MiB. Tensors written as JSON numbers cost many times their text
    /// while parsed, so larger ones go in the binary tensor extension; over it 413 `body`.
    #[arg(long, env = "UNIDWM_MAX_JSON_MB", default_value_t = DEFAULT_MAX_JSON_MB, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_json_mb: u64,
    /// Largest request body (HTTP) and message (gRPC), in MiB.
    #[arg(long, env = "UNIDWM_BODY_LIMIT_MB", default_value_t = 64, value_parser = clap::value_parser!(u64).range(1..))]
    pub body_limit_mb: u64,
    /// Time from a request's arrival at the engine queue to its answer; 504 / DEADLINE_EXCEEDED
    /// after.
    #[arg(long, env = "UNIDWM_REQUEST_TIMEOUT_S", default_value_t = 60.0, value_parser = positive_seconds)]
    pub request_timeout_s: f64,
    /// Compute threads of the model; all cores when absent.
    #[arg(long, env = "UNIDWM_THREADS")]
    pub threads: Option<usize>,
    /// On SIGTERM / Ctrl-C, how long accepted requests may take before the process exits.
    #[arg(long, env = "UNIDWM_SHUTDOWN_GRACE_S", default_value_t = 30.0, value_parser = positive_seconds)]
    pub shutdown_grace_s: f64,
    /// Requests run through the model before readiness turns 200 (first-call costs).
    #[arg(long, env = "UNIDWM_WARMUP_REQUESTS", default_value_t = 1)]
    pub warmup_requests: usize,
    /// Open connections at most, HTTP and gRPC together; more wait until one closes.
    #[arg(long, env = "UNIDWM_MAX_CONNECTIONS", default_value_t = 1024, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_connections: u64,
    /// HTTP/2 streams one connection may have open at once (each gRPC call or `Drive` session
    /// is one); a client's further calls wait until one ends.
    #[arg(long, env = "UNIDWM_GRPC_MAX_STREAMS", default_value_t = 128, value_parser = clap::value_parser!(u32).range(1..))]
    pub grpc_max_streams: u32,
    /// gRPC requests of one connection being handled at once; the rest wait.
    #[arg(long, env = "UNIDWM_GRPC_CONCURRENCY", default_value_t = 64, value_parser = clap::value_parser!(u64).range(1..))]
    pub grpc_concurrency: u64,
    /// Seconds a client may take to send a request's line and headers (HTTP/1.1), counted from
    /// when the server starts reading them; a slower connection is closed. An idle keep-alive
    /// connection is closed after as long, so a proxy's upstream keep-alive timeout should be
    /// shorter.
    #[arg(long, env = "UNIDWM_HEADER_TIMEOUT_S", default_value_t = 10.0, value_parser = positive_seconds)]
    pub header_timeout_s: f64,
    /// Seconds a request body may take to arrive in full; a slower client gets 408 and is
    /// closed.
    #[arg(long, env = "UNIDWM_BODY_TIMEOUT_S", default_value_t = 30.0, value_parser = positive_seconds)]
    pub body_timeout_s: f64,
    /// Largest frame, in pixels (width x height), read from the image header before decoding;
    /// a larger frame answers 422 `frame` without being decoded.
    #[arg(long, env = "UNIDWM_MAX_IMAGE_PIXELS", default_value_t = unidwm_runtime::request::DEFAULT_MAX_IMAGE_PIXELS, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_image_pixels: u64,
    /// Most pixels of maps one predict or reconstruct answers, over all its frames (a
    /// reconstruct's history, a predict's horizon): depth, points and predicted frames come at
    /// the frames' size (6 floats a pixel), so a larger answer is refused with 422 `frames`.
    /// Plans take any size.
    #[arg(long, env = "UNIDWM_MAX_ANSWER_PIXELS", default_value_t = unidwm_runtime::request::DEFAULT_MAX_ANSWER_PIXELS, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_answer_pixels: u64,
    /// Most items (`B`) in one Open Inference Protocol request; more answer 422 `FRAMES`.
    #[arg(long, env = "UNIDWM_MAX_BATCH_ITEMS", default_value_t = 16, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_batch_items: u64,
    /// Most open streaming sessions (HTTP `/v1/sessions`, gRPC `Drive`, OIP sequences); a new
    /// one over it gets 429 / RESOURCE_EXHAUSTED.
    #[arg(long, env = "UNIDWM_MAX_SESSIONS", default_value_t = 64, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_sessions: u64,
    /// Idle seconds after which a session is evicted (its id then answers 404).
    #[arg(long, env = "UNIDWM_SESSION_TTL_S", default_value_t = 30.0, value_parser = positive_seconds)]
    pub session_ttl_s: f64,
    /// API keys (repeat the flag, or separate with commas): required on inference, OIP and
    /// metadata routes over HTTP (`Authorization: Bearer KEY` or `x-api-key: KEY`) and gRPC (the
    /// same metadata). Health probes stay open.
    #[arg(
        long,
        env = "UNIDWM_API_KEY",
        value_delimiter = ',',
        hide_env_values = true
    )]
    pub api_key: Vec<String>,
    /// Require the API key on `/metrics` too.
    #[arg(long, env = "UNIDWM_METRICS_AUTH")]
    pub metrics_auth: bool,
    /// Origins allowed to call the HTTP API from a browser (CORS); none by default, so a web
    /// page cannot make a visitor's browser drive inference. `*` allows any.
    #[arg(long, env = "UNIDWM_CORS_ORIGIN", value_delimiter = ',')]
    pub cors_origin: Vec<String>,
    /// Seconds between returns of the freed memory the allocator keeps to the system, so that
    /// resident memory follows the work in flight rather than the highest peak of concurrent
    /// work since start; 0 never returns it (a few percent fewer page faults under load).
    #[arg(long, env = "UNIDWM_HEAP_TRIM_S", default_value_t = 10.0, value_parser = seconds_or_zero)]
    pub heap_trim_s: f64,
    /// Log lines as text or JSON (on stderr).
    #[arg(long, env = "UNIDWM_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
}

/// A finite, positive number of seconds (at most an hour).
fn positive_seconds(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("`{s}` is not a number of seconds"))?;
    if !v.is_finite() || v <= 0.0 || v > 3600.0 {
        return Err(format!("{v} is not in (0, 3600] seconds"));
    }
    Ok(v)
}

/// 0 (off), or a number of seconds as [`positive_seconds`] takes it.
fn seconds_or_zero(s: &str) -> Result<f64, String> {
    if s.trim().parse::<f64>() == Ok(0.0) {
        return Ok(0.0);
    }
    positive_seconds(s)
}

impl ServeArgs {
    pub fn body_limit_bytes(&self) -> usize {
        (self.body_limit_mb as usize).saturating_mul(1 << 20)
    }

    pub fn json_limit_bytes(&self) -> usize {
        (self.max_json_mb as usize).saturating_mul(1 << 20)
    }

    pub fn session_settings(&self) -> SessionSettings {
        SessionSettings {
            max_sessions: self.max_sessions as usize,
            ttl: Duration::from_secs_f64(self.session_ttl_s),
        }
    }

    pub fn engine_settings(&self) -> EngineSettings {
        EngineSettings {
            max_image_pixels: self.max_image_pixels,
            max_answer_pixels: self.max_answer_pixels,
            max_batch_items: self.max_batch_items as usize,
            max_batch: self.max_batch as usize,
            batch_window: Duration::from_millis(self.batch_window_ms),
            queue_size: self.queue_size as usize,
            max_queued_work: self.max_queued_work,
            timeout: Duration::from_secs_f64(self.request_timeout_s.max(0.001)),
        }
    }

    /// How often the server returns kept heap memory (`--heap-trim-s`); `None` never.
    pub fn heap_trim_every(&self) -> Option<Duration> {
        (self.heap_trim_s > 0.0).then(|| Duration::from_secs_f64(self.heap_trim_s))
    }

    /// The bounds every connection is served under, on both ports.
    pub fn connection_limits(&self) -> ConnectionLimits {
        ConnectionLimits {
            header_timeout: Duration::from_secs_f64(self.header_timeout_s),
            max_streams: self.grpc_max_streams,
            concurrency: self.grpc_concurrency as usize,
            grpc_call_timeout: Duration::from_secs_f64(
                self.body_timeout_s + self.request_timeout_s,
            ),
        }
    }
}
