//! The front camera: pinhole intrinsics and its mount on the ego, shared by the sim (which
//! renders through it) and the pipeline (which unprojects predicted depth through it).
//!
//! Axes: the camera frame is OpenCV's (x right, y down, z forward); the ego frame is the sim's
//! (x forward, y left, z up, origin at the rear axle on the ground).

use serde::{Deserialize, Serialize};

use crate::domain::Pose;

/// Pinhole intrinsics at some image size; pixel centres at (u + 0.5, v + 0.5).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub height: usize,
    pub width: usize,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl Camera {
    /// K^-1 [u + 0.5, v + 0.5, 1]: the ray through a pixel centre, with z = 1.
    pub fn ray(&self, u: usize, v: usize) -> [f32; 3] {
        self.ray_at(u as f32 + 0.5, v as f32 + 0.5)
    }

    /// The ray (z = 1) through continuous pixel coordinates.
    pub fn ray_at(&self, u: f32, v: f32) -> [f32; 3] {
        [(u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0]
    }
}

/// A forward-looking camera on the ego (the model's `camera` section): square pixels, the
/// principal point at the image centre, mounted level on the ego's centre line.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// Horizontal field of view, degrees.
    pub hfov_deg: f32,
    /// Height of the optical centre above the ground, metres.
    pub height_m: f32,
    /// Distance of the optical centre ahead of the ego origin (the rear axle), metres.
    pub forward_m: f32,
}

impl CameraConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        if !(self.hfov_deg > 0.0 && self.hfov_deg < 180.0) {
            return Err(format!(
                "camera.hfov_deg must be in (0, 180), got {}",
                self.hfov_deg
            ));
        }
        if !(self.height_m.is_finite() && self.forward_m.is_finite()) {
            return Err("camera.height_m and camera.forward_m must be finite".into());
        }
        Ok(())
    }

    /// The intrinsics at `height x width` pixels.
    pub fn intrinsics(&self, height: usize, width: usize) -> Camera {
        let f = (width as f32 / 2.0) / (self.hfov_deg / 2.0).to_radians().tan();
        Camera {
            height,
            width,
            fx: f,
            fy: f,
            cx: width as f32 / 2.0,
            cy: height as f32 / 2.0,
        }
    }

    /// The camera-to-frame transform (row-major 3x4 [R | t]) of an ego at `(x, y, yaw)` in
    /// some frame, computed in f64 (the sim places cameras far from its origin).
    pub fn camera_to_frame(&self, x: f64, y: f64, yaw: f64) -> [f32; 12] {
        let (c, s) = (yaw.cos(), yaw.sin());
        let (fwd, hgt) = (f64::from(self.forward_m), f64::from(self.height_m));
        [
            s as f32,
            0.0,
            c as f32,
            (x + fwd * c) as f32,
            -c as f32,
            0.0,
            s as f32,
            (y + fwd * s) as f32,
            0.0,
            -1.0,
            0.0,
            hgt as f32,
        ]
    }

    /// The camera-to-ego transform of the mount.
    pub fn mount_transform(&self) -> [f32; 12] {
        self.camera_to_frame(0.0, 0.0, 0.0)
    }

    /// A depth map `[H * W]` (z-depth, metres) unprojected through this camera into points
    /// `[H * W * 3]` in the camera frame of the ego pose `(0, 0, 0)`, for a frame taken at ego
    /// pose `pose` (given in that ego frame). Pixels of depth 0 (sky) give the point 0.
    pub fn unproject(&self, depth: &[f32], height: usize, width: usize, pose: Pose) -> Vec<f32> {
        let cam = self.intrinsics(height, width);
        // Camera i -> ego 0 -> camera 0: mount^-1 * pose * mount.
        let to_ego = self.camera_to_frame(pose[0].into(), pose[1].into(), pose[2].into());
        let mount = self.mount_transform();
        let mut points = Vec::with_capacity(3 * depth.len());
        for (i, &d) in depth.iter().enumerate() {
            if d == 0.0 {
                points.extend([0.0; 3]);
                continue;
            }
            let r = cam.ray(i % width, i / width);
            let ego = transform_point(&to_ego, [d * r[0], d * r[1], d * r[2]]);
            points.extend(inverse_transform_point(&mount, ego));
        }
        points
    }
}

/// Applies a row-major 3x4 [R | t] to a point.
pub fn transform_point(m: &[f32; 12], p: [f32; 3]) -> [f32; 3] {
    [
        m[0] * p[0] + m[1] * p[1] + m[2] * p[2] + m[3],
        m[4] * p[0] + m[5] * p[1] + m[6] * p[2] + m[7],
        m[8] * p[0] + m[9] * p[1] + m[10] * p[2] + m[11],
    ]
}

/// Applies the inverse of a rigid row-major 3x4 [R | t]: R^T (p - t).
pub fn inverse_transform_point(m: &[f32; 12], p: [f32; 3]) -> [f32; 3] {
    let q = [p[0] - m[3], p[1] - m[7], p[2] - m[11]];
    std::array::from_fn(|k| m[k] * q[0] + m[4 + k] * q[1] + m[8 + k] * q[2])
}

#[cfg(test)]
mod tests {
    use super::*;

    const CAM: CameraConfig = CameraConfig {
        hfov_deg: 64.0,
        height_m: 1.5,
        forward_m: 1.5,
    };

    #[test]
    fn unprojection_at_the_origin_pose_is_depth_times_the_ray() {
        let (h, w) = (4, 6);
        let depth: Vec<f32> = (0..h * w).map(|i| 1.0 + i as f32).collect();
        let points = CAM.unproject(&depth, h, w, [0.0; 3]);
        let cam = CAM.intrinsics(h, w);
        for (i, p) in points.chunks_exact(3).enumerate() {
            let r = cam.ray(i % w, i / w);
            for k in 0..3 {
                assert!((p[k] - depth[i] * r[k]).abs() < 1e-5, "pixel {i}: {p:?}");
            }
        }
    }

    #[test]
    fn a_frame_taken_ahead_sees_its_points_further_ahead() {
        // The ego 2 m ahead, turned 90 degrees left: its camera looks along ego 0's +y.
        let (h, w) = (3, 3);
        let mut depth = vec![0.0; h * w];
        depth[4] = 5.0; // the centre pixel: the optical axis
        let p = CAM.unproject(&depth, h, w, [2.0, 0.0, std::f32::consts::FRAC_PI_2]);
        let centre = &p[12..15];
        // Camera i's centre in ego 0 is (2, 1.5), the point 5 m ahead of it (2, 6.5); in camera
        // 0 (at x 1.5, same height): right = -y = -6.5, down = 0, forward = x - 1.5 = 0.5.
        assert!((centre[0] + 6.5).abs() < 1e-4, "{centre:?}");
        assert!(centre[1].abs() < 1e-4, "{centre:?}");
        assert!((centre[2] - 0.5).abs() < 1e-4, "{centre:?}");
        assert!(
            p[..12].iter().chain(&p[15..]).all(|&v| v == 0.0),
            "sky stays 0"
        );
    }

    #[test]
    fn the_inverse_transform_undoes_the_transform() {
        let m = CAM.camera_to_frame(3.0, -2.0, 0.7);
        let p = [0.3, -1.2, 7.5];
        let back = inverse_transform_point(&m, transform_point(&m, p));
        for k in 0..3 {
            assert!((back[k] - p[k]).abs() < 1e-5, "{back:?}");
        }
    }

    #[test]
    fn a_bad_field_of_view_is_named() {
        let bad = CameraConfig {
            hfov_deg: 180.0,
            ..CAM
        };
        assert!(bad.validate().unwrap_err().contains("camera.hfov_deg"));
    }
}
