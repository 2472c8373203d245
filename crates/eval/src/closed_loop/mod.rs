//! Closed-loop driving in the sim, scored in the form of nuPlan's closed-loop score (CLS-NR):
//! every 0.5 s the front camera is rendered from the ego's actual pose, a [`Planner`] plans 8
//! poses at 0.5 s from it, and the ego follows that plan for 0.5 s through the tracking
//! controller and the bicycle model of the sim car ([`unidwm_sim::track`]); the other vehicles
//! replay their scripted motion. 40 plans (20 s) by default; the episode ends early on an
//! at-fault collision or on leaving the drivable area.
//!
//! - [`runner`]: the loop and what it records ([`EpisodeRecord`]).
//! - [`scores`]: the score of an episode, term by term ([`ClosedLoopScores`]);
//!   [`collision`]: what its at-fault collision was ([`CollisionRecord`]).
//! - [`planners`]: constant velocity, the Ego-MLP and the privileged reference.
//! - [`animation`]: the episode as an APNG (camera with the plan, bird's-eye view).
//! - [`table`]: the means over episodes, per planner, beside the open-loop PDM score.

pub mod animation;
pub mod collision;
pub mod planners;
pub mod runner;
pub mod scores;
pub mod table;

use image::RgbImage;

use unidwm_core::domain::DrivingCommand;
use unidwm_core::error::Result;
use unidwm_sim::EgoState;

pub use animation::{animation_frame, write_animation};
pub use collision::{CollisionKind, CollisionRecord};
pub use planners::{ConstantVelocityPlanner, EgoMlpPlanner, ExpertPlanner, ReferencePlanner};
pub use runner::{
    run_episode, EpisodeOptions, EpisodeRecord, EpisodeRun, StepRecord, PLAN_INTERVAL_S,
    PLAN_STEP_S,
};
pub use scores::{ClosedLoopScores, EpisodeEnd};
pub use table::{
    collision_table, markdown_table, open_loop_pdms, ClosedLoopAccumulator, ClosedLoopRow,
};

/// A plan: 8 rear-axle poses `(x, y, heading)` at 0.5 s in the ego frame of the frame it was
/// planned at (x forward, y left).
pub type Plan = [[f32; 3]; 8];

/// What a planner is given at one frame.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// Seconds since the episode's start (negative for the warm-up frames).
    pub time_s: f64,
    /// The front camera, when the planner asks for frames ([`Planner::needs_frames`]).
    pub frame: Option<&'a RgbImage>,
    /// The ego status, in the ego frame.
    pub ego: EgoState,
    pub command: DrivingCommand,
    /// Privileged: the ego's true pose in the episode frame. Only the reference planner reads
    /// it; a planner that stands for a car must not.
    pub pose: [f64; 3],
    /// A warm-up frame: the expert drives it (the 1.5 s of history before the start), and its
    /// plan is not followed.
    pub warmup: bool,
}

/// Something that plans from what the car sees, one frame every 0.5 s, oldest first.
pub trait Planner {
    /// The name in reports (`constant-velocity`, `ego-mlp`, `reference`, `model`).
    fn name(&self) -> String;

    /// Whether it reads the camera (the loop renders frames only for those that do).
    fn needs_frames(&self) -> bool {
        false
    }

    fn plan(&mut self, observation: &Observation<'_>) -> Result<Plan>;
}
