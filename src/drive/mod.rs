//! The world model as a closed-loop planner ([`unidwm_eval::closed_loop::Planner`]): every
//! 0.5 s the loop pushes one frame and the ego status into a streaming session and follows the
//! plan of the session's window (the last 4 frames), exactly as a car using the server would.
//!
//! - [`session_planner`]: the model in this process, through the runtime's own session store
//!   and engine ([`unidwm_runtime::sessions::push`], what every transport of the server calls).
//! - [`http_planner`]: a running server, through `/v1/sessions` over HTTP.
//!
//! Both push the same frame (the sim's render, losslessly: PNG over HTTP), the same ego status
//! and command, and read the same plan, so the same seed gives the same episode either way.

pub mod http_planner;
pub mod session_planner;

pub use http_planner::ServerPlanner;
pub use session_planner::{InProcessModel, ModelPlanner};

use unidwm_core::domain::{EgoStatus, Pose};
use unidwm_core::error::{Error, Result};
use unidwm_eval::closed_loop::{Observation, Plan};

/// The name both model planners report: they are one planner, served two ways.
pub const MODEL_PLANNER: &str = "model";

/// The ego status a push carries, from what the loop observed.
pub fn ego_status(observation: &Observation<'_>) -> EgoStatus {
    EgoStatus {
        velocity: observation.ego.velocity,
        acceleration: observation.ego.acceleration,
        command: None,
    }
}

/// The frame the loop rendered; a model planner always asks for one.
pub fn observed_frame<'a>(observation: &Observation<'a>) -> Result<&'a image::RgbImage> {
    observation
        .frame
        .ok_or_else(|| Error::internal("closed loop: the model planner was given no frame"))
}

/// A plan from a trajectory's poses, which must be the 8 of a plan.
pub fn plan_of(poses: &[Pose]) -> Result<Plan> {
    let mut plan = [[0f32; 3]; 8];
    if poses.len() != plan.len() {
        return Err(Error::internal(format!(
            "closed loop: the model planned {} poses, a plan has {}",
            poses.len(),
            plan.len()
        )));
    }
    plan.copy_from_slice(poses);
    Ok(plan)
}
