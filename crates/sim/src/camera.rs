//! The front camera and its mount on the ego, and the sim car as a model's plan guard sees it.

use unidwm_core::camera::{Camera, CameraConfig};
use unidwm_core::plan_guard::PlanGuardConfig;

use super::vehicle::{EGO_FRONT, SIM_CAR, VEHICLE_HALF_WIDTH};

/// Camera mount on the ego: height above the ground and forward offset from the rear axle.
pub const CAMERA_HEIGHT: f32 = 1.5;
pub const CAMERA_FORWARD: f32 = 1.5;
/// Horizontal field of view of the front camera (NAVSIM's f = 1545 px at 1920 wide).
pub const HFOV_DEG: f32 = 64.0;

/// The sim's front camera (NAVSIM's f = 1545 px at 1920 wide), as a model's `camera` section.
pub const FRONT_CAMERA: CameraConfig = CameraConfig {
    hfov_deg: HFOV_DEG,
    height_m: CAMERA_HEIGHT,
    forward_m: CAMERA_FORWARD,
};

/// The front camera's intrinsics at some image size.
pub fn front_camera(height: usize, width: usize) -> Camera {
    FRONT_CAMERA.intrinsics(height, width)
}

/// The camera-to-ego transform (row-major 3x4 [R | t]) of the front camera mount.
pub fn mount_transform() -> [f32; 12] {
    FRONT_CAMERA.mount_transform()
}

/// The sim car as a model's `plan_guard` section: its width with 0.1 m either side (with 0.3,
/// depth errors of a few per cent put cars parked beside the lane into the corridor), its
/// front, a stop 4 m short (the shipped default's depth puts a car 10-40 % further than it
/// is; with 2 m, a tenth of development episodes still ended against a standing car) and its
/// brakes (3 m/s^2 when there is room, the car's 7 at most).
pub const SIM_PLAN_GUARD: PlanGuardConfig = PlanGuardConfig {
    corridor_half_width_m: VEHICLE_HALF_WIDTH as f32 + 0.1,
    front_m: EGO_FRONT as f32,
    stop_gap_m: 4.0,
    min_height_m: 0.5,
    max_height_m: 2.5,
    min_points: 3,
    decel_mps2: 3.0,
    max_decel_mps2: SIM_CAR.max_decel as f32,
};
