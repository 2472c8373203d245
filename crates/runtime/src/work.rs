//! The engine's unit of work: a validated request of one task with the channel its answer
//! goes to, and what admission charges for it. Below the engine, the scheduler and the
//! sessions, which all hand work around.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

use tokio::sync::oneshot;

use crate::error::RuntimeError;
use crate::info::ModelInfo;
use crate::pipeline::{PlanResponse, PredictResponse, ReconstructResponse};
use crate::push::{Include, PushReply, PushRequest};
use crate::request::{History, PlanRequest, PredictRequest, ReconstructRequest};

pub type Reply<T> = oneshot::Sender<Result<T, RuntimeError>>;

/// A queued request and where its answer goes.
pub enum Work {
    Plan(PlanRequest, Reply<PlanResponse>),
    Reconstruct(ReconstructRequest, Reply<ReconstructResponse>),
    Predict(PredictRequest, Reply<PredictResponse>),
    /// One frame of a streaming session ([`crate::sessions`]).
    Push(PushRequest, Reply<PushReply>),
}

/// A request the engine runs, with the reply it answers.
pub trait Submit: Send + 'static {
    type Reply: Send + 'static;
    fn work(self, reply: Reply<Self::Reply>) -> Work;
    /// About how many forward passes of one frame through a DiT-sized network the request
    /// needs: a frame encoded, an Euler step, a frame decoded. What admission counts.
    fn cost(&self, info: &ModelInfo) -> u64;
}

/// Cost of encoding `frames` frames and sampling a trajectory in `steps` Euler steps.
pub(crate) fn plan_cost(frames: usize, steps: usize) -> u64 {
    (frames + steps) as u64
}

impl Submit for PlanRequest {
    type Reply = PlanResponse;
    fn work(self, reply: Reply<PlanResponse>) -> Work {
        Work::Plan(self, reply)
    }
    fn cost(&self, info: &ModelInfo) -> u64 {
        let steps = self.sampling.steps().unwrap_or(info.trajectory_steps);
        plan_cost(self.history.frames().len(), steps)
    }
}

impl Submit for ReconstructRequest {
    type Reply = ReconstructResponse;
    fn work(self, reply: Reply<ReconstructResponse>) -> Work {
        Work::Reconstruct(self, reply)
    }
    fn cost(&self, _: &ModelInfo) -> u64 {
        // Encoding and decoding each frame.
        2 * self.history.frames().len() as u64
    }
}

impl Submit for PredictRequest {
    type Reply = PredictResponse;
    fn work(self, reply: Reply<PredictResponse>) -> Work {
        Work::Predict(self, reply)
    }
    fn cost(&self, info: &ModelInfo) -> u64 {
        let steps = self.sampling.steps().unwrap_or(info.frame_steps);
        // Per generated frame: its Euler steps, its history's context and its decoders.
        plan_cost(self.history.frames().len(), info.trajectory_steps)
            + (self.horizon() * (steps + 2)) as u64
    }
}

impl Work {
    /// The task's name in metrics.
    pub(crate) fn task(&self) -> &'static str {
        match self {
            Work::Plan(..) => "plan",
            Work::Reconstruct(..) => "reconstruct",
            Work::Predict(..) => "predict",
            Work::Push(..) => "session_frame",
        }
    }

    pub(crate) fn history(&self) -> &History {
        match self {
            Work::Plan(r, _) => &r.history,
            Work::Reconstruct(r, _) => &r.history,
            Work::Predict(r, _) => &r.history,
            Work::Push(r, _) => &r.frame,
        }
    }

    /// The client has gone (disconnected or timed out): nobody would read the answer.
    pub(crate) fn abandoned(&self) -> bool {
        match self {
            Work::Plan(_, tx) => tx.is_closed(),
            Work::Reconstruct(_, tx) => tx.is_closed(),
            Work::Predict(_, tx) => tx.is_closed(),
            Work::Push(_, tx) => tx.is_closed(),
        }
    }

    /// Answers the request with an error.
    pub(crate) fn fail(self, error: RuntimeError) {
        match self {
            Work::Plan(_, tx) => drop(tx.send(Err(error))),
            Work::Reconstruct(_, tx) => drop(tx.send(Err(error))),
            Work::Predict(_, tx) => drop(tx.send(Err(error))),
            Work::Push(_, tx) => drop(tx.send(Err(error))),
        }
    }
}

impl Submit for PushRequest {
    type Reply = PushReply;
    fn work(self, reply: Reply<PushReply>) -> Work {
        Work::Push(self, reply)
    }
    fn cost(&self, info: &ModelInfo) -> u64 {
        let steps = self.sampling.steps().unwrap_or(info.trajectory_steps);
        // The dynamic encoder runs over the whole window; the geometry over one frame.
        plan_cost(self.window.len() + 1, steps)
            + u64::from(!matches!(self.include, Include::Nothing))
    }
}

/// A request's share of the work budget, given back when the request leaves the engine
/// (answered, dropped or never run).
pub(crate) struct Admission {
    pub(crate) cost: u64,
    /// The engine's count of admitted work not yet answered.
    pub(crate) queued_work: Arc<AtomicU64>,
}

impl Drop for Admission {
    fn drop(&mut self) {
        self.queued_work.fetch_sub(self.cost, Ordering::SeqCst);
    }
}

pub(crate) struct Job {
    pub(crate) work: Work,
    pub(crate) enqueued: Instant,
    pub(crate) admission: Admission,
}

impl Job {
    /// The work, its cost given back first, so that whoever reads the answer sees the budget
    /// already free.
    pub(crate) fn release(self) -> Work {
        drop(self.admission);
        self.work
    }
}
