//! A predicted frame drawn from the last camera frame: every pixel of the predicted frame,
//! at its predicted depth and the frame's predicted ego pose, is carried into the last frame's
//! camera and takes the colour the camera saw there (backward warping, as view synthesis
//! from depth does it). The camera's own pixels keep the detail that a decoder at the model's
//! working size cannot give back; the model's geometry and motion say where each one goes.
//!
//! What the last frame cannot show (a pixel that falls outside it, behind it, or behind a
//! nearer surface of the last frame's own depth) keeps the decoded frame's colour.

use std::sync::Arc;

use image::RgbImage;

use crate::answer::RgbFrame;
use unidwm_core::camera::{Camera, CameraConfig};
use unidwm_core::domain::Pose;

/// Depth given to sky pixels (depth 0): far enough that only the camera's rotation moves them.
const SKY_DEPTH_M: f32 = 1.0e4;

/// Nearest depth (metres, along the last camera's axis) a carried point may have: nearer than
/// this it is behind, or in, the last camera.
const NEAREST_M: f32 = 0.1;

/// A row-major `[h, w, 3]` RGB image, borrowed.
#[derive(Debug, Clone, Copy)]
pub struct RgbPixels<'a> {
    pub data: &'a [u8],
    pub height: usize,
    pub width: usize,
}

impl RgbPixels<'_> {
    fn at(&self, x: usize, y: usize, c: usize) -> f32 {
        f32::from(self.data[(y * self.width + x) * 3 + c])
    }

    /// Catmull-Rom bicubic sample at continuous pixel-index coordinates (pixel centres at
    /// integers), edges clamped: sharper than bilinear, with no overshoot past 0..255 kept.
    fn bicubic(&self, x: f32, y: f32) -> [u8; 3] {
        let (x0, y0) = (x.floor(), y.floor());
        let (wx, wy) = (catmull_rom(x - x0), catmull_rom(y - y0));
        let clamp = |v: f32, n: usize| (v.max(0.0) as usize).min(n - 1);
        let xs: [usize; 4] = std::array::from_fn(|i| clamp(x0 + i as f32 - 1.0, self.width));
        let ys: [usize; 4] = std::array::from_fn(|i| clamp(y0 + i as f32 - 1.0, self.height));
        std::array::from_fn(|c| {
            let mut sum = 0.0;
            for (j, &yy) in ys.iter().enumerate() {
                for (i, &xx) in xs.iter().enumerate() {
                    sum += wy[j] * wx[i] * self.at(xx, yy, c);
                }
            }
            sum.round().clamp(0.0, 255.0) as u8
        })
    }
}

/// The four Catmull-Rom weights of the samples at -1, 0, 1, 2 for a point `t` in [0, 1).
fn catmull_rom(t: f32) -> [f32; 4] {
    let (t2, t3) = (t * t, t * t * t);
    [
        0.5 * (-t3 + 2.0 * t2 - t),
        0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
        0.5 * (-3.0 * t3 + 4.0 * t2 + t),
        0.5 * (t3 - t2),
    ]
}

/// Where the last frame's depth says a carried point is hidden: the point lies further along
/// the ray than the last frame's surface there, by more than this fraction of that surface's
/// depth.
pub const OCCLUSION_MARGIN: f32 = 0.15;

/// What a predicted frame is drawn from.
pub struct Reprojection<'a> {
    pub camera: &'a CameraConfig,
    /// The last history frame, as the camera sent it.
    pub last: RgbPixels<'a>,
    /// The last frame's own depth (z, metres, 0 for sky) at the last frame's size, for the
    /// occlusion test; `None` skips it.
    pub last_depth: Option<&'a [f32]>,
}

impl Reprojection<'_> {
    /// The predicted frame drawn from the last one: `depth` (z, metres, 0 for sky) is the
    /// predicted frame's, at the last frame's size, and `pose` its ego pose in the last
    /// frame's ego frame. Pixels the last frame cannot show take `decoded`'s colour (the
    /// decoder's frame at the same size). Returns the image and how many pixels came from the
    /// last frame.
    pub fn draw(&self, depth: &[f32], pose: Pose, decoded: &[u8]) -> (Vec<u8>, usize) {
        let (h, w) = (self.last.height, self.last.width);
        assert_eq!(depth.len(), h * w, "reproject: the depth is not {h}x{w}");
        assert_eq!(
            decoded.len(),
            h * w * 3,
            "reproject: the frame is not {h}x{w}"
        );
        let far: Vec<f32> = depth
            .iter()
            .map(|&d| if d > 0.0 { d } else { SKY_DEPTH_M })
            .collect();
        let points = self.camera.unproject(&far, h, w, pose);
        let cam = self.camera.intrinsics(h, w);
        let mut out = decoded.to_vec();
        let mut carried = 0;
        for (i, p) in points.chunks_exact(3).enumerate() {
            if let Some(rgb) = self.carried_colour(&cam, [p[0], p[1], p[2]]) {
                out[i * 3..i * 3 + 3].copy_from_slice(&rgb);
                carried += 1;
            }
        }
        (out, carried)
    }

    /// The last frame's colour of a point in its camera frame, if the last frame saw it.
    fn carried_colour(&self, cam: &Camera, p: [f32; 3]) -> Option<[u8; 3]> {
        if p[2] < NEAREST_M {
            return None;
        }
        let (u, v) = (cam.fx * p[0] / p[2] + cam.cx, cam.fy * p[1] / p[2] + cam.cy);
        let (x, y) = (u - 0.5, v - 0.5);
        let (w, h) = (self.last.width as f32, self.last.height as f32);
        if !(x >= -0.5 && x <= w - 0.5 && y >= -0.5 && y <= h - 0.5) {
            return None;
        }
        if let Some(depth) = self.last_depth {
            let nearest = |v: f32, n: f32| (v.round().max(0.0).min(n - 1.0)) as usize;
            let surface = depth[nearest(y, h) * self.last.width + nearest(x, w)];
            if surface > 0.0 && p[2] > surface * (1.0 + OCCLUSION_MARGIN) {
                return None;
            }
        }
        Some(self.last.bicubic(x, y))
    }
}

/// The newest camera frame and its depth, which a predict's reprojected frames are drawn from.
pub struct ReprojectionSource {
    pub camera: CameraConfig,
    pub last: Arc<RgbImage>,
    /// At the frame's size.
    pub last_depth: Vec<f32>,
}

impl ReprojectionSource {
    /// A frame of `depth` (at the frame's size) at ego `pose`, `decoded` where the newest
    /// frame did not see ([`Reprojection::draw`]).
    pub fn draw(&self, depth: &[f32], pose: Pose, decoded: RgbFrame) -> RgbFrame {
        let reprojection = Reprojection {
            camera: &self.camera,
            last: RgbPixels {
                data: self.last.as_raw(),
                height: decoded.height,
                width: decoded.width,
            },
            last_depth: Some(&self.last_depth),
        };
        let (data, _) = reprojection.draw(depth, pose, &decoded.data);
        RgbFrame { data, ..decoded }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CAM: CameraConfig = CameraConfig {
        hfov_deg: 64.0,
        height_m: 1.5,
        forward_m: 1.5,
    };

    fn pattern(h: usize, w: usize) -> Vec<u8> {
        (0..h * w)
            .flat_map(|i| {
                let (y, x) = (i / w, i % w);
                [
                    (x * 37 % 256) as u8,
                    (y * 53 % 256) as u8,
                    ((x + y) * 11 % 256) as u8,
                ]
            })
            .collect()
    }

    /// A reprojection from `last` (`h x w`) with no occlusion test.
    fn plain(last: &[u8], h: usize, w: usize) -> Reprojection<'_> {
        Reprojection {
            camera: &CAM,
            last: RgbPixels {
                data: last,
                height: h,
                width: w,
            },
            last_depth: None,
        }
    }

    #[test]
    fn at_the_same_pose_every_pixel_is_its_own() {
        let (h, w) = (8, 12);
        let last = pattern(h, w);
        let r = plain(&last, h, w);
        let depth: Vec<f32> = (0..h * w).map(|i| 2.0 + (i % 7) as f32).collect();
        let (out, carried) = r.draw(&depth, [0.0; 3], &vec![0; h * w * 3]);
        assert_eq!(carried, h * w);
        assert_eq!(out, last);
    }

    #[test]
    fn a_wall_seen_closer_is_magnified_about_the_centre() {
        // A fronto-parallel wall 10 m from the last camera, seen from 5 m closer: each pixel of
        // the new frame at offset d from the centre shows the last frame's pixel at d / 2.
        let (h, w) = (16, 16);
        let last = pattern(h, w);
        let r = plain(&last, h, w);
        let (out, carried) = r.draw(&vec![5.0; h * w], [5.0, 0.0, 0.0], &vec![0; h * w * 3]);
        assert_eq!(
            carried,
            h * w,
            "the closer view sees only what the last one saw"
        );
        let cam = CAM.intrinsics(h, w);
        let (u, v) = (12usize, 6usize);
        let src_u = (u as f32 + 0.5 - cam.cx) / 2.0 + cam.cx - 0.5;
        let src_v = (v as f32 + 0.5 - cam.cy) / 2.0 + cam.cy - 0.5;
        let want = RgbPixels {
            data: &last,
            height: h,
            width: w,
        }
        .bicubic(src_u, src_v);
        assert_eq!(&out[(v * w + u) * 3..(v * w + u) * 3 + 3], &want);
    }

    #[test]
    fn what_the_last_frame_did_not_see_keeps_the_decoded_colour() {
        let (h, w) = (8, 12);
        let last = pattern(h, w);
        let decoded = vec![7; h * w * 3];
        // Backing away 5 m from a wall 10 m off: the new frame's rim lies outside the last.
        let r = plain(&last, h, w);
        let (out, carried) = r.draw(&vec![15.0; h * w], [-5.0, 0.0, 0.0], &decoded);
        assert!(carried > 0 && carried < h * w, "{carried}");
        assert_eq!(
            &out[..3],
            &[7, 7, 7],
            "the corner came from outside the last frame"
        );
        // Hidden behind a nearer surface of the last frame: every pixel keeps the decoded one.
        let near = vec![2.0; h * w];
        let hidden = Reprojection {
            last_depth: Some(&near),
            ..r
        };
        let (out, carried) = hidden.draw(&vec![10.0; h * w], [0.0; 3], &decoded);
        assert_eq!((carried, out), (0, decoded));
    }
}
