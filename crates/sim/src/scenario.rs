//! What a sequence shows: its scenario, as sampled from its seed.

use unidwm_core::domain::DrivingCommand;

/// What a sequence shows, as sampled from its seed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scenario {
    /// A 4-way junction; `distance` is the planned distance (m) from the ego's rear axle to
    /// the junction's entry edge at the last history frame (negative: inside it).
    Intersection { turn: DrivingCommand, distance: f32 },
    /// A curve of centreline `radius` (m) turning `angle` rad (left positive); `distance` to
    /// its start at the last history frame (negative: inside or past it).
    Curve {
        radius: f32,
        angle: f32,
        distance: f32,
    },
    /// A straight road with a lead vehicle in the ego's lane.
    LeadVehicle {
        mode: LeadMode,
        /// Initial bumper-to-bumper gap at the start of the warm-up (m).
        initial_gap: f32,
        /// The lead's initial speed (m/s).
        speed: f32,
    },
}

/// The lead vehicle's speed profile.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LeadMode {
    /// Constant speed.
    Cruise,
    /// Brakes to a stop at some time.
    BrakeToStop,
    /// Brakes to a lower speed.
    BrakeToSlow,
    /// Standing still all along.
    Stopped,
}
