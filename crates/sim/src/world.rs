//! A whole world of one seed: the ego's drive, the static decor along the roads (buildings,
//! poles, trees, parked cars), its colours, and the scene around each frame's camera.

use image::RgbImage;

use super::camera::{front_camera, FRONT_CAMERA};
use super::ego::{drive, Drive};
use super::options::{check_command, SimOptions};
use super::random::Rand;
use super::render::{render, ObjectKind, Palette, Scene, SceneBox, Sphere, MAX_DISTANCE};
use super::road::{Piece, Roads, Surface, WALK_OUT};
use super::sequence::{Frame, Motion, FUTURE_POSES, HISTORY_FRAMES};
use super::vehicle::{VEHICLE_HALF_LEN, VEHICLE_HALF_WIDTH};
use unidwm_core::domain::DrivingCommand;
use unidwm_core::error::{Error, Result};

const VEHICLE_HALF: [f32; 3] = [VEHICLE_HALF_LEN as f32, VEHICLE_HALF_WIDTH as f32, 0.75];

/// The world of one seed. Frames are numbered 0..=3 (history, oldest first) and 4 (next).
pub struct World {
    seed: u64,
    drive: Drive,
    boxes: Vec<SceneBox>,
    spheres: Vec<Sphere>,
    palette: Palette,
    vehicle_colors: Vec<[f32; 3]>,
}

fn rgb(r: &mut Rand, lo: [f64; 3], hi: [f64; 3]) -> [f32; 3] {
    [
        r.range(lo[0], hi[0]) as f32,
        r.range(lo[1], hi[1]) as f32,
        r.range(lo[2], hi[2]) as f32,
    ]
}

fn grey(r: &mut Rand, lo: f64, hi: f64, tint: f64) -> [f32; 3] {
    let g = r.range(lo, hi);
    [
        g as f32,
        (g * r.range(1.0 - tint, 1.0 + tint)) as f32,
        (g * r.range(1.0 - tint, 1.0 + tint)) as f32,
    ]
}

fn palette(seed: u64) -> Palette {
    let mut r = Rand::new(seed, "sim.palette");
    let grass = if r.chance(0.75) {
        rgb(&mut r, [0.15, 0.35, 0.08], [0.35, 0.55, 0.22])
    } else {
        rgb(&mut r, [0.42, 0.38, 0.22], [0.55, 0.48, 0.32])
    };
    Palette {
        asphalt: grey(&mut r, 0.22, 0.38, 0.04),
        marking: grey(&mut r, 0.85, 0.95, 0.02),
        kerb: grey(&mut r, 0.5, 0.62, 0.03),
        sidewalk: grey(&mut r, 0.66, 0.8, 0.05),
        grass,
        zenith: rgb(&mut r, [0.2, 0.4, 0.78], [0.45, 0.62, 0.95]),
        horizon: rgb(&mut r, [0.68, 0.76, 0.86], [0.82, 0.88, 0.97]),
        window: rgb(&mut r, [0.1, 0.13, 0.18], [0.2, 0.22, 0.3]),
    }
}

const FACADES: [[f32; 3]; 8] = [
    [0.78, 0.72, 0.62],
    [0.62, 0.36, 0.28],
    [0.85, 0.84, 0.8],
    [0.55, 0.56, 0.6],
    [0.74, 0.6, 0.42],
    [0.45, 0.5, 0.58],
    [0.9, 0.86, 0.7],
    [0.5, 0.42, 0.38],
];

const CAR_COLORS: [[f32; 3]; 8] = [
    [0.9, 0.9, 0.9],
    [0.12, 0.12, 0.13],
    [0.6, 0.62, 0.65],
    [0.7, 0.1, 0.08],
    [0.1, 0.22, 0.55],
    [0.12, 0.3, 0.18],
    [0.85, 0.7, 0.15],
    [0.35, 0.36, 0.4],
];

fn jitter(r: &mut Rand, c: [f32; 3], amp: f64) -> [f32; 3] {
    let k = r.range(1.0 - amp, 1.0 + amp) as f32;
    c.map(|v| (v * k).min(1.0))
}

/// Whether a footprint (centre, half sizes, yaw) lies on grass only.
fn footprint_clear(roads: &Roads, x: f64, y: f64, hx: f64, hy: f64, yaw: f64) -> bool {
    let (c, s) = (yaw.cos(), yaw.sin());
    let nx = (2.0 * hx / 2.0).ceil() as usize + 1;
    let ny = (2.0 * hy / 2.0).ceil() as usize + 1;
    for i in 0..=nx {
        for j in 0..=ny {
            let lx = -hx + 2.0 * hx * i as f64 / nx as f64;
            let ly = -hy + 2.0 * hy * j as f64 / ny as f64;
            if roads.surface(x + c * lx - s * ly, y + s * lx + c * ly) != Surface::Grass {
                return false;
            }
        }
    }
    true
}

fn decor(seed: u64, roads: &Roads) -> (Vec<SceneBox>, Vec<Sphere>) {
    let mut r = Rand::new(seed, "sim.decor");
    let mut boxes = Vec::new();
    let mut spheres = Vec::new();
    let facade_shift = r.below(FACADES.len());
    for (piece, _) in &roads.pieces {
        let (len, r_inner) = match *piece {
            Piece::Straight { len, .. } => (len, f64::INFINITY),
            Piece::Curve { r, .. } => (piece.length(), r - WALK_OUT),
            Piece::Junction { .. } => continue,
        };
        for side in [-1.0, 1.0] {
            buildings(
                &mut r,
                roads,
                piece,
                (len, r_inner),
                side,
                facade_shift,
                &mut boxes,
            );
            street_furniture(&mut r, roads, piece, len, side, &mut boxes, &mut spheres);
            // Parked vehicles at the kerb of straight roads.
            if let Piece::Straight { .. } = piece {
                let mut a = r.range(5.0, 40.0);
                while a < len - 6.0 {
                    let park = r.chance(0.5);
                    let color = CAR_COLORS[r.below(CAR_COLORS.len())];
                    let (x, y, h) = piece.local_to_world(a, side * 3.9);
                    a += r.range(8.0, 40.0);
                    if park {
                        boxes.push(SceneBox {
                            center: [x as f32, y as f32, VEHICLE_HALF[2]],
                            half: VEHICLE_HALF,
                            yaw: h as f32,
                            color,
                            kind: ObjectKind::Vehicle,
                        });
                    }
                }
            }
        }
    }
    (boxes, spheres)
}

/// The buildings behind one side's sidewalk of a road piece of length `len` (`r_inner`: the
/// inner radius of a curve, infinite on a straight), in the order the seed draws them.
fn buildings(
    r: &mut Rand,
    roads: &Roads,
    piece: &Piece,
    (len, r_inner): (f64, f64),
    side: f64,
    facade_shift: usize,
    boxes: &mut Vec<SceneBox>,
) {
    // Buildings behind the sidewalk.
    let mut a = r.range(0.0, 8.0);
    loop {
        let w = r.range(8.0, 25.0);
        if a + w > len {
            break;
        }
        let depth = r.range(8.0, 18.0);
        let height = r.range(6.0, 25.0);
        let sagitta = w * w / (8.0 * r_inner.max(10.0));
        let setback = r.range(0.5, 4.0) + sagitta;
        let d = side * (WALK_OUT + setback + depth / 2.0);
        let (x, y, h) = piece.local_to_world(a + w / 2.0, d);
        let base = FACADES[(r.below(4) + facade_shift) % FACADES.len()];
        let color = jitter(r, base, 0.12);
        if footprint_clear(roads, x, y, w / 2.0, depth / 2.0, h) {
            boxes.push(SceneBox {
                center: [x as f32, y as f32, (height / 2.0) as f32],
                half: [
                    (w / 2.0) as f32,
                    (depth / 2.0) as f32,
                    (height / 2.0) as f32,
                ],
                yaw: h as f32,
                color,
                kind: ObjectKind::Building,
            });
        }
        a += w + if r.chance(0.15) {
            r.range(10.0, 25.0)
        } else {
            r.range(0.5, 6.0)
        };
    }
}

/// The poles and trees on one side's sidewalk of a road piece.
fn street_furniture(
    r: &mut Rand,
    roads: &Roads,
    piece: &Piece,
    len: f64,
    side: f64,
    boxes: &mut Vec<SceneBox>,
    spheres: &mut Vec<Sphere>,
) {
    let mut a = r.range(2.0, 15.0);
    while a < len - 2.0 {
        let (x, y, h) = piece.local_to_world(a, side * 5.6);
        let tree = r.chance(0.55);
        let tall = r.range(0.0, 1.0);
        let size = r.range(0.0, 1.0);
        let shade = r.range(0.8, 1.15) as f32;
        a += r.range(10.0, 30.0);
        if roads.surface(x, y) != Surface::Sidewalk {
            continue;
        }
        if tree {
            let th = 2.0 + 1.5 * tall;
            let radius = 1.4 + 1.0 * size;
            boxes.push(SceneBox {
                center: [x as f32, y as f32, (th / 2.0) as f32],
                half: [0.15, 0.15, (th / 2.0) as f32],
                yaw: h as f32,
                color: [0.36, 0.25, 0.16],
                kind: ObjectKind::Trunk,
            });
            spheres.push(Sphere {
                center: [x as f32, y as f32, (th + 0.7 * radius) as f32],
                radius: radius as f32,
                color: [0.16 * shade, 0.4 * shade, 0.14 * shade],
            });
        } else {
            let ph = 5.0 + 3.0 * tall;
            boxes.push(SceneBox {
                center: [x as f32, y as f32, (ph / 2.0) as f32],
                half: [0.1, 0.1, (ph / 2.0) as f32],
                yaw: h as f32,
                color: [0.42 * shade, 0.43 * shade, 0.45 * shade],
                kind: ObjectKind::Pole,
            });
        }
    }
}

/// The camera-to-frame transform of an ego at (x, y, yaw) in that frame.
fn camera_pose(x: f64, y: f64, yaw: f64) -> [f32; 12] {
    FRONT_CAMERA.camera_to_frame(x, y, yaw)
}

/// The last frame a world renders: 4 s (every future pose) after the last history frame.
pub const LAST_FRAME: usize = HISTORY_FRAMES - 1 + FUTURE_POSES;

impl World {
    /// Builds the world of `seed` (an intersection with that turn when `command` is given).
    pub fn new(seed: u64, command: Option<DrivingCommand>) -> Result<Self> {
        check_command(command)?;
        Ok(Self::with_drive(seed, drive(seed, command)))
    }

    /// The world of `seed` around a drive of it (its decor follows the drive's roads).
    pub(crate) fn with_drive(seed: u64, drive: Drive) -> Self {
        let (boxes, spheres) = decor(seed, &drive.route.roads);
        let mut r = Rand::new(seed, "sim.vehicles");
        let n = 1 + drive.route.movers.len();
        let vehicle_colors = (0..n)
            .map(|_| CAR_COLORS[r.below(CAR_COLORS.len())])
            .collect();
        Self {
            seed,
            drive,
            boxes,
            spheres,
            palette: palette(seed),
            vehicle_colors,
        }
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    pub fn motion(&self) -> Motion {
        self.drive.motion(self.seed)
    }

    pub(crate) fn drive(&self) -> &Drive {
        &self.drive
    }

    /// The static decor: buildings, poles, tree trunks and parked vehicles.
    pub(crate) fn static_boxes(&self) -> &[SceneBox] {
        &self.boxes
    }

    fn check_frame(frame: usize) -> Result<()> {
        if frame > LAST_FRAME {
            return Err(Error::invalid(format!(
                "sim: frame {frame} out of range (0..=3 history, 4..={LAST_FRAME} future)"
            )));
        }
        Ok(())
    }

    /// The ego's world pose (x, y, yaw) at a frame.
    pub fn ego_pose(&self, frame: usize) -> Result<[f64; 3]> {
        Self::check_frame(frame)?;
        let st = &self.drive.steps[self.drive.frame_step(frame)];
        Ok([st.x, st.y, st.yaw])
    }

    /// Camera-to-world transform (row-major 3x4) at a frame.
    pub fn cam_to_world(&self, frame: usize) -> Result<[f32; 12]> {
        let [x, y, yaw] = self.ego_pose(frame)?;
        Ok(camera_pose(x, y, yaw))
    }

    /// Camera-to-reference (last history ego frame) transform at a frame.
    pub fn cam_to_ref(&self, frame: usize) -> Result<[f32; 12]> {
        Self::check_frame(frame)?;
        let [x, y, h] = self.drive.relative_pose(self.drive.frame_step(frame));
        Ok(camera_pose(x, y, h))
    }

    /// Everything within [`MAX_DISTANCE`] of (and not behind) the frame's camera.
    pub fn scene(&self, frame: usize) -> Result<Scene> {
        let m = self.cam_to_world(frame)?;
        Ok(self.scene_at(&m, self.drive.frame_step(frame)))
    }

    /// Everything within [`MAX_DISTANCE`] of (and not behind) a camera at `m` (camera to world),
    /// the other vehicles where they are at sub-step `step`.
    fn scene_at(&self, m: &[f32; 12], step: usize) -> Scene {
        let (cx, cy) = (m[3], m[7]);
        let (fx, fy) = (m[2], m[6]);
        let near = |p: [f32; 3], radius: f32| {
            let (dx, dy) = (p[0] - cx, p[1] - cy);
            (dx * dx + dy * dy).sqrt() - radius < MAX_DISTANCE && dx * fx + dy * fy > -radius
        };
        let mut boxes: Vec<SceneBox> = self
            .boxes
            .iter()
            .filter(|b| {
                near(
                    b.center,
                    (b.half[0] * b.half[0] + b.half[1] * b.half[1]).sqrt(),
                )
            })
            .copied()
            .collect();
        for (i, (x, y, h)) in self.drive.vehicles(step).into_iter().enumerate() {
            let b = SceneBox {
                center: [x as f32, y as f32, VEHICLE_HALF[2]],
                half: VEHICLE_HALF,
                yaw: h as f32,
                color: self.vehicle_colors[i.min(self.vehicle_colors.len() - 1)],
                kind: ObjectKind::Vehicle,
            };
            if near(b.center, 2.5) {
                boxes.push(b);
            }
        }
        let spheres = self
            .spheres
            .iter()
            .filter(|s| near(s.center, s.radius))
            .copied()
            .collect();
        let (cx, cy) = (cx as f64, cy as f64);
        let roads = self
            .drive
            .route
            .roads
            .pieces
            .iter()
            .filter(|(_, b)| {
                let dx = (b[0] - cx).max(cx - b[2]).max(0.0);
                let dy = (b[1] - cy).max(cy - b[3]).max(0.0);
                dx.hypot(dy) < MAX_DISTANCE as f64
            })
            .copied()
            .collect();
        Scene::new(boxes, spheres, roads, self.palette)
    }

    /// The RGB image of the front camera of an ego at world pose `[x, y, yaw]` at sub-step
    /// `step` (the other vehicles where they are then).
    pub(crate) fn render_rgb_at(
        &self,
        pose: [f64; 3],
        step: usize,
        opts: &SimOptions,
    ) -> Result<RgbImage> {
        opts.validate()?;
        let m = camera_pose(pose[0], pose[1], pose[2]);
        let scene = self.scene_at(&m, step);
        let cam = front_camera(opts.height, opts.width);
        let (rgb, _, _) = render(&scene, &cam, &m, opts.supersample, false);
        RgbImage::from_raw(opts.width as u32, opts.height as u32, rgb)
            .ok_or_else(|| Error::internal("the renderer returned an image of the wrong size"))
    }

    /// Renders a frame (0..=3 history, 4 the next, up to [`LAST_FRAME`] 4 s on).
    pub fn render(&self, frame: usize, opts: &SimOptions) -> Result<Frame> {
        let (rgb, depth, points) = self.render_layers(frame, opts, true)?;
        Ok(Frame {
            height: opts.height,
            width: opts.width,
            rgb,
            depth,
            points,
            cam_to_ref: self.cam_to_ref(frame)?,
        })
    }

    /// The RGB image of a frame alone: [`World::render`]'s, without the depth and points.
    pub fn render_rgb(&self, frame: usize, opts: &SimOptions) -> Result<RgbImage> {
        let (rgb, _, _) = self.render_layers(frame, opts, false)?;
        RgbImage::from_raw(opts.width as u32, opts.height as u32, rgb)
            .ok_or_else(|| Error::internal("the renderer returned an image of the wrong size"))
    }

    fn render_layers(
        &self,
        frame: usize,
        opts: &SimOptions,
        geometry: bool,
    ) -> Result<(Vec<u8>, Vec<f32>, Vec<f32>)> {
        opts.validate()?;
        let scene = self.scene(frame)?;
        let cam = front_camera(opts.height, opts.width);
        Ok(render(
            &scene,
            &cam,
            &self.cam_to_world(frame)?,
            opts.supersample,
            geometry,
        ))
    }
}
