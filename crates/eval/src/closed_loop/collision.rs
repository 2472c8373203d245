//! What an episode's at-fault collision was: the other party, where it was and how it moved
//! relative to the ego. The composite only says that the episode ended; this says which
//! failure it was (running into a stopped queue, drifting into oncoming traffic, ...), so that
//! a planner's collisions can be counted by kind over many episodes.

use serde::Serialize;

use unidwm_sim::Track;

use super::super::pdm::STOPPED_SPEED;
use super::super::states::State;
/// A stopped vehicle whose centre is at most this far (m) to either side of the ego's axis is
/// in its path ("ahead"), beyond it beside the path.
const IN_PATH_M: f64 = 1.0;

/// The kinds of at-fault collision, by the other party and its heading relative to the ego's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CollisionKind {
    /// A stopped or parked vehicle in the ego's path.
    StoppedAhead,
    /// A stopped or parked vehicle beside the ego's path (clipped while passing).
    StoppedBeside,
    /// A moving vehicle heading within 45 degrees of the ego's way (a lead, or one alongside).
    SameDirection,
    /// A moving vehicle heading more than 135 degrees from the ego's way.
    Oncoming,
    /// A moving vehicle in between.
    Crossing,
    /// Static decor: a building, a pole, a trunk.
    StaticObject,
}

impl CollisionKind {
    pub const ALL: [CollisionKind; 6] = [
        CollisionKind::StoppedAhead,
        CollisionKind::StoppedBeside,
        CollisionKind::SameDirection,
        CollisionKind::Oncoming,
        CollisionKind::Crossing,
        CollisionKind::StaticObject,
    ];

    pub fn name(self) -> &'static str {
        match self {
            CollisionKind::StoppedAhead => "stopped ahead",
            CollisionKind::StoppedBeside => "stopped beside",
            CollisionKind::SameDirection => "same direction",
            CollisionKind::Oncoming => "oncoming",
            CollisionKind::Crossing => "crossing",
            CollisionKind::StaticObject => "static object",
        }
    }
}

/// An episode's first at-fault collision.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CollisionRecord {
    /// Seconds since the start.
    pub t: f64,
    pub kind: CollisionKind,
    pub ego_speed: f64,
    pub other_speed: f64,
    /// The other's centre in the ego's frame (rear axle, x forward, y left), metres.
    pub relative_position: [f64; 2],
    /// The other's heading less the ego's, radians in (-pi, pi].
    pub relative_heading: f64,
    /// Whether the ego's box was across a lane boundary.
    pub ego_across_lanes: bool,
}

impl CollisionRecord {
    /// The collision of the ego at `state` (time `t`) with `other`.
    pub(crate) fn new(t: f64, state: &State, other: &Track, across_lanes: bool) -> Self {
        let [x, y, h] = state.pose;
        let (dx, dy) = (other.center[0] - x, other.center[1] - y);
        let (c, s) = (h.cos(), h.sin());
        let relative_position = [dx * c + dy * s, -dx * s + dy * c];
        let dh = other.yaw - h;
        let relative_heading = dh.sin().atan2(dh.cos());
        let kind = classify(other, relative_position, relative_heading);
        Self {
            t,
            kind,
            ego_speed: state.speed,
            other_speed: other.speed,
            relative_position,
            relative_heading,
            ego_across_lanes: across_lanes,
        }
    }
}

fn classify(other: &Track, [_, lateral]: [f64; 2], relative_heading: f64) -> CollisionKind {
    use std::f64::consts::FRAC_PI_4;
    if !other.vehicle {
        return CollisionKind::StaticObject;
    }
    if other.speed <= STOPPED_SPEED {
        return match lateral.abs() <= IN_PATH_M {
            true => CollisionKind::StoppedAhead,
            false => CollisionKind::StoppedBeside,
        };
    }
    match relative_heading.abs() {
        a if a < FRAC_PI_4 => CollisionKind::SameDirection,
        a if a > 3.0 * FRAC_PI_4 => CollisionKind::Oncoming,
        _ => CollisionKind::Crossing,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn track(vehicle: bool, speed: f64, center: [f64; 2], yaw: f64) -> Track {
        Track {
            id: 1,
            vehicle,
            center,
            half: [2.2, 0.9],
            yaw,
            speed,
        }
    }

    #[test]
    fn collisions_are_named_by_the_other_party_in_the_egos_frame() {
        use std::f64::consts::{FRAC_PI_2, PI};
        // The ego at (10, 5) heading +y (90 degrees), at 4 m/s.
        let ego = State {
            pose: [10.0, 5.0, FRAC_PI_2],
            speed: 4.0,
            accel: [0.0, 0.0],
        };
        let at = |t: Track| CollisionRecord::new(2.0, &ego, &t, false);
        // 5 m ahead (+y), 0.3 m to its right (+x), stopped: in its path.
        let stopped = at(track(true, 0.0, [10.3, 10.0], FRAC_PI_2));
        assert_eq!(stopped.kind, CollisionKind::StoppedAhead);
        let [fwd, left] = stopped.relative_position;
        assert!(
            (fwd - 5.0).abs() < 1e-9 && (left + 0.3).abs() < 1e-9,
            "{stopped:?}"
        );
        let parked = at(track(true, 0.0, [11.9, 8.0], FRAC_PI_2));
        assert_eq!(parked.kind, CollisionKind::StoppedBeside);
        let lead = at(track(true, 3.0, [10.0, 10.0], FRAC_PI_2 + 0.3));
        assert_eq!(lead.kind, CollisionKind::SameDirection);
        let oncoming = at(track(true, 10.0, [8.8, 10.0], -FRAC_PI_2));
        assert_eq!(oncoming.kind, CollisionKind::Oncoming);
        assert!((oncoming.relative_heading.abs() - PI).abs() < 1e-9);
        let crossing = at(track(true, 6.0, [10.0, 9.0], PI));
        assert_eq!(crossing.kind, CollisionKind::Crossing);
        let pole = at(track(false, 0.0, [10.0, 9.0], 0.0));
        assert_eq!(pole.kind, CollisionKind::StaticObject);
    }
}
