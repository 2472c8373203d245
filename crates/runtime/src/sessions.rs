//! Streaming driving sessions: a car pushes one new frame and its ego status at a time and gets
//! a plan back. A session keeps, per frame of its window (the model's `history_frames`), the
//! frame's static tokens (the static encoder is per frame, so they never change), its ego
//! status and its size. Each push decodes and static-encodes only the new frame; the dynamic
//! encoder then runs over the window (its frame positions shift as the window slides) and the
//! trajectory DiT plans, exactly as a stateless plan of the same window would.
//!
//! The store lives beside the engine. Pushes to one session are answered in order (each holds
//! the session for its whole run); pushes to different sessions batch together in the static
//! encoder like stateless requests. HTTP (`/v1/sessions`), gRPC (`WorldModel/Drive`) and the Open
//! Inference Protocol's sequence extension all go through [`push`].

use std::collections::hash_map::RandomState;
use std::collections::{HashMap, VecDeque};
use std::hash::BuildHasher;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::engine::Engine;
use crate::error::{ErrorKind, RuntimeError};
use crate::input::validated;
use crate::metrics::{SESSIONS_ACTIVE, SESSION_EVICTIONS};
use crate::pipeline::{FrameGeometry, PlanResponse};
pub use crate::push::Include;
use crate::push::{PushRequest, WindowFrame};
use crate::request::{RawRequest, SessionFrameRequest};
use unidwm_core::domain::DrivingCommand;

/// Limits of the store (`--max-sessions`, `--session-ttl-s`).
#[derive(Clone, Copy, Debug)]
pub struct SessionSettings {
    pub max_sessions: usize,
    /// Idle time after which a session is evicted, unless it asks for its own.
    pub ttl: Duration,
}

/// Longest TTL a session may ask for.
pub const MAX_TTL: Duration = Duration::from_secs(3600);

/// Why a session ended (the `reason` label of `unidwm_session_evictions_total`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EndReason {
    Ttl,
    Closed,
}

impl EndReason {
    fn label(self) -> &'static str {
        match self {
            EndReason::Ttl => "ttl",
            EndReason::Closed => "closed",
        }
    }
}

/// One session's state.
pub struct Session {
    window: VecDeque<WindowFrame>,
    command: DrivingCommand,
    /// `(width, height)` of its first frame; every frame must match.
    frame_size: Option<(u32, u32)>,
    ttl: Duration,
    last_used: Instant,
}

impl Session {
    pub fn frames_in_window(&self) -> usize {
        self.window.len()
    }

    pub fn frame_size(&self) -> Option<(u32, u32)> {
        self.frame_size
    }

    pub fn expires_in(&self) -> Duration {
        self.ttl.saturating_sub(self.last_used.elapsed())
    }

    fn expired(&self) -> bool {
        self.last_used.elapsed() >= self.ttl
    }
}

type SessionRef = Arc<tokio::sync::Mutex<Session>>;

/// The sessions of a server.
pub struct Sessions {
    settings: SessionSettings,
    open: Mutex<HashMap<String, SessionRef>>,
    /// Keys of the id hash: random per process, so ids are not guessable.
    keys: RandomState,
    next: AtomicU64,
}

/// A new session's id and TTL.
pub struct Created {
    pub id: String,
    pub ttl: Duration,
}

impl Sessions {
    pub fn new(settings: SessionSettings) -> Self {
        Self {
            settings,
            open: Mutex::new(HashMap::new()),
            keys: RandomState::new(),
            next: AtomicU64::new(0),
        }
    }

    pub fn settings(&self) -> SessionSettings {
        self.settings
    }

    fn open(&self) -> std::sync::MutexGuard<'_, HashMap<String, SessionRef>> {
        // A panic while holding the map leaves it consistent (inserts and removes are atomic).
        self.open.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A new session with a fresh opaque id; 429 at `--max-sessions`.
    pub fn create(
        &self,
        command: DrivingCommand,
        ttl: Option<Duration>,
    ) -> Result<Created, RuntimeError> {
        let n = self.next.fetch_add(1, Ordering::Relaxed);
        let id = format!(
            "s{:016x}{:08x}",
            self.keys.hash_one((n, std::process::id(), Instant::now())),
            n as u32
        );
        self.create_with_id(id, command, ttl)
    }

    /// A session under a caller's id (OIP's `sequence_id`), replacing one with that id.
    pub fn create_with_id(
        &self,
        id: String,
        command: DrivingCommand,
        ttl: Option<Duration>,
    ) -> Result<Created, RuntimeError> {
        self.sweep();
        let ttl = ttl.unwrap_or(self.settings.ttl);
        let mut open = self.open();
        if !open.contains_key(&id) && open.len() >= self.settings.max_sessions {
            metrics::counter!(SESSION_EVICTIONS, "reason" => "capacity").increment(1);
            return Err(RuntimeError::new(
                ErrorKind::QueueFull,
                Some("session"),
                format!(
                    "{} sessions are open, the server's limit (--max-sessions); close one or retry later",
                    open.len()
                ),
            ));
        }
        let session = Session {
            window: VecDeque::new(),
            command,
            frame_size: None,
            ttl,
            last_used: Instant::now(),
        };
        open.insert(id.clone(), Arc::new(tokio::sync::Mutex::new(session)));
        metrics::gauge!(SESSIONS_ACTIVE).set(open.len() as f64);
        Ok(Created { id, ttl })
    }

    /// The open session `id`, or 404 (an expired one is evicted here).
    pub fn get(&self, id: &str) -> Result<SessionRef, RuntimeError> {
        self.sweep();
        self.open().get(id).cloned().ok_or_else(|| {
            RuntimeError::new(
                ErrorKind::NotFound,
                Some("session"),
                format!(
                    "no session `{}` (never opened, closed, or idle past its TTL)",
                    crate::request::quote(id)
                ),
            )
        })
    }

    /// Ends session `id`; false when there was none.
    pub fn remove(&self, id: &str, reason: EndReason) -> bool {
        let mut open = self.open();
        let removed = open.remove(id).is_some();
        if removed {
            metrics::counter!(SESSION_EVICTIONS, "reason" => reason.label()).increment(1);
            metrics::gauge!(SESSIONS_ACTIVE).set(open.len() as f64);
        }
        removed
    }

    /// Evicts the sessions idle past their TTL (a session busy with a push is never idle).
    pub fn sweep(&self) {
        let mut open = self.open();
        let before = open.len();
        open.retain(|_, s| s.try_lock().map_or(true, |s| !s.expired()));
        let evicted = before - open.len();
        if evicted > 0 {
            metrics::counter!(SESSION_EVICTIONS, "reason" => "ttl").increment(evicted as u64);
            metrics::gauge!(SESSIONS_ACTIVE).set(open.len() as f64);
        }
    }

    pub fn active(&self) -> usize {
        self.open().len()
    }
}

/// What a push answers.
pub struct Pushed {
    pub plan: PlanResponse,
    pub frames_in_window: usize,
    /// What the push asked to add, and [`Pushed::geometry`] holds.
    pub include: Include,
    pub geometry: Option<FrameGeometry>,
}

/// Pushes one frame into `session`: validates it through the request contract (as a
/// [`SessionFrameRequest`], with the session's command when the push names none), checks it
/// against the session's first frame's size, runs it on the engine with the window, and slides
/// the window. Holds the session for the whole push, so pushes to one session are answered in
/// order.
pub async fn push(
    engine: &Engine,
    session: &SessionRef,
    mut raw: RawRequest,
) -> Result<Pushed, RuntimeError> {
    let mut s = session.lock().await;
    if raw.command.as_deref().is_none_or(|c| c.trim().is_empty()) {
        raw.command = Some(s.command.name().to_string());
    }
    let request: SessionFrameRequest = validated(raw, engine.limits()).await?;
    let size = request.frame.source_size();
    match s.frame_size {
        Some(first) if first != size => {
            return Err(RuntimeError::unprocessable(
                "frame",
                format!(
                    "the session's frames are {}x{}, this one is {}x{} (width x height)",
                    first.0, first.1, size.0, size.1
                ),
            ))
        }
        _ => {}
    }
    let window = engine.info().history_frames;
    let keep = s.window.len().min(window - 1);
    let earlier: Vec<WindowFrame> = s
        .window
        .iter()
        .skip(s.window.len() - keep)
        .cloned()
        .collect();
    let command = request.frame.command();
    let include = request.include;
    let reply = engine
        .submit(PushRequest {
            frame: request.frame,
            window: earlier,
            sampling: request.sampling,
            include,
        })
        .await?;
    s.window.push_back(reply.frame);
    while s.window.len() > window {
        s.window.pop_front();
    }
    s.frame_size = Some(size);
    s.command = command;
    s.last_used = Instant::now();
    Ok(Pushed {
        plan: reply.plan,
        frames_in_window: s.window.len(),
        include,
        geometry: reply.geometry,
    })
}

/// A TTL in seconds from a request, checked.
pub fn ttl_from_secs(field: &str, secs: f64) -> Result<Duration, RuntimeError> {
    if !secs.is_finite() || secs <= 0.0 || secs > MAX_TTL.as_secs_f64() {
        return Err(RuntimeError::unprocessable(
            field,
            format!(
                "{field}: {secs} is not a TTL in (0, {}] seconds",
                MAX_TTL.as_secs()
            ),
        ));
    }
    Ok(Duration::from_secs_f64(secs))
}
