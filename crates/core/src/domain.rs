//! Driving-domain types that every layer shares: the driving command, the ego status of a frame
//! and poses. The sim, the trainer, the evaluator, the pipeline and the server all speak these,
//! so none of them has to import another's API to name a left turn.

use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// Values in the command one-hot (NAVSIM's four driving commands).
pub const COMMAND_DIM: usize = 4;

/// Values in one frame's ego-status vector: velocity (2), acceleration (2), command one-hot (4).
pub const EGO_STATUS_DIM: usize = 4 + COMMAND_DIM;

/// `(x forward, y left, heading rad)` in an ego frame.
pub type Pose = [f32; 3];

/// The pose of the current ego frame in itself.
pub const ORIGIN: Pose = [0.0; 3];

/// `b` given in the frame of pose `a`, expressed in the frame `a` is given in (SE(2) product
/// `a * b`); the heading wraps to (-pi, pi].
pub fn compose_poses(a: Pose, b: Pose) -> Pose {
    let (s, c) = a[2].sin_cos();
    [
        a[0] + c * b[0] - s * b[1],
        a[1] + s * b[0] + c * b[1],
        wrap_angle(a[2] + b[2]),
    ]
}

/// The frame `a` is given in, as a pose in the frame of `a`: `compose_poses(invert_pose(a), a)`
/// is the identity.
pub fn invert_pose([x, y, h]: Pose) -> Pose {
    let (s, c) = h.sin_cos();
    [-c * x - s * y, s * x - c * y, wrap_angle(-h)]
}

fn wrap_angle(h: f32) -> f32 {
    h.sin().atan2(h.cos())
}

/// NAVSIM's driving command, one-hot in this order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DrivingCommand {
    Left,
    Straight,
    Right,
    #[default]
    Unknown,
}

/// A command name that is none of the four.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown driving command `{0}` (expected left, straight, right or unknown)")]
pub struct UnknownCommand(pub String);

impl DrivingCommand {
    pub const ALL: [DrivingCommand; 4] = [
        DrivingCommand::Left,
        DrivingCommand::Straight,
        DrivingCommand::Right,
        DrivingCommand::Unknown,
    ];

    pub fn one_hot(self) -> [f32; COMMAND_DIM] {
        let mut v = [0.0; COMMAND_DIM];
        v[self as usize] = 1.0;
        v
    }

    pub fn name(self) -> &'static str {
        match self {
            DrivingCommand::Left => "left",
            DrivingCommand::Straight => "straight",
            DrivingCommand::Right => "right",
            DrivingCommand::Unknown => "unknown",
        }
    }
}

impl FromStr for DrivingCommand {
    type Err = UnknownCommand;

    fn from_str(s: &str) -> Result<Self, UnknownCommand> {
        Self::ALL
            .into_iter()
            .find(|c| c.name().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| UnknownCommand(s.to_string()))
    }
}

/// Ego status of one frame, in that frame's ego coordinates (x forward, y left).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgoStatus {
    /// m/s.
    #[serde(default)]
    pub velocity: [f32; 2],
    /// m/s^2.
    #[serde(default)]
    pub acceleration: [f32; 2],
    /// The command at this frame; the request's command when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub command: Option<DrivingCommand>,
}

impl EgoStatus {
    /// From `(vx, vy, ax, ay)`, the layout of OIP's `EGO` tensor and the trajectory DiT's input.
    pub fn from_values(v: [f32; 4]) -> Self {
        Self {
            velocity: [v[0], v[1]],
            acceleration: [v[2], v[3]],
            command: None,
        }
    }

    /// `(vx, vy, ax, ay)`.
    pub fn values(&self) -> [f32; 4] {
        [
            self.velocity[0],
            self.velocity[1],
            self.acceleration[0],
            self.acceleration[1],
        ]
    }

    /// The model's input vector: motion, then the one-hot of this frame's command (the
    /// request's command where the frame has none).
    pub fn vector(&self, request_command: DrivingCommand) -> [f32; EGO_STATUS_DIM] {
        let mut v = [0.0; EGO_STATUS_DIM];
        v[..4].copy_from_slice(&self.values());
        v[4..].copy_from_slice(&self.command.unwrap_or(request_command).one_hot());
        v
    }
}

/// The `ego` field of a request: one status for every frame, or one per frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum EgoInput {
    One(EgoStatus),
    PerFrame(Vec<EgoStatus>),
}

impl Default for EgoInput {
    fn default() -> Self {
        EgoInput::One(EgoStatus::default())
    }
}

impl From<Vec<EgoStatus>> for EgoInput {
    /// One status means every frame's.
    fn from(statuses: Vec<EgoStatus>) -> Self {
        match statuses.as_slice() {
            [one] => EgoInput::One(*one),
            _ => EgoInput::PerFrame(statuses),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_parse_by_name_and_one_hot_in_navsim_order() {
        assert_eq!(" Left ".parse::<DrivingCommand>(), Ok(DrivingCommand::Left));
        assert_eq!(DrivingCommand::Right.one_hot(), [0.0, 0.0, 1.0, 0.0]);
        let e = "up".parse::<DrivingCommand>().unwrap_err();
        assert!(e.to_string().contains("`up`"), "{e}");
    }

    fn close(a: Pose, b: Pose) -> bool {
        a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5)
    }

    #[test]
    fn poses_compose_and_invert_as_rigid_motions() {
        let quarter = std::f32::consts::FRAC_PI_2;
        // 2 m ahead of a frame turned left by 90 deg at (1, 0) is (1, 2), facing +y.
        let a = [1.0, 0.0, quarter];
        assert!(close(
            compose_poses(a, [2.0, 0.0, 0.0]),
            [1.0, 2.0, quarter]
        ));
        assert!(close(compose_poses(invert_pose(a), a), [0.0; 3]));
        assert!(close(compose_poses(a, invert_pose(a)), [0.0; 3]));
        // a faces +y from (1, 0), so the origin lies 1 m to its left, turned -90 deg.
        assert!(close(invert_pose(a), [0.0, 1.0, -quarter]));
        // Headings wrap.
        let b = [0.0, 0.0, 3.0];
        assert!(close(
            compose_poses(b, b),
            [0.0, 0.0, 6.0 - 2.0 * std::f32::consts::PI]
        ));
    }

    #[test]
    fn the_ego_vector_takes_the_request_command_when_the_frame_has_none() {
        let s = EgoStatus::from_values([1.0, 2.0, 3.0, 4.0]);
        assert_eq!(s.values(), [1.0, 2.0, 3.0, 4.0]);
        let v = s.vector(DrivingCommand::Straight);
        assert_eq!(v, [1.0, 2.0, 3.0, 4.0, 0.0, 1.0, 0.0, 0.0]);
        let left = EgoStatus {
            command: Some(DrivingCommand::Left),
            ..s
        };
        assert_eq!(left.vector(DrivingCommand::Straight)[4], 1.0);
    }
}
