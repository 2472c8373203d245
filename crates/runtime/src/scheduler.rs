//! What the engine's worker runs: requests in flight, each advanced one stage at a time, with
//! the same stage of every request that has reached it run as one batched forward pass.
//!
//! A request's stages are its static and dynamic encoders, then its trajectory DiT's Euler
//! steps (plan, predict), its decoders (reconstruct), and a predict's frame-DiT Euler steps
//! and decoded frames. One [`InFlight::step`] runs one stage for everyone waiting on it, so a
//! long predict yields to new work after every Euler step or decoded frame, and requests that
//! arrive while others run join them at their next step (continuous batching).
//!
//! Cheap stages (trajectory steps, encoding, reconstruct decoders) go first, so a plan behind
//! long predicts waits for about one frame-DiT step; a frame step and a decoder step still run
//! at least every [`FRAME_STEP_EVERY`] steps while their work waits, so a stream of plans
//! cannot starve a predict or a reconstruct.
//!
//! Batching never changes an answer: every batched kernel computes each request's rows as it
//! would alone (see `ops::linear`'s padding and the bf16 kernel's edge blocks), which
//! `tests/engine_inprocess.rs` checks bit for bit against the serial pipeline.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::Instant;

use candle_core::Tensor;

use crate::error::RuntimeError;
use crate::pipeline::{
    EncodedHistory, FrameGeometry, Pipeline, PlanResponse, PredictResponse, RgbFrame, Rollout,
    Trajectory, TrajectorySampler,
};
use crate::push::PushReply;
use crate::request::History;
use unidwm_core::error::panic_message;

use crate::work::{Job, Reply, Work};

/// A frame-DiT step, and a decoder step, runs at least once every this many steps while its
/// work waits.
pub const FRAME_STEP_EVERY: usize = 16;

/// Runs model code, turning its errors and panics into API errors. A panic answers 500 with a
/// generic message (the detail goes to the log) and leaves the engine running.
pub fn guarded<T>(f: impl FnOnce() -> unidwm_core::Result<T>) -> Result<T, RuntimeError> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(result) => result.map_err(RuntimeError::from_library),
        Err(panic) => {
            tracing::error!("the model panicked: {}", panic_message(panic.as_ref()));
            Err(RuntimeError::internal("the model failed on this request"))
        }
    }
}

/// Where a request in flight stands.
enum Stage {
    /// Waiting for the static and dynamic encoders.
    Encode,
    /// A plan's trajectory DiT.
    Plan(TrajectorySampler),
    /// A reconstruct, waiting for its decoders.
    Reconstruct(EncodedHistory),
    /// A predict's own plan.
    PredictPlan(EncodedHistory, TrajectorySampler),
    /// A predict's frame DiT.
    PredictFrames(EncodedHistory, Trajectory, Rollout),
    /// A predict's generated frames being decoded, one per step.
    PredictDecode(PredictDecode),
}

struct PredictDecode {
    encoded: EncodedHistory,
    trajectory: Trajectory,
    latents: Vec<Tensor>,
    decoded: Vec<(RgbFrame, FrameGeometry)>,
}

/// Which stage a step runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum StepKind {
    Encode,
    Trajectory,
    Decode,
    Frame,
}

impl StepKind {
    fn name(self) -> &'static str {
        match self {
            StepKind::Encode => "encode",
            StepKind::Trajectory => "trajectory",
            StepKind::Decode => "decode",
            StepKind::Frame => "frame",
        }
    }
}

impl Stage {
    fn kind(&self) -> StepKind {
        match self {
            Stage::Encode => StepKind::Encode,
            Stage::Plan(_) | Stage::PredictPlan(..) => StepKind::Trajectory,
            Stage::Reconstruct(_) => StepKind::Decode,
            Stage::PredictFrames(..) | Stage::PredictDecode(_) => StepKind::Frame,
        }
    }
}

/// A request in flight.
pub struct Active {
    pub job: Job,
    /// When its first stage ran.
    pub started: Instant,
    stage: Stage,
}

/// A request answered by a step: whether it succeeded, when it was started, and its answer,
/// which the engine sends once it has counted the step, so a client that reads the metrics or
/// statistics after its answer finds its request counted.
pub struct Finished {
    pub ok: bool,
    pub enqueued: Instant,
    pub started: Instant,
    pub task: &'static str,
    answer: Box<dyn FnOnce()>,
}

impl Finished {
    fn of(job: &Job, started: Instant, ok: bool, answer: Box<dyn FnOnce()>) -> Self {
        Self {
            ok,
            enqueued: job.enqueued,
            started,
            task: job.work.task(),
            answer,
        }
    }

    /// Sends the answer to the waiting client.
    pub fn answer(self) {
        (self.answer)()
    }
}

/// What one step did: which step it was and for how many requests, the requests it encoded
/// (a new batch) and those it answered.
#[derive(Default)]
pub struct StepReport {
    /// `encode`, `trajectory`, `decode` or `frame`; empty when nothing ran.
    pub step: &'static str,
    pub size: usize,
    pub encoded: Vec<&'static str>,
    pub finished: Vec<Finished>,
}

/// The requests in flight, in arrival order.
#[derive(Default)]
pub struct InFlight {
    active: Vec<Active>,
    /// Steps since the last frame-DiT step, and since the last decoder step.
    since_frame_step: usize,
    since_decode_step: usize,
}

impl InFlight {
    pub fn is_empty(&self) -> bool {
        self.active.is_empty()
    }

    /// Requests not yet encoded.
    pub fn waiting(&self) -> usize {
        self.active
            .iter()
            .filter(|a| a.stage.kind() == StepKind::Encode)
            .count()
    }

    pub fn admit(&mut self, job: Job) {
        self.active.push(Active {
            job,
            started: Instant::now(),
            stage: Stage::Encode,
        });
    }

    /// Removes the requests whose client has gone (disconnected or timed out); their work stops
    /// here, at a step boundary.
    pub fn take_abandoned(&mut self) -> Vec<Active> {
        let (gone, kept) = std::mem::take(&mut self.active)
            .into_iter()
            .partition(|a| a.job.work.abandoned());
        self.active = kept;
        gone
    }

    /// Runs one stage for every request waiting on it (up to `max_batch` new requests for the
    /// encoders), answering those that finish.
    pub fn step(&mut self, pipeline: &Pipeline, max_batch: usize) -> StepReport {
        let Some(kind) = self.next_kind() else {
            return StepReport::default();
        };
        let restart =
            |since: &mut usize, of: StepKind| *since = if kind == of { 0 } else { *since + 1 };
        restart(&mut self.since_frame_step, StepKind::Frame);
        restart(&mut self.since_decode_step, StepKind::Decode);
        let (mut chosen, rest): (Vec<Active>, Vec<Active>) = std::mem::take(&mut self.active)
            .into_iter()
            .partition(|a| a.stage.kind() == kind);
        self.active = rest;
        let mut report = StepReport {
            step: kind.name(),
            ..StepReport::default()
        };
        if kind == StepKind::Encode {
            if chosen.len() > max_batch {
                // Later arrivals wait for the next encoder batch, ahead of everything else.
                let later = chosen.split_off(max_batch);
                self.active.splice(0..0, later);
            }
            let now = Instant::now();
            for a in &mut chosen {
                a.started = now;
            }
        }
        report.size = chosen.len();
        let advanced = match kind {
            StepKind::Encode => {
                report.encoded = chosen.iter().map(|a| a.job.work.task()).collect();
                encode(pipeline, chosen)
            }
            StepKind::Trajectory => trajectory_step(pipeline, chosen),
            StepKind::Decode => reconstruct(pipeline, chosen),
            StepKind::Frame => frame_step(pipeline, chosen),
        };
        for outcome in advanced {
            match outcome {
                Outcome::Continue(a) => self.active.push(*a),
                Outcome::Finished(f) => report.finished.push(f),
            }
        }
        report
    }

    /// The stage every request waiting on it runs next ([`next_kind`]).
    fn next_kind(&self) -> Option<StepKind> {
        let has = |k: StepKind| self.active.iter().any(|a| a.stage.kind() == k);
        next_kind(has, self.since_frame_step, self.since_decode_step)
    }
}

/// Cheap stages first (`has` says which have work), except that frame or decoder work that
/// has waited [`FRAME_STEP_EVERY`] steps goes next, frames first, so a stream of plans starves
/// neither a predict nor a reconstruct. Trajectory steps go before the encoders: requests that
/// arrive meanwhile gather into one encoder batch instead of paying for an encoder pass each.
fn next_kind(
    has: impl Fn(StepKind) -> bool,
    since_frame_step: usize,
    since_decode_step: usize,
) -> Option<StepKind> {
    let starved = [
        (StepKind::Frame, since_frame_step),
        (StepKind::Decode, since_decode_step),
    ];
    if let Some((kind, _)) = starved
        .into_iter()
        .find(|&(k, since)| has(k) && since >= FRAME_STEP_EVERY)
    {
        return Some(kind);
    }
    [
        StepKind::Trajectory,
        StepKind::Encode,
        StepKind::Decode,
        StepKind::Frame,
    ]
    .into_iter()
    .find(|&k| has(k))
}

enum Outcome {
    /// Boxed: most outcomes of a step continue, and an `Active` is large.
    Continue(Box<Active>),
    Finished(Finished),
}

/// Moves a request on to `stage`, or answers it with the error that stopped it.
fn advance(mut active: Active, stage: Result<Stage, RuntimeError>) -> Outcome {
    match stage {
        Ok(stage) => {
            active.stage = stage;
            Outcome::Continue(Box::new(active))
        }
        Err(e) => fail(active, e),
    }
}

/// Answers a request with an error.
fn fail(active: Active, error: RuntimeError) -> Outcome {
    let Active { job, started, .. } = active;
    let head = Finished::of(&job, started, false, Box::new(|| ()));
    let work = job.release();
    Outcome::Finished(Finished {
        answer: Box::new(move || work.fail(error)),
        ..head
    })
}

/// Runs `batched` over all items; if it fails, over each item alone, so one bad request fails
/// alone. Returns each item's result.
fn each_or_batched<T, R>(
    items: &mut [T],
    batched: impl Fn(&mut [&mut T]) -> unidwm_core::Result<Vec<R>>,
) -> Vec<Result<R, RuntimeError>> {
    let mut all: Vec<&mut T> = items.iter_mut().collect();
    if all.len() > 1 {
        if let Ok(results) = guarded(|| batched(&mut all)) {
            return results.into_iter().map(Ok).collect();
        }
    }
    all.into_iter()
        .map(|item| guarded(|| batched(&mut [item])).map(|mut r| r.remove(0)))
        .collect()
}

/// The static encoder over every request's frames at once, then the dynamic encoder over
/// each group of histories of the same length.
fn encode(pipeline: &Pipeline, chosen: Vec<Active>) -> Vec<Outcome> {
    let frame_sets: Vec<&[unidwm_models::image_input::ModelFrame]> = chosen
        .iter()
        .map(|a| a.job.work.history().frames())
        .collect();
    // If the joint pass fails, each request encodes alone, so one bad request fails alone.
    let joint = if chosen.len() > 1 {
        guarded(|| pipeline.static_tokens_batch(&frame_sets)).ok()
    } else {
        None
    };
    let tokens: Vec<Result<Tensor, RuntimeError>> = match joint {
        Some(tokens) => tokens.into_iter().map(Ok).collect(),
        None => frame_sets
            .iter()
            .map(|frames| guarded(|| pipeline.static_tokens(frames)))
            .collect(),
    };
    let mut outcomes = Vec::with_capacity(chosen.len());
    // (request, its static tokens) of the histories that go on to the dynamic encoder.
    let mut to_encode: Vec<(Active, Tensor)> = Vec::new();
    for (active, tokens) in chosen.into_iter().zip(tokens) {
        match (tokens, &active.job.work) {
            (Err(e), _) => outcomes.push(fail(active, e)),
            (Ok(t), Work::Push(..)) => outcomes.push(push(pipeline, active, &t)),
            (Ok(t), _) => to_encode.push((active, t)),
        }
    }
    let mut lengths: Vec<usize> = to_encode
        .iter()
        .map(|(a, _)| a.job.work.history().frames().len())
        .collect();
    lengths.sort_unstable();
    lengths.dedup();
    for n in lengths {
        let (mut group, rest): (Vec<_>, Vec<_>) = to_encode
            .into_iter()
            .partition(|(a, _)| a.job.work.history().frames().len() == n);
        to_encode = rest;
        let encoded = each_or_batched(&mut group, |items| {
            let pairs: Vec<(&History, &Tensor)> = items
                .iter()
                .map(|(a, t)| (a.job.work.history(), t))
                .collect();
            pipeline.encode_tokens_batch(&pairs)
        });
        for ((active, _), enc) in group.into_iter().zip(encoded) {
            let stage =
                enc.and_then(|enc| guarded(|| after_encode(pipeline, &active.job.work, enc)));
            outcomes.push(advance(active, stage));
        }
    }
    outcomes
}

/// A request's stage after its encoders.
fn after_encode(
    pipeline: &Pipeline,
    work: &Work,
    enc: EncodedHistory,
) -> unidwm_core::Result<Stage> {
    Ok(match work {
        Work::Plan(r, _) => Stage::Plan(pipeline.start_trajectory(&enc, &r.sampling)?),
        Work::Reconstruct(..) => Stage::Reconstruct(enc),
        Work::Predict(r, _) => {
            let sampler = pipeline.start_trajectory(&enc, &Pipeline::predict_plan_sampling(r)?)?;
            Stage::PredictPlan(enc, sampler)
        }
        Work::Push(..) => {
            return Err(unidwm_core::Error::internal(
                "a session frame has no stage after its encoders",
            ))
        }
    })
}

/// A session frame, start to finish (it is one frame: as cheap as an encoder batch).
fn push(pipeline: &Pipeline, active: Active, tokens: &Tensor) -> Outcome {
    let result: Result<PushReply, RuntimeError> = match &active.job.work {
        Work::Push(r, _) => guarded(|| r.run(pipeline, Some(tokens))),
        _ => Err(RuntimeError::internal("a session step on another task")),
    };
    finish(active, |work| match work {
        Work::Push(_, tx) => Some((result, tx)),
        _ => None,
    })
}

/// One Euler step of every trajectory being sampled.
fn trajectory_step(pipeline: &Pipeline, mut chosen: Vec<Active>) -> Vec<Outcome> {
    let stepped = each_or_batched(&mut chosen, |items| {
        let mut samplers: Vec<&mut TrajectorySampler> = items
            .iter_mut()
            .map(|a| match &mut a.stage {
                Stage::Plan(s) | Stage::PredictPlan(_, s) => s,
                _ => unreachable!("trajectory steps run on trajectory stages"),
            })
            .collect();
        pipeline.trajectory_steps(&mut samplers)?;
        Ok(vec![(); samplers.len()])
    });
    chosen
        .into_iter()
        .zip(stepped)
        .map(|(active, stepped)| match stepped {
            Err(e) => fail(active, e),
            Ok(()) => after_trajectory_step(pipeline, active),
        })
        .collect()
}

fn after_trajectory_step(pipeline: &Pipeline, mut active: Active) -> Outcome {
    let done = match &active.stage {
        Stage::Plan(s) | Stage::PredictPlan(_, s) => s.done(),
        _ => false,
    };
    if !done {
        return Outcome::Continue(Box::new(active));
    }
    match std::mem::replace(&mut active.stage, Stage::Encode) {
        Stage::Plan(sampler) => {
            let result = guarded(|| pipeline.finish_trajectory(sampler))
                .map(|trajectory| PlanResponse { trajectory });
            finish(active, |work| match work {
                Work::Plan(_, tx) => Some((result, tx)),
                _ => None,
            })
        }
        Stage::PredictPlan(enc, sampler) => {
            let stage = guarded(|| {
                let trajectory = pipeline.finish_trajectory(sampler)?;
                let Work::Predict(r, _) = &active.job.work else {
                    return Err(unidwm_core::Error::internal(
                        "a predict stage on another task",
                    ));
                };
                let rollout =
                    pipeline.start_rollout(&enc.latent, &enc.command, r.horizon(), &r.sampling)?;
                Ok(Stage::PredictFrames(enc, trajectory, rollout))
            });
            advance(active, stage)
        }
        _ => unreachable!("checked above"),
    }
}

/// The decoders of every reconstruct waiting, the geometry decoder over all their frames.
fn reconstruct(pipeline: &Pipeline, mut chosen: Vec<Active>) -> Vec<Outcome> {
    let results = each_or_batched(&mut chosen, |items| {
        let encoded: Vec<&EncodedHistory> = items
            .iter()
            .map(|a| match &a.stage {
                Stage::Reconstruct(enc) => enc,
                _ => unreachable!("decoders run on reconstruct stages"),
            })
            .collect();
        pipeline.reconstruct_encoded_batch(&encoded)
    });
    chosen
        .into_iter()
        .zip(results)
        .map(|(active, result)| {
            finish(active, |work| match work {
                Work::Reconstruct(_, tx) => Some((result, tx)),
                _ => None,
            })
        })
        .collect()
}

/// One frame-DiT step of every predict generating frames (batched), and one decoded frame of
/// every predict decoding.
fn frame_step(pipeline: &Pipeline, chosen: Vec<Active>) -> Vec<Outcome> {
    let (mut rolling, decoding): (Vec<Active>, Vec<Active>) = chosen
        .into_iter()
        .partition(|a| matches!(a.stage, Stage::PredictFrames(..)));
    let stepped = each_or_batched(&mut rolling, |items| {
        let mut rollouts: Vec<&mut Rollout> = items
            .iter_mut()
            .map(|a| match &mut a.stage {
                Stage::PredictFrames(_, _, r) => r,
                _ => unreachable!("partitioned above"),
            })
            .collect();
        pipeline.rollout_steps(&mut rollouts)?;
        Ok(vec![(); rollouts.len()])
    });
    let mut outcomes: Vec<Outcome> = rolling
        .into_iter()
        .zip(stepped)
        .map(|(mut active, stepped)| match stepped {
            Err(e) => fail(active, e),
            Ok(()) => {
                let done = matches!(&active.stage, Stage::PredictFrames(_, _, r) if r.done());
                if done {
                    let Stage::PredictFrames(encoded, trajectory, rollout) =
                        std::mem::replace(&mut active.stage, Stage::Encode)
                    else {
                        unreachable!("checked above")
                    };
                    let latents = rollout.into_generated();
                    active.stage = Stage::PredictDecode(PredictDecode {
                        encoded,
                        trajectory,
                        decoded: Vec::with_capacity(latents.len()),
                        latents,
                    });
                }
                Outcome::Continue(Box::new(active))
            }
        })
        .collect();
    outcomes.extend(decoding.into_iter().map(|a| decode_step(pipeline, a)));
    outcomes
}

/// Decodes a predict's next generated frame; answers it after the last.
fn decode_step(pipeline: &Pipeline, mut active: Active) -> Outcome {
    let Stage::PredictDecode(d) = &mut active.stage else {
        unreachable!("decode steps run on decoding predicts")
    };
    let k = d.decoded.len();
    match guarded(|| pipeline.decode_generated(&d.latents[k])) {
        Err(e) => return fail(active, e),
        Ok(frame) => d.decoded.push(frame),
    }
    if d.decoded.len() < d.latents.len() {
        return Outcome::Continue(Box::new(active));
    }
    let Stage::PredictDecode(d) = std::mem::replace(&mut active.stage, Stage::Encode) else {
        unreachable!("checked above")
    };
    let Work::Predict(request, _) = &active.job.work else {
        unreachable!("decode steps run on predicts")
    };
    let render = request.render;
    let result: Result<PredictResponse, RuntimeError> =
        guarded(|| pipeline.predicted(&d.encoded, render, d.trajectory, &d.latents, d.decoded));
    finish(active, |work| match work {
        Work::Predict(_, tx) => Some((result, tx)),
        _ => None,
    })
}

/// Answers a request with `result` through the reply `pick` finds in its work.
fn finish<T: 'static>(
    active: Active,
    pick: impl FnOnce(Work) -> Option<(Result<T, RuntimeError>, Reply<T>)>,
) -> Outcome {
    let Active { job, started, .. } = active;
    let head = Finished::of(&job, started, false, Box::new(|| ()));
    match pick(job.release()) {
        Some((result, tx)) => Outcome::Finished(Finished {
            ok: result.is_ok(),
            answer: Box::new(move || drop(tx.send(result))),
            ..head
        }),
        // Unreachable by construction; the dropped reply answers 503.
        None => {
            tracing::error!("a {} request reached another task's stage", head.task);
            Outcome::Finished(head)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The next stage when `waiting` have work.
    fn next(waiting: &[StepKind], since_frame: usize, since_decode: usize) -> Option<StepKind> {
        next_kind(|k| waiting.contains(&k), since_frame, since_decode)
    }

    #[test]
    fn cheap_stages_go_first_until_frames_or_decoders_have_waited_their_turn() {
        use StepKind::*;
        let all = [Frame, Decode, Encode, Trajectory];
        assert_eq!(next(&all, 0, 0), Some(Trajectory));
        assert_eq!(next(&[Frame, Decode, Encode], 0, 0), Some(Encode));
        assert_eq!(next(&[Frame, Decode], 0, 0), Some(Decode));
        assert_eq!(next(&[], 99, 99), None);
        // A stream of plans: trajectory work always waits, yet the others get their turn.
        assert_eq!(next(&all, FRAME_STEP_EVERY, 0), Some(Frame));
        assert_eq!(next(&all, 0, FRAME_STEP_EVERY), Some(Decode));
        assert_eq!(next(&all, FRAME_STEP_EVERY, FRAME_STEP_EVERY), Some(Frame));
        assert_eq!(
            next(
                &[Trajectory, Decode],
                FRAME_STEP_EVERY,
                FRAME_STEP_EVERY - 1
            ),
            Some(Trajectory)
        );
    }
}
