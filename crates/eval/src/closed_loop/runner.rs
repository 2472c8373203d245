//! The closed loop: the planner plans every 0.5 s from what the ego sees where it actually is,
//! the car follows each plan for 0.5 s, and every state is checked for the events that end the
//! episode; then the drive is scored ([`super::scores`]).

use serde::Serialize;

use super::collision::CollisionRecord;
use super::scores::{score_episode, scored_state, ClosedLoopScores, EpisodeEnd, SafetyMonitor};
use super::{Observation, Plan, Planner};
use crate::footprints::ego_center;
use unidwm_core::error::{Error, Result};
use unidwm_sim::{track, CarState, Episode, SimOptions, DT, EPISODE_SECONDS, SIM_CAR};

/// Plans come every this many seconds, and are followed for as long.
pub const PLAN_STEP_S: f64 = 0.5;
/// A plan's poses are this many seconds apart.
pub const PLAN_INTERVAL_S: f64 = 0.5;
/// Warm-up frames before the start: the history the expert drives (at -1.5, -1.0, -0.5 s).
const WARMUP_FRAMES: usize = 3;

/// How an episode runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeOptions {
    /// Plans (of [`PLAN_STEP_S`] each); 40 is 20 s.
    pub steps: usize,
    /// The camera frames planners read: by default what the model is served (`unidwm sim`'s
    /// frames, twice its 64 x 112 input, anti-aliased).
    pub camera: SimOptions,
}

impl Default for EpisodeOptions {
    fn default() -> Self {
        Self {
            steps: (EPISODE_SECONDS / PLAN_STEP_S).round() as usize,
            camera: SimOptions {
                height: 128,
                width: 224,
                supersample: 2,
                command: None,
            },
        }
    }
}

/// One plan of the loop.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepRecord {
    /// Seconds since the start.
    pub t: f64,
    /// The ego's pose (episode frame) and speed when it planned.
    pub pose: [f64; 3],
    pub speed: f64,
    pub command: &'static str,
    /// In the ego frame of `pose`.
    pub plan: Plan,
    /// Progress along the route (m) and the speed limit there (m/s).
    pub progress_m: f64,
    pub speed_limit: f64,
}

/// Everything an episode did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeRecord {
    pub seed: u64,
    pub planner: String,
    pub end: EpisodeEnd,
    /// Seconds driven.
    pub duration_s: f64,
    /// Seconds between `poses` (the car's simulation step).
    pub interval_s: f64,
    /// The ego's rear-axle pose `[x, y, heading]` in the episode frame (the expert's ego frame
    /// at t = 0) at every simulated step from t = 0, and its speed.
    pub poses: Vec<[f64; 3]>,
    pub speeds: Vec<f64>,
    pub steps: Vec<StepRecord>,
    pub scores: ClosedLoopScores,
    /// The at-fault collision that ended the episode, if one did.
    pub collision: Option<CollisionRecord>,
}

fn check_plan(plan: &Plan, planner: &str) -> Result<()> {
    if plan.iter().flatten().any(|v| !v.is_finite()) {
        return Err(Error::internal(format!(
            "closed loop: the {planner} planner's plan is not finite: {plan:?}"
        )));
    }
    Ok(())
}

/// What the planner is given of a car state at time `t`; renders the frame when it asks.
fn observe(
    episode: &Episode,
    planner: &dyn Planner,
    car: &CarState,
    t: f64,
    camera: &SimOptions,
) -> Result<(Option<image::RgbImage>, Observation<'static>)> {
    let frame = if planner.needs_frames() {
        Some(episode.render(car.pose(), t, camera)?)
    } else {
        None
    };
    let progress = episode.progress(ego_center(car.pose()));
    let observation = Observation {
        time_s: t,
        frame: None,
        ego: car.ego_status(),
        command: episode.command(progress),
        pose: car.pose(),
        warmup: t < 0.0,
    };
    Ok((frame, observation))
}

/// The planner's plan at a car state.
fn plan_at(
    episode: &Episode,
    planner: &mut dyn Planner,
    car: &CarState,
    t: f64,
    camera: &SimOptions,
) -> Result<(Plan, Observation<'static>)> {
    let (frame, observation) = observe(episode, planner, car, t, camera)?;
    let plan = planner.plan(&Observation {
        frame: frame.as_ref(),
        ..observation
    })?;
    check_plan(&plan, &planner.name())?;
    Ok((plan, observation))
}

/// Runs one episode of `planner` (which starts fresh: its first frames are the warm-up).
pub fn run_episode(
    episode: &Episode,
    planner: &mut dyn Planner,
    opts: &EpisodeOptions,
) -> Result<EpisodeRecord> {
    let mut run = EpisodeRun::start(episode, planner, opts)?;
    while run.step(planner)? {}
    run.record(planner)
}

/// An episode as it runs, one plan at a time: what a live view follows
/// ([`EpisodeRun::step`], then [`EpisodeRun::record`] of the drive so far).
pub struct EpisodeRun<'a> {
    episode: &'a Episode,
    opts: EpisodeOptions,
    /// Every simulated state from t = 0.
    cars: Vec<CarState>,
    monitor: SafetyMonitor,
    steps: Vec<StepRecord>,
    end: EpisodeEnd,
}

/// Simulated steps between two scored states (the PDM score's 0.1 s).
fn per_score() -> usize {
    (crate::states::INTERVAL_S / DT).round() as usize
}

impl<'a> EpisodeRun<'a> {
    /// Checks the options and feeds `planner` the warm-up frames (the expert's history).
    pub fn start(
        episode: &'a Episode,
        planner: &mut dyn Planner,
        opts: &EpisodeOptions,
    ) -> Result<Self> {
        let nominal_s = opts.steps as f64 * PLAN_STEP_S;
        if opts.steps == 0 || nominal_s > EPISODE_SECONDS + 1e-9 {
            return Err(Error::invalid(format!(
                "closed loop: {} steps of {PLAN_STEP_S} s; an episode is 1 to {} steps",
                opts.steps,
                (EPISODE_SECONDS / PLAN_STEP_S).round()
            )));
        }
        opts.camera.validate()?;
        for f in 0..WARMUP_FRAMES {
            let t = -PLAN_STEP_S * (WARMUP_FRAMES - f) as f64;
            plan_at(episode, planner, &episode.expert(t)?, t, &opts.camera)?;
        }
        let start = episode.start();
        Ok(Self {
            episode,
            opts: *opts,
            cars: vec![start],
            monitor: SafetyMonitor::new(episode, &scored_state(&start)),
            steps: Vec::with_capacity(opts.steps),
            end: EpisodeEnd::Completed,
        })
    }

    /// Whether the episode goes on: not ended, and plans left.
    pub fn running(&self) -> bool {
        self.end == EpisodeEnd::Completed && self.steps.len() < self.opts.steps
    }

    /// One plan and its 0.5 s of driving, each state checked; returns [`EpisodeRun::running`].
    pub fn step(&mut self, planner: &mut dyn Planner) -> Result<bool> {
        if !self.running() {
            return Ok(false);
        }
        let episode = self.episode;
        let t = self.steps.len() as f64 * PLAN_STEP_S;
        let car = self.cars[self.cars.len() - 1];
        let (plan, observation) = plan_at(episode, planner, &car, t, &self.opts.camera)?;
        let progress = episode.progress(ego_center(car.pose()));
        self.steps.push(StepRecord {
            t,
            pose: car.pose(),
            speed: car.v,
            command: observation.command.name(),
            plan,
            progress_m: progress,
            speed_limit: episode.speed_limit(progress),
        });
        for state in track(&car, &plan, PLAN_INTERVAL_S, PLAN_STEP_S, DT, &SIM_CAR) {
            self.cars.push(state);
            let i = self.cars.len() - 1;
            if i.is_multiple_of(per_score()) {
                let event = self
                    .monitor
                    .check(episode, i as f64 * DT, &scored_state(&state));
                if let (EpisodeEnd::Completed, Some(e)) = (self.end, event) {
                    self.end = e;
                }
            }
        }
        Ok(self.running())
    }

    /// The record of the drive so far, scored as an episode of the steps taken (of all
    /// `opts.steps` once it has ended early or run them all).
    pub fn record(&self, planner: &dyn Planner) -> Result<EpisodeRecord> {
        let taken = if self.running() {
            self.steps.len()
        } else {
            self.opts.steps
        };
        let states: Vec<_> = self
            .cars
            .iter()
            .step_by(per_score())
            .map(scored_state)
            .collect();
        let scores = score_episode(
            self.episode,
            &states,
            &self.monitor,
            taken as f64 * PLAN_STEP_S,
        )?;
        Ok(EpisodeRecord {
            seed: self.episode.seed(),
            planner: planner.name(),
            end: self.end,
            duration_s: (self.cars.len() - 1) as f64 * DT,
            interval_s: DT,
            poses: self.cars.iter().map(CarState::pose).collect(),
            speeds: self.cars.iter().map(|c| c.v).collect(),
            steps: self.steps.clone(),
            scores,
            // The loop drives out the plan in progress after the end; a collision there did
            // not end the episode.
            collision: match self.end {
                EpisodeEnd::AtFaultCollision => self.monitor.collision,
                _ => None,
            },
        })
    }
}
