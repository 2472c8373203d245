//! An episode as an animated PNG a person can watch: one frame per plan (2 frames per second
//! of sim time, played in real time), each the front camera from the ego's actual pose with
//! the plan drawn on the road, beside a bird's-eye view (heading up) of the road, the other
//! vehicles and static objects, the ego, its trail so far and its plan.

use std::io::BufWriter;
use std::path::Path;

use image::{Rgb, RgbImage};

use super::{EpisodeRecord, PLAN_STEP_S};
use crate::footprints::{ego_corners, track_corners};
use unidwm_core::camera::inverse_transform_point;
use unidwm_core::error::{Error, Result};
use unidwm_sim::{front_camera, mount_transform, Episode, SimOptions, Surface};

/// The bird's-eye view: pixels a side, metres per pixel, and the ego's place (pixels from the
/// top: more road ahead than behind).
const BEV_SIZE: u32 = 256;
const BEV_M_PER_PX: f64 = 0.35;
const BEV_EGO_ROW: f64 = 0.7;
/// The front camera's size in the animation (twice the served frames, for the eye).
const CAMERA_OPTIONS: SimOptions = SimOptions {
    height: 256,
    width: 448,
    supersample: 1,
    command: None,
};
const PLAN_COLOUR: Rgb<u8> = Rgb([0, 230, 255]);
const TRAIL_COLOUR: Rgb<u8> = Rgb([255, 210, 0]);
const EGO_COLOUR: Rgb<u8> = Rgb([230, 40, 40]);
const VEHICLE_COLOUR: Rgb<u8> = Rgb([60, 110, 230]);
const STATIC_COLOUR: Rgb<u8> = Rgb([150, 100, 60]);

/// A plan pose of step `k` (ego frame of its pose) in the episode frame.
fn to_episode([x0, y0, h0]: [f64; 3], p: [f32; 3]) -> [f64; 3] {
    let (c, s) = (h0.cos(), h0.sin());
    let (x, y) = (f64::from(p[0]), f64::from(p[1]));
    [x0 + c * x - s * y, y0 + s * x + c * y, h0 + f64::from(p[2])]
}

fn surface_colour(s: Surface) -> Rgb<u8> {
    match s {
        Surface::Road => Rgb([70, 70, 75]),
        Surface::Marking => Rgb([235, 235, 235]),
        Surface::Kerb => Rgb([170, 170, 170]),
        Surface::Sidewalk => Rgb([130, 130, 125]),
        Surface::Grass => Rgb([70, 120, 60]),
    }
}

/// Maps episode-frame points to the pixels of a bird's-eye view centred on `pose`.
struct BevFrame {
    pose: [f64; 3],
}

impl BevFrame {
    fn pixel(&self, p: [f64; 2]) -> [f64; 2] {
        let [x0, y0, h0] = self.pose;
        let (dx, dy) = (p[0] - x0, p[1] - y0);
        let (c, s) = (h0.cos(), h0.sin());
        let (fwd, left) = (c * dx + s * dy, -s * dx + c * dy);
        let size = f64::from(BEV_SIZE);
        [
            size / 2.0 - left / BEV_M_PER_PX,
            size * BEV_EGO_ROW - fwd / BEV_M_PER_PX,
        ]
    }

    fn point(&self, u: f64, v: f64) -> [f64; 2] {
        let [x0, y0, h0] = self.pose;
        let size = f64::from(BEV_SIZE);
        let left = (size / 2.0 - u) * BEV_M_PER_PX;
        let fwd = (size * BEV_EGO_ROW - v) * BEV_M_PER_PX;
        let (c, s) = (h0.cos(), h0.sin());
        [x0 + c * fwd - s * left, y0 + s * fwd + c * left]
    }
}

/// Fills the convex quadrilateral `q` (pixels, in order).
fn fill_quad(img: &mut RgbImage, q: &[[f64; 2]; 4], colour: Rgb<u8>) {
    let (w, h) = (img.width() as f64, img.height() as f64);
    let lo = |i: usize| q.iter().map(|p| p[i]).fold(f64::INFINITY, f64::min);
    let hi = |i: usize| q.iter().map(|p| p[i]).fold(f64::NEG_INFINITY, f64::max);
    let (u0, u1) = (lo(0).max(0.0) as u32, hi(0).min(w - 1.0).max(0.0) as u32);
    let (v0, v1) = (lo(1).max(0.0) as u32, hi(1).min(h - 1.0).max(0.0) as u32);
    let side = |a: [f64; 2], b: [f64; 2], p: [f64; 2]| {
        (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
    };
    for v in v0..=v1 {
        for u in u0..=u1 {
            let p = [u as f64 + 0.5, v as f64 + 0.5];
            let s = [0, 1, 2, 3].map(|i| side(q[i], q[(i + 1) % 4], p));
            if s.iter().all(|&x| x >= 0.0) || s.iter().all(|&x| x <= 0.0) {
                img.put_pixel(u, v, colour);
            }
        }
    }
}

/// A line `radius` pixels thick from `a` to `b`.
fn draw_line(img: &mut RgbImage, a: [f64; 2], b: [f64; 2], radius: i64, colour: Rgb<u8>) {
    let n = ((b[0] - a[0]).abs().max((b[1] - a[1]).abs()).ceil() as usize).clamp(1, 4096);
    for i in 0..=n {
        let f = i as f64 / n as f64;
        let (u, v) = (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]));
        for du in -radius..=radius {
            for dv in -radius..=radius {
                let (x, y) = (u as i64 + du, v as i64 + dv);
                if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
                    img.put_pixel(x as u32, y as u32, colour);
                }
            }
        }
    }
}

fn draw_path(img: &mut RgbImage, points: &[[f64; 2]], radius: i64, colour: Rgb<u8>) {
    for pair in points.windows(2) {
        draw_line(img, pair[0], pair[1], radius, colour);
    }
}

/// The bird's-eye view at step `k`.
fn bird_view(episode: &Episode, record: &EpisodeRecord, k: usize) -> RgbImage {
    let step = &record.steps[k];
    let frame = BevFrame { pose: step.pose };
    let mut img = RgbImage::from_fn(BEV_SIZE, BEV_SIZE, |u, v| {
        let p = frame.point(f64::from(u) + 0.5, f64::from(v) + 0.5);
        surface_colour(episode.surface(p))
    });
    for t in episode.tracks(step.t) {
        let colour = if t.vehicle {
            VEHICLE_COLOUR
        } else {
            STATIC_COLOUR
        };
        fill_quad(&mut img, &track_corners(&t).map(|c| frame.pixel(c)), colour);
    }
    let upto = (step.t / record.interval_s).round() as usize;
    let trail: Vec<[f64; 2]> = record.poses[..=upto.min(record.poses.len() - 1)]
        .iter()
        .map(|p| frame.pixel([p[0], p[1]]))
        .collect();
    draw_path(&mut img, &trail, 1, TRAIL_COLOUR);
    let mut plan = vec![frame.pixel([step.pose[0], step.pose[1]])];
    plan.extend(step.plan.iter().map(|p| {
        let q = to_episode(step.pose, *p);
        frame.pixel([q[0], q[1]])
    }));
    draw_path(&mut img, &plan, 1, PLAN_COLOUR);
    // The ego on top, so its plan does not hide it.
    fill_quad(
        &mut img,
        &ego_corners(step.pose).map(|c| frame.pixel(c)),
        EGO_COLOUR,
    );
    img
}

/// The front camera at step `k`, with the plan's poses on the ground joined by a line.
fn camera_view(episode: &Episode, record: &EpisodeRecord, k: usize) -> Result<RgbImage> {
    let step = &record.steps[k];
    let mut img = episode.render(step.pose, step.t, &CAMERA_OPTIONS)?;
    let cam = front_camera(CAMERA_OPTIONS.height, CAMERA_OPTIONS.width);
    let mount = mount_transform();
    let project = |p: [f32; 3]| {
        let c = inverse_transform_point(&mount, [p[0], p[1], 0.0]);
        // Behind or too close to the lens: off the picture.
        (c[2] > 1.0).then(|| {
            [
                f64::from(cam.fx * c[0] / c[2] + cam.cx),
                f64::from(cam.fy * c[1] / c[2] + cam.cy),
            ]
        })
    };
    let points: Vec<[f64; 2]> = std::iter::once([2.5, 0.0, 0.0])
        .chain(step.plan.iter().copied())
        .filter_map(project)
        .collect();
    draw_path(&mut img, &points, 1, PLAN_COLOUR);
    Ok(img)
}

/// Frame `k` of the animation: the camera and the bird's-eye view side by side.
pub fn animation_frame(episode: &Episode, record: &EpisodeRecord, k: usize) -> Result<RgbImage> {
    if k >= record.steps.len() {
        return Err(Error::internal(format!(
            "animation: step {k} of an episode of {}",
            record.steps.len()
        )));
    }
    let camera = camera_view(episode, record, k)?;
    let bev = bird_view(episode, record, k);
    let height = camera.height().max(bev.height());
    let mut out = RgbImage::from_pixel(camera.width() + 4 + bev.width(), height, Rgb([0; 3]));
    image::imageops::replace(&mut out, &camera, 0, 0);
    image::imageops::replace(&mut out, &bev, i64::from(camera.width()) + 4, 0);
    Ok(out)
}

/// Writes the episode's animation to `path` as an APNG, one frame per plan at its 0.5 s.
pub fn write_animation(path: &Path, episode: &Episode, record: &EpisodeRecord) -> Result<()> {
    let io = |e: std::io::Error| Error::io(path, e);
    let png = |e: png::EncodingError| Error::io(path, std::io::Error::other(e.to_string()));
    let frames = (0..record.steps.len())
        .map(|k| animation_frame(episode, record, k))
        .collect::<Result<Vec<_>>>()?;
    let first = frames
        .first()
        .ok_or_else(|| Error::internal("animation: an episode without a plan"))?;
    let file = std::fs::File::create(path).map_err(io)?;
    let mut encoder = png::Encoder::new(BufWriter::new(file), first.width(), first.height());
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_animated(frames.len() as u32, 0).map_err(png)?;
    // Real time: each frame stands for one plan's 0.5 s.
    let delay_ms = (PLAN_STEP_S * 1000.0).round() as u16;
    encoder.set_frame_delay(delay_ms, 1000).map_err(png)?;
    let mut writer = encoder.write_header().map_err(png)?;
    for frame in &frames {
        writer.write_image_data(frame.as_raw()).map_err(png)?;
    }
    writer.finish().map_err(png)
}
