//! A sequence's timing and what it holds: camera frames, ego states and poses.

use super::scenario::Scenario;
use unidwm_core::domain::DrivingCommand;

/// Simulation sub-step (20 Hz).
pub const DT: f64 = 0.05;
/// Sub-steps per 2 Hz frame.
pub const STEPS_PER_FRAME: usize = 10;

/// History and next frames are at 2 Hz.
pub const FPS_HZ: f32 = 2.0;
pub const HISTORY_FRAMES: usize = 4;
/// Future poses at 0.5 s intervals (4 s horizon).
pub const FUTURE_POSES: usize = 8;

/// One rendered camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub height: usize,
    pub width: usize,
    /// H*W*3, row-major.
    pub rgb: Vec<u8>,
    /// H*W z-depth in metres, 0 = sky / invalid.
    pub depth: Vec<f32>,
    /// H*W*3 camera-frame points (x right, y down, z forward) = depth * ray; 0 for sky.
    pub points: Vec<f32>,
    /// Camera pose in the reference frame (the last history frame's ego frame: x forward, y
    /// left, z up, origin at the rear axle on the ground): row-major 3x4 [R | t] mapping
    /// camera-frame (OpenCV) points to reference-frame points.
    pub cam_to_ref: [f32; 12],
}

impl Frame {
    pub fn to_image(&self) -> image::RgbImage {
        image::RgbImage::from_raw(self.width as u32, self.height as u32, self.rgb.clone())
            .expect("rgb holds height * width * 3 bytes")
    }
}

/// Ego status at a frame, in that frame's ego coordinates (x forward, y left).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EgoState {
    /// m/s (the rear axle does not slip: [v, 0]).
    pub velocity: [f32; 2],
    /// m/s^2 of the rear-axle point: [dv/dt, v * yaw_rate].
    pub acceleration: [f32; 2],
}

/// The ego data of a sequence without images (cheap: no decor, no rendering).
#[derive(Debug, Clone, PartialEq)]
pub struct Motion {
    pub seed: u64,
    pub scenario: Scenario,
    /// At the last history frame.
    pub command: DrivingCommand,
    /// One per history frame, oldest first.
    pub ego: Vec<EgoState>,
    /// Ego poses (x, y, heading) of the history frames in the last history ego frame (the last
    /// one is [0, 0, 0]).
    pub history_poses: Vec<[f32; 3]>,
    /// Ego poses at +0.5 .. +4.0 s in the last history ego frame.
    pub future_poses: [[f32; 3]; FUTURE_POSES],
    /// The ego's speed at the next frame (+0.5 s), m/s.
    pub next_speed: f32,
}

/// A full training sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Sequence {
    pub seed: u64,
    /// At the last history frame.
    pub command: DrivingCommand,
    /// 4 frames, oldest first, at t = -1.5, -1.0, -0.5, 0 s.
    pub history: Vec<Frame>,
    /// One per history frame.
    pub ego: Vec<EgoState>,
    /// Ego poses (x, y, heading) of the history frames in the last history ego frame.
    pub history_poses: Vec<[f32; 3]>,
    /// t = +0.5 s.
    pub next: Frame,
    /// Ego poses at +0.5 .. +4.0 s in the last history ego frame (x fwd, y left, heading rad).
    pub future_poses: [[f32; 3]; FUTURE_POSES],
}
