//! The model in this process as a closed-loop planner, through the same streaming sessions the
//! server runs: the runtime's session store and engine, and [`push`], which every transport
//! calls. Each episode opens a session of its own on one loaded model.

use std::thread::JoinHandle;
use std::time::Duration;

use candle_core::Device;

use super::{ego_status, observed_frame, plan_of, MODEL_PLANNER};
use crate::embedded::{load_model, EMBEDDED_PRESET};
use unidwm_core::domain::{DrivingCommand, EgoInput};
use unidwm_core::error::{Error, Result};
use unidwm_eval::closed_loop::{Observation, Plan, Planner};
use unidwm_kernels::precision::Compute;
use unidwm_runtime::engine::{Engine, EngineSettings, ModelInfo};
use unidwm_runtime::pipeline::Pipeline;
use unidwm_runtime::request::{
    RawEgo, RawFrame, RawRequest, DEFAULT_MAX_ANSWER_PIXELS, DEFAULT_MAX_IMAGE_PIXELS,
};
use unidwm_runtime::sessions::{push, SessionSettings, Sessions, MAX_TTL};

/// The engine's settings for one car: the server's defaults, with a timeout no plan reaches.
fn engine_settings() -> EngineSettings {
    EngineSettings {
        max_image_pixels: DEFAULT_MAX_IMAGE_PIXELS,
        max_answer_pixels: DEFAULT_MAX_ANSWER_PIXELS,
        max_batch_items: 16,
        max_batch: 8,
        batch_window: Duration::ZERO,
        queue_size: 64,
        max_queued_work: 16384,
        timeout: Duration::from_secs(600),
    }
}

/// A loaded model with its engine running, and a session store beside it.
pub struct InProcessModel {
    /// Sessions' pushes are async (they await the engine); one thread drives them.
    runtime: tokio::runtime::Runtime,
    engine: Engine,
    worker: Option<JoinHandle<()>>,
    sessions: Sessions,
}

impl InProcessModel {
    /// Loads the model of `dir` (the embedded default when `None`) and starts its engine.
    pub fn load(dir: Option<&std::path::Path>, compute: Compute) -> Result<Self> {
        let model = load_model(dir, &Device::Cpu, compute)?;
        let pipeline = Pipeline::new(model);
        let (preset, source) = match dir {
            Some(d) => (pipeline.config().preset.clone(), d.display().to_string()),
            None => (EMBEDDED_PRESET.to_string(), "embedded".to_string()),
        };
        let info = ModelInfo::of(&pipeline, &preset, &source);
        let (engine, worker) = Engine::start(pipeline, info, engine_settings())
            .map_err(|e| Error::internal(format!("could not start the engine thread: {e}")))?;
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| Error::internal(format!("could not start the async runtime: {e}")))?;
        let sessions = Sessions::new(SessionSettings {
            max_sessions: 4,
            ttl: MAX_TTL,
        });
        Ok(Self {
            runtime,
            engine,
            worker: Some(worker),
            sessions,
        })
    }

    /// A planner on a fresh session of this model.
    pub fn planner(&self) -> Result<ModelPlanner<'_>> {
        ModelPlanner::on_sessions(&self.engine, &self.sessions, Waiter::Runtime(&self.runtime))
    }
}

impl Drop for InProcessModel {
    fn drop(&mut self) {
        self.engine.close();
        if let Some(worker) = self.worker.take() {
            let _ = worker.join();
        }
    }
}

/// How a planner, which is synchronous, waits for its session's pushes (which are async).
pub enum Waiter<'a> {
    /// A runtime of its own (current-thread), driven by the planner's calls.
    Runtime(&'a tokio::runtime::Runtime),
    /// A multi-thread runtime (the server's), from a thread outside it (a blocking task's).
    Handle(tokio::runtime::Handle),
}

impl Waiter<'_> {
    fn block_on<F: std::future::Future>(&self, future: F) -> F::Output {
        match self {
            Waiter::Runtime(runtime) => runtime.block_on(future),
            Waiter::Handle(handle) => handle.block_on(future),
        }
    }
}

/// One episode's session: on an [`InProcessModel`], or on a running server's own engine and
/// session store (its `/v1/drive` route).
pub struct ModelPlanner<'a> {
    engine: &'a Engine,
    sessions: &'a Sessions,
    waiter: Waiter<'a>,
    session_id: String,
}

impl<'a> ModelPlanner<'a> {
    /// A planner on a fresh session of `sessions`, whose pushes run on `engine`.
    pub fn on_sessions(
        engine: &'a Engine,
        sessions: &'a Sessions,
        waiter: Waiter<'a>,
    ) -> Result<Self> {
        let created = sessions
            .create(DrivingCommand::Unknown, None)
            .map_err(|e| Error::internal(format!("closed loop: no session: {}", e.message)))?;
        Ok(Self {
            engine,
            sessions,
            waiter,
            session_id: created.id,
        })
    }
}

impl Planner for ModelPlanner<'_> {
    fn name(&self) -> String {
        MODEL_PLANNER.into()
    }

    fn needs_frames(&self) -> bool {
        true
    }

    fn plan(&mut self, observation: &Observation<'_>) -> Result<Plan> {
        let raw = RawRequest {
            frames: vec![RawFrame::Decoded(observed_frame(observation)?.clone())],
            ego: RawEgo::Given(EgoInput::One(ego_status(observation))),
            command: Some(observation.command.name().to_string()),
            options: Default::default(),
        };
        let session = self.sessions.get(&self.session_id).map_err(session_error)?;
        let pushed = self
            .waiter
            .block_on(push(self.engine, &session, raw))
            .map_err(session_error)?;
        plan_of(&pushed.plan.trajectory.poses)
    }
}

impl Drop for ModelPlanner<'_> {
    fn drop(&mut self) {
        self.sessions.remove(
            &self.session_id,
            unidwm_runtime::sessions::EndReason::Closed,
        );
    }
}

fn session_error(e: unidwm_runtime::error::RuntimeError) -> Error {
    Error::internal(format!(
        "closed loop: the session push failed: {}",
        e.message
    ))
}
