//! Logs and Prometheus metrics: the series' names live here (the runtime's in
//! `unidwm_runtime::metrics`, re-exported) so that every recorder and the docs agree.

use std::sync::OnceLock;
use std::time::Duration;

use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};

use super::config::LogFormat;
pub use unidwm_runtime::metrics::*;

pub const REQUESTS: &str = "unidwm_requests_total";
pub const REQUEST_SECONDS: &str = "unidwm_request_duration_seconds";
pub const IN_FLIGHT: &str = "unidwm_in_flight_requests";
pub const MODEL_INFO: &str = "unidwm_model_info";
pub const HEAP_IN_USE: &str = "unidwm_heap_in_use_bytes";
pub const HEAP_KEPT_FREE: &str = "unidwm_heap_kept_free_bytes";
pub const RESIDENT: &str = "unidwm_resident_memory_bytes";

const SECONDS_BUCKETS: &[f64] = &[
    0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0,
];
const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 32.0, 64.0];

/// Installs the process-wide Prometheus recorder once; later calls return the same handle.
pub fn metrics_handle() -> PrometheusHandle {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    HANDLE
        .get_or_init(|| {
            let recorder = PrometheusBuilder::new()
                .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), SECONDS_BUCKETS)
                .and_then(|b| {
                    b.set_buckets_for_metric(Matcher::Full(BATCH_SIZE.into()), BATCH_BUCKETS)
                })
                .and_then(|b| {
                    b.set_buckets_for_metric(Matcher::Full(STEP_SIZE.into()), BATCH_BUCKETS)
                })
                .expect("bucket lists are non-empty")
                .build_recorder();
            let handle = recorder.handle();
            // Fails only when another recorder is installed, which this process never does.
            let _ = metrics::set_global_recorder(recorder);
            describe();
            // Gauges exist from the start, so that scrapes before any traffic see them.
            metrics::gauge!(QUEUE_DEPTH).set(0.0);
            metrics::gauge!(IN_FLIGHT).set(0.0);
            metrics::gauge!(SESSIONS_ACTIVE).set(0.0);
            metrics::gauge!(QUEUED_WORK).set(0.0);
            record_heap();
            keep_up(handle.clone(), UPKEEP_INTERVAL);
            handle
        })
        .clone()
}

/// How often histogram samples are folded into their buckets.
pub const UPKEEP_INTERVAL: Duration = Duration::from_secs(5);

/// Folds `handle`'s histogram samples into their buckets every `every`, on a thread of its own.
/// The recorder keeps each sample until then or until a scrape renders them, so without this
/// a server that nobody scrapes grows by every request it answers.
pub fn keep_up(handle: PrometheusHandle, every: Duration) {
    let spawned = std::thread::Builder::new()
        .name("unidwm-metrics".into())
        .spawn(move || loop {
            std::thread::sleep(every);
            handle.run_upkeep();
            record_heap();
        });
    if let Err(e) = spawned {
        tracing::warn!("metrics upkeep not started ({e}): histograms drain only when scraped");
    }
}

/// Sets the heap gauges (every 5 s, and on each scrape): a leak shows as `in_use` that keeps
/// rising under steady traffic, where
/// resident memory alone also rises with every new peak of concurrent work, as the allocator
/// keeps what it freed (`unidwm_core::memory::keep_freed_memory`).
pub fn record_heap() {
    if let Some(heap) = unidwm_core::memory::heap_usage() {
        metrics::gauge!(HEAP_IN_USE).set(heap.in_use as f64);
        metrics::gauge!(HEAP_KEPT_FREE).set(heap.kept_free as f64);
    }
    if let Some(resident) = unidwm_core::memory::resident_bytes() {
        metrics::gauge!(RESIDENT).set(resident as f64);
    }
}

fn describe() {
    use metrics::{describe_counter, describe_gauge, describe_histogram, Unit};
    describe_counter!(REQUESTS, "Requests by endpoint and status code.");
    describe_histogram!(
        REQUEST_SECONDS,
        Unit::Seconds,
        "Time from request arrival to response, by endpoint."
    );
    describe_histogram!(
        QUEUE_SECONDS,
        Unit::Seconds,
        "Time requests wait for the engine."
    );
    describe_histogram!(
        STAGE_SECONDS,
        Unit::Seconds,
        "Time per stage: decode (images), inference (engine batch), encode (response)."
    );
    describe_gauge!(
        HEAP_IN_USE,
        Unit::Bytes,
        "Bytes the process holds in allocated heap blocks, over every arena (glibc malloc_info)."
    );
    describe_gauge!(
        HEAP_KEPT_FREE,
        Unit::Bytes,
        "Freed heap bytes the allocator keeps for reuse (resident, not leaked)."
    );
    describe_gauge!(
        RESIDENT,
        Unit::Bytes,
        "Resident memory of the process (/proc/self/statm), weights and code included."
    );
    describe_histogram!(BATCH_SIZE, "Requests per engine batch.");
    describe_counter!(BATCHES, "Engine batches run.");
    describe_gauge!(QUEUE_DEPTH, "Requests waiting for the engine.");
    describe_histogram!(
        STEP_SECONDS,
        Unit::Seconds,
        "Time per engine step, by step: encode (static and dynamic encoders), trajectory (one \
         trajectory-DiT Euler step), decode (reconstruct decoders), frame (one frame-DiT Euler \
         step or decoded frame of each predict)."
    );
    describe_histogram!(STEP_SIZE, "Requests sharing one engine step, by step.");
    describe_gauge!(
        QUEUED_WORK,
        "Work admitted and not yet answered, in --max-queued-work units."
    );
    describe_gauge!(IN_FLIGHT, "Inference requests being handled.");
    describe_counter!(
        DROPPED,
        "Queued requests dropped, by reason: timeout (answered 504) or client_left (the client \
         disconnected or gave up first)."
    );
    describe_counter!(REJECTED, "Requests refused because the queue was full.");
    describe_gauge!(MODEL_INFO, "The served model (value 1), with its labels.");
    describe_gauge!(SESSIONS_ACTIVE, "Open streaming driving sessions.");
    describe_counter!(
        SESSION_EVICTIONS,
        "Sessions ended by the server, by reason: ttl (idle past their TTL), closed (deleted, \
         stream or sequence ended), capacity (a new session refused at --max-sessions)."
    );
}

/// Structured logs on stderr; `RUST_LOG` filters (info by default).
pub fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    // Fails only if a subscriber is already set (a test harness): keep that one.
    let _ = match format {
        LogFormat::Json => builder.json().try_init(),
        LogFormat::Text => builder.try_init(),
    };
}
