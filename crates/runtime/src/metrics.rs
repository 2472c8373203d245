//! The names of the Prometheus series the runtime records (the engine's queue, batches and
//! steps, request stages, sessions). The server's telemetry installs the recorder, describes
//! these beside its own series and serves them.

pub const QUEUE_SECONDS: &str = "unidwm_queue_wait_seconds";
pub const STAGE_SECONDS: &str = "unidwm_stage_duration_seconds";
pub const BATCH_SIZE: &str = "unidwm_batch_size";
pub const BATCHES: &str = "unidwm_engine_batches_total";
pub const QUEUE_DEPTH: &str = "unidwm_queue_depth";
pub const STEP_SECONDS: &str = "unidwm_engine_step_seconds";
pub const STEP_SIZE: &str = "unidwm_engine_step_requests";
pub const QUEUED_WORK: &str = "unidwm_queued_work_units";
pub const DROPPED: &str = "unidwm_dropped_requests_total";
pub const REJECTED: &str = "unidwm_rejected_requests_total";
pub const SESSIONS_ACTIVE: &str = "unidwm_sessions_active";
pub const SESSION_EVICTIONS: &str = "unidwm_session_evictions_total";
