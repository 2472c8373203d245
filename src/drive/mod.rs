//! The world model as a closed-loop planner ([`unidwm_eval::closed_loop::Planner`]): every
//! 0.5 s the loop pushes one frame and the ego status into a streaming session and follows the
//! plan of the session's window (the last 4 frames), exactly as a car using the server would.
//!
//! - [`session_planner`]: the model in this process, through the runtime's own session store
//!   and engine ([`unidwm_runtime::sessions::push`], what every transport of the server calls).
//! - [`http_planner`]: a running server, through `/v1/sessions` over HTTP.
//! - [`grpc_planner`]: a running server, through one `Drive` stream over gRPC.
//! - [`dagger`]: the model driving while a privileged teacher labels its states, for training.
//! - [`imagine`]: the model driving on frames it imagines, the world model as the simulator.
//!
//! All push the same frame (the sim's render, losslessly: PNG over HTTP), the same ego status
//! and command, and read the same plan, so the same seed gives the same episode either way.

pub mod dagger;
pub mod grpc_planner;
pub mod http_planner;
pub mod imagine;
pub mod session_planner;

pub use dagger::DaggerPlanner;
pub use grpc_planner::GrpcPlanner;
pub use http_planner::ServerPlanner;
pub use imagine::{ImaginedStep, ImaginingPlanner};
pub use session_planner::{InProcessModel, ModelPlanner, Waiter};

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

/// Where a running server plans: its HTTP session API or its gRPC `Drive` stream.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ServerUrl {
    /// `http://host:port`.
    Http(String),
    /// The gRPC endpoint of `grpc://host:port`, as `http://host:port` (plaintext HTTP/2).
    Grpc(String),
}

impl ServerUrl {
    /// `http://HOST:PORT` (the session API) or `grpc://HOST:PORT` (the `Drive` stream), with
    /// no path; one clear message for anything else.
    pub fn parse(url: &str) -> Result<Self> {
        let trimmed = url.trim().trim_end_matches('/');
        let (grpc, rest) = match (
            trimmed.strip_prefix("http://"),
            trimmed.strip_prefix("grpc://"),
        ) {
            (Some(rest), _) => (false, rest),
            (_, Some(rest)) => (true, rest),
            _ => {
                return Err(Error::invalid(format!(
                    "--server {url}: expected http://HOST:PORT (the HTTP session API) or \
                     grpc://HOST:PORT (the gRPC Drive stream), such as http://127.0.0.1:8080"
                )))
            }
        };
        if rest.is_empty() || rest.contains('/') {
            return Err(Error::invalid(format!(
                "--server {url}: expected a scheme, then HOST:PORT with no path"
            )));
        }
        let http = format!("http://{rest}");
        Ok(if grpc {
            ServerUrl::Grpc(http)
        } else {
            ServerUrl::Http(http)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn server_urls_name_their_transport_or_are_refused_with_one_message() {
        let parse = ServerUrl::parse;
        assert_eq!(
            parse("http://127.0.0.1:8080/").unwrap(),
            ServerUrl::Http("http://127.0.0.1:8080".into())
        );
        assert_eq!(
            parse(" grpc://host:50051").unwrap(),
            ServerUrl::Grpc("http://host:50051".into())
        );
        for bad in ["https://h:1", "h:1", "http://", "grpc://h:1/v1", ""] {
            let message = parse(bad).unwrap_err().to_string();
            assert!(message.starts_with(&format!("--server {bad}")), "{message}");
        }
    }
}
