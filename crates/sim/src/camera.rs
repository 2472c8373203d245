//! The front camera and its mount on the ego.

use unidwm_core::camera::{Camera, CameraConfig};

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
