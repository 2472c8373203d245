//! Ray casting: exact ray-box, ray-sphere and ray-plane (ground, raised kerbs and sidewalks)
//! intersections, materials with procedural detail (markings, windows, ground noise), Lambert
//! shading from a fixed sun, a sky gradient and slight distance fog.

use rayon::prelude::*;

use super::road::{surface_of, Piece, Surface};
use unidwm_core::camera::Camera;

const RAISE: f32 = super::road::RAISE as f32;

/// Nothing is hit beyond this distance (m): sky.
pub const MAX_DISTANCE: f32 = 120.0;
const AMBIENT: f32 = 0.5;
const DIFFUSE: f32 = 0.55;
/// Direction towards the sun in the world frame (unit).
const SUN: [f32; 3] = [0.334_219, -0.417_774, 0.844_997];

/// What a box is, for its material.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectKind {
    Building,
    Vehicle,
    Pole,
    Trunk,
}

/// A box standing on the ground, rotated by `yaw` about z: world `center`, `half` extents
/// along its local axes (x along the yaw direction).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneBox {
    pub center: [f32; 3],
    pub half: [f32; 3],
    pub yaw: f32,
    /// Linear RGB in [0, 1].
    pub color: [f32; 3],
    pub kind: ObjectKind,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sphere {
    pub center: [f32; 3],
    pub radius: f32,
    pub color: [f32; 3],
}

/// Colours of one world.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Palette {
    pub asphalt: [f32; 3],
    pub marking: [f32; 3],
    pub kerb: [f32; 3],
    pub sidewalk: [f32; 3],
    pub grass: [f32; 3],
    pub zenith: [f32; 3],
    pub horizon: [f32; 3],
    pub window: [f32; 3],
}

/// What a ray hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HitKind {
    /// The ground (z = 0) or the top of a kerb or sidewalk (z = [`super::RAISE`]).
    Ground(Surface),
    /// The vertical face of a kerb.
    KerbSide,
    /// `Scene::boxes[i]`.
    Box(usize),
    /// `Scene::spheres[i]`.
    Sphere(usize),
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Ray parameter: the hit is at origin + t * dir (for camera rays with z = 1, the z-depth).
    pub t: f32,
    pub kind: HitKind,
    /// Unit surface normal (world frame).
    pub normal: [f32; 3],
    /// Unshaded material colour at the hit.
    pub color: [f32; 3],
}

/// The objects and roads around one camera position, in the world frame.
#[derive(Debug, Clone)]
pub struct Scene {
    pub boxes: Vec<SceneBox>,
    pub spheres: Vec<Sphere>,
    pub(crate) roads: Vec<(Piece, [f64; 4])>,
    pub(crate) palette: Palette,
    /// cos / sin of each box's yaw.
    rot: Vec<(f32, f32)>,
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn scale(c: [f32; 3], k: f32) -> [f32; 3] {
    [c[0] * k, c[1] * k, c[2] * k]
}

fn lerp(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// A hash of an integer cell to [0, 1).
fn hash2(i: i64, j: i64, salt: u64) -> f32 {
    let mut h = (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ (j as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f)
        ^ salt;
    h ^= h >> 29;
    h = h.wrapping_mul(0xbf58_476d_1ce4_e5b9);
    h ^= h >> 32;
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// Colour noise of `amp` on cells of `cell` metres.
fn noisy(c: [f32; 3], x: f32, y: f32, cell: f32, amp: f32, salt: u64) -> [f32; 3] {
    let n = hash2((x / cell).floor() as i64, (y / cell).floor() as i64, salt);
    scale(c, 1.0 + amp * (n - 0.5))
}

fn fract(x: f32) -> f32 {
    x - x.floor()
}

impl Scene {
    pub(crate) fn new(
        boxes: Vec<SceneBox>,
        spheres: Vec<Sphere>,
        roads: Vec<(Piece, [f64; 4])>,
        palette: Palette,
    ) -> Self {
        let rot = boxes.iter().map(|b| (b.yaw.cos(), b.yaw.sin())).collect();
        Self {
            boxes,
            spheres,
            roads,
            palette,
            rot,
        }
    }

    /// The ground surface under (x, y).
    pub fn surface(&self, x: f32, y: f32) -> Surface {
        surface_of(self.roads.iter(), x as f64, y as f64)
    }

    /// The nearest hit of the ray origin + t * dir (t > 0) within [`MAX_DISTANCE`] metres.
    pub fn trace(&self, origin: [f32; 3], dir: [f32; 3]) -> Option<Hit> {
        let boxes: Vec<usize> = (0..self.boxes.len()).collect();
        let spheres: Vec<usize> = (0..self.spheres.len()).collect();
        self.trace_among(origin, dir, &boxes, &spheres)
    }

    fn hit_box(&self, i: usize, o: [f32; 3], d: [f32; 3]) -> Option<(f32, [f32; 3], [f32; 3])> {
        let b = &self.boxes[i];
        let (c, s) = self.rot[i];
        let (ox, oy, oz) = (o[0] - b.center[0], o[1] - b.center[1], o[2] - b.center[2]);
        let lo = [c * ox + s * oy, -s * ox + c * oy, oz];
        let ld = [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]];
        let mut tmin = f32::NEG_INFINITY;
        let mut tmax = f32::INFINITY;
        let mut axis = 0;
        for k in 0..3 {
            if ld[k].abs() < 1e-12 {
                if lo[k].abs() > b.half[k] {
                    return None;
                }
                continue;
            }
            let inv = 1.0 / ld[k];
            let t1 = (-b.half[k] - lo[k]) * inv;
            let t2 = (b.half[k] - lo[k]) * inv;
            let (ta, tb) = if t1 < t2 { (t1, t2) } else { (t2, t1) };
            if ta > tmin {
                tmin = ta;
                axis = k;
            }
            tmax = tmax.min(tb);
            if tmin > tmax {
                return None;
            }
        }
        if tmin <= 1e-4 {
            return None;
        }
        let sign = if ld[axis] > 0.0 { -1.0 } else { 1.0 };
        let normal = match axis {
            0 => [c * sign, s * sign, 0.0],
            1 => [-s * sign, c * sign, 0.0],
            _ => [0.0, 0.0, sign],
        };
        let lp = [
            lo[0] + tmin * ld[0] + b.half[0],
            lo[1] + tmin * ld[1] + b.half[1],
            lo[2] + tmin * ld[2] + b.half[2],
        ];
        let color = match (b.kind, axis) {
            (ObjectKind::Building, 0 | 1) => {
                let a = if axis == 0 { lp[1] } else { lp[0] };
                let z = lp[2];
                let wa = fract(a / 3.0);
                let wz = fract(z / 3.2);
                if (0.3..0.75).contains(&wa)
                    && (0.35..0.8).contains(&wz)
                    && z > 2.0
                    && z < 2.0 * b.half[2] - 0.8
                {
                    self.palette.window
                } else {
                    b.color
                }
            }
            (ObjectKind::Vehicle, 0 | 1) if (0.8..1.3).contains(&lp[2]) => [0.08, 0.09, 0.11],
            _ => b.color,
        };
        Some((tmin, normal, color))
    }

    fn hit_sphere(&self, i: usize, o: [f32; 3], d: [f32; 3]) -> Option<(f32, [f32; 3])> {
        let sp = &self.spheres[i];
        let oc = [
            o[0] - sp.center[0],
            o[1] - sp.center[1],
            o[2] - sp.center[2],
        ];
        let a = dot(d, d);
        let b = dot(oc, d);
        let c = dot(oc, oc) - sp.radius * sp.radius;
        let disc = b * b - a * c;
        if disc < 0.0 {
            return None;
        }
        let t = (-b - disc.sqrt()) / a;
        if t <= 1e-4 {
            return None;
        }
        let inv = 1.0 / sp.radius;
        Some((
            t,
            [
                (oc[0] + t * d[0]) * inv,
                (oc[1] + t * d[1]) * inv,
                (oc[2] + t * d[2]) * inv,
            ],
        ))
    }

    fn ground_color(&self, s: Surface, x: f32, y: f32) -> [f32; 3] {
        let p = &self.palette;
        match s {
            Surface::Road => noisy(p.asphalt, x, y, 0.5, 0.12, 1),
            Surface::Marking => p.marking,
            Surface::Kerb => noisy(p.kerb, x, y, 0.5, 0.08, 2),
            Surface::Sidewalk => noisy(p.sidewalk, x, y, 1.0, 0.1, 3),
            Surface::Grass => noisy(p.grass, x, y, 0.8, 0.25, 4),
        }
    }

    /// The nearest hit among the given boxes and spheres and the ground.
    fn trace_among(
        &self,
        o: [f32; 3],
        d: [f32; 3],
        boxes: &[usize],
        spheres: &[usize],
    ) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut best_t = f32::INFINITY;
        for &i in boxes {
            if let Some((t, normal, color)) = self.hit_box(i, o, d) {
                if t < best_t {
                    best_t = t;
                    best = Some(Hit {
                        t,
                        kind: HitKind::Box(i),
                        normal,
                        color,
                    });
                }
            }
        }
        for &i in spheres {
            if let Some((t, normal)) = self.hit_sphere(i, o, d) {
                if t < best_t {
                    best_t = t;
                    best = Some(Hit {
                        t,
                        kind: HitKind::Sphere(i),
                        normal,
                        color: self.spheres[i].color,
                    });
                }
            }
        }
        if d[2] < 0.0 && o[2] > RAISE {
            let t1 = (RAISE - o[2]) / d[2];
            if t1 < best_t {
                let p1 = [o[0] + t1 * d[0], o[1] + t1 * d[1]];
                let s1 = self.surface(p1[0], p1[1]);
                if s1.raised() {
                    best = Some(Hit {
                        t: t1,
                        kind: HitKind::Ground(s1),
                        normal: [0.0, 0.0, 1.0],
                        color: self.ground_color(s1, p1[0], p1[1]),
                    });
                } else {
                    let t0 = -o[2] / d[2];
                    if t0 < best_t {
                        let p0 = [o[0] + t0 * d[0], o[1] + t0 * d[1]];
                        let s0 = self.surface(p0[0], p0[1]);
                        if s0.raised() {
                            // Entered the raised slab through its side: find the crossing.
                            let (mut lo, mut hi) = (t1, t0);
                            for _ in 0..10 {
                                let m = 0.5 * (lo + hi);
                                if self.surface(o[0] + m * d[0], o[1] + m * d[1]).raised() {
                                    hi = m;
                                } else {
                                    lo = m;
                                }
                            }
                            let h = (d[0] * d[0] + d[1] * d[1]).sqrt().max(1e-12);
                            best = Some(Hit {
                                t: hi,
                                kind: HitKind::KerbSide,
                                normal: [-d[0] / h, -d[1] / h, 0.0],
                                color: scale(self.palette.kerb, 0.85),
                            });
                        } else {
                            best = Some(Hit {
                                t: t0,
                                kind: HitKind::Ground(s0),
                                normal: [0.0, 0.0, 1.0],
                                color: self.ground_color(s0, p0[0], p0[1]),
                            });
                        }
                    }
                }
            }
        }
        best.filter(|h| h.t * dot(d, d).sqrt() <= MAX_DISTANCE)
    }

    fn sky(&self, d: [f32; 3]) -> [f32; 3] {
        let e = d[2] / dot(d, d).sqrt();
        let k = (e / 0.45).clamp(0.0, 1.0).sqrt();
        lerp(self.palette.horizon, self.palette.zenith, k)
    }

    fn shade(&self, hit: &Hit, d: [f32; 3]) -> [f32; 3] {
        let l = AMBIENT + DIFFUSE * dot(hit.normal, SUN).max(0.0);
        let c = scale(hit.color, l);
        let dist = hit.t * dot(d, d).sqrt() / MAX_DISTANCE;
        lerp(c, self.palette.horizon, 0.45 * dist * dist)
    }
}

/// Screen-space bounds (u0, v0, u1, v1) in continuous pixel coordinates of a set of world
/// points; None when all are behind the camera, the whole plane when some are.
fn screen_bounds(
    corners: impl Iterator<Item = [f32; 3]>,
    cam: &Camera,
    r: &[[f32; 3]; 3],
    t: [f32; 3],
) -> Option<[f32; 4]> {
    let mut b = [
        f32::INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NEG_INFINITY,
    ];
    let mut behind = 0;
    let mut n = 0;
    for p in corners {
        n += 1;
        let q = [p[0] - t[0], p[1] - t[1], p[2] - t[2]];
        // Camera coordinates: R^T (p - t).
        let x = r[0][0] * q[0] + r[1][0] * q[1] + r[2][0] * q[2];
        let y = r[0][1] * q[0] + r[1][1] * q[1] + r[2][1] * q[2];
        let z = r[0][2] * q[0] + r[1][2] * q[1] + r[2][2] * q[2];
        if z < 0.05 {
            behind += 1;
            continue;
        }
        let u = cam.fx * x / z + cam.cx;
        let v = cam.fy * y / z + cam.cy;
        b = [b[0].min(u), b[1].min(v), b[2].max(u), b[3].max(v)];
    }
    if behind == n {
        None
    } else if behind > 0 {
        Some([
            f32::NEG_INFINITY,
            f32::NEG_INFINITY,
            f32::INFINITY,
            f32::INFINITY,
        ])
    } else {
        let m = 1e-3;
        Some([b[0] - m, b[1] - m, b[2] + m, b[3] + m])
    }
}

/// The bounds in `objects` that overlap `span` (u0, v0, u1, v1), in order.
fn overlapping(objects: &[(usize, [f32; 4])], span: [f32; 4], out: &mut Vec<(usize, [f32; 4])>) {
    out.clear();
    out.extend(
        objects
            .iter()
            .filter(|(_, b)| {
                b[0] <= span[2] && b[2] >= span[0] && b[1] <= span[3] && b[3] >= span[1]
            })
            .copied(),
    );
}

/// The indices of the bounds in `objects` that contain the point (u, v), in order.
fn covering(objects: &[(usize, [f32; 4])], u: f32, v: f32, out: &mut Vec<usize>) {
    out.clear();
    out.extend(
        objects
            .iter()
            .filter(|(_, b)| b[0] <= u && u <= b[2] && b[1] <= v && v <= b[3])
            .map(|(i, _)| *i),
    );
}

/// The screen rectangles of the scene's boxes and spheres (those in front of the camera), by
/// object index: what a row and then a pixel narrow down to the objects they may see.
fn object_bounds(scene: &Scene, cam: &Camera, r: &[[f32; 3]; 3], o: [f32; 3]) -> ObjectBounds {
    let box_bounds: Vec<(usize, [f32; 4])> = scene
        .boxes
        .iter()
        .enumerate()
        .filter_map(|(i, b)| {
            let (c, s) = scene.rot[i];
            let corners = (0..8).map(move |k| {
                let lx = if k & 1 == 0 { -b.half[0] } else { b.half[0] };
                let ly = if k & 2 == 0 { -b.half[1] } else { b.half[1] };
                let lz = if k & 4 == 0 { -b.half[2] } else { b.half[2] };
                [
                    b.center[0] + c * lx - s * ly,
                    b.center[1] + s * lx + c * ly,
                    b.center[2] + lz,
                ]
            });
            screen_bounds(corners, cam, r, o).map(|bb| (i, bb))
        })
        .collect();
    let sphere_bounds: Vec<(usize, [f32; 4])> = scene
        .spheres
        .iter()
        .enumerate()
        .filter_map(|(i, sp)| {
            let corners = (0..8).map(move |k| {
                let f = |bit: usize| if k & bit == 0 { -sp.radius } else { sp.radius };
                [
                    sp.center[0] + f(1),
                    sp.center[1] + f(2),
                    sp.center[2] + f(4),
                ]
            });
            screen_bounds(corners, cam, r, o).map(|bb| (i, bb))
        })
        .collect();
    (box_bounds, sphere_bounds)
}

/// Screen rectangles `[u0, v0, u1, v1]` of boxes and of spheres, each with its object's index.
type ObjectBounds = (Vec<(usize, [f32; 4])>, Vec<(usize, [f32; 4])>);

/// Renders RGB (s x s supersampled) of a camera at `cam_to_world` and, with `geometry`, its
/// z-depth and point map (empty without: at s > 1 they cost a trace per pixel of their own).
pub(crate) fn render(
    scene: &Scene,
    cam: &Camera,
    cam_to_world: &[f32; 12],
    ss: usize,
    geometry: bool,
) -> (Vec<u8>, Vec<f32>, Vec<f32>) {
    let m = cam_to_world;
    let r = [[m[0], m[1], m[2]], [m[4], m[5], m[6]], [m[8], m[9], m[10]]];
    let o = [m[3], m[7], m[11]];
    let to_world = |ray: [f32; 3]| {
        [
            r[0][0] * ray[0] + r[0][1] * ray[1] + r[0][2] * ray[2],
            r[1][0] * ray[0] + r[1][1] * ray[1] + r[1][2] * ray[2],
            r[2][0] * ray[0] + r[2][1] * ray[1] + r[2][2] * ray[2],
        ]
    };
    let (box_bounds, sphere_bounds) = object_bounds(scene, cam, &r, o);
    let (w, h) = (cam.width, cam.height);
    let inv_ss = 1.0 / ss as f32;
    let rows: Vec<(Vec<u8>, Vec<f32>, Vec<f32>)> = (0..h)
        .into_par_iter()
        .map(|v| {
            let (v0, v1) = (v as f32, v as f32 + 1.0);
            let row = [f32::NEG_INFINITY, v0, f32::INFINITY, v1];
            let (mut row_boxes, mut row_spheres) = (Vec::new(), Vec::new());
            overlapping(&box_bounds, row, &mut row_boxes);
            overlapping(&sphere_bounds, row, &mut row_spheres);
            let (mut pixel_boxes, mut pixel_spheres) = (Vec::new(), Vec::new());
            let (mut bx, mut sx) = (Vec::new(), Vec::new());
            let mut rgb = Vec::with_capacity(w * 3);
            let (mut depth, mut points) = (Vec::new(), Vec::new());
            for u in 0..w {
                // A pixel's samples lie in [u, u + 1]: narrowing the row's lists to that span
                // first leaves each sample the same objects, in the same order, to test.
                let span = [u as f32, v0, u as f32 + 1.0, v1];
                overlapping(&row_boxes, span, &mut pixel_boxes);
                overlapping(&row_spheres, span, &mut pixel_spheres);
                let mut trace = |uf: f32, vf: f32| {
                    covering(&pixel_boxes, uf, vf, &mut bx);
                    covering(&pixel_spheres, uf, vf, &mut sx);
                    let d = to_world(cam.ray_at(uf, vf));
                    (scene.trace_among(o, d, &bx, &sx), d)
                };
                let mut acc = [0f32; 3];
                let mut centre = None;
                for j in 0..ss {
                    for i in 0..ss {
                        let uf = u as f32 + (i as f32 + 0.5) * inv_ss;
                        let vf = v as f32 + (j as f32 + 0.5) * inv_ss;
                        let (hit, d) = trace(uf, vf);
                        if ss == 1 {
                            centre = Some(hit);
                        }
                        let c = match hit {
                            Some(hit) => scene.shade(&hit, d),
                            None => scene.sky(d),
                        };
                        acc = [acc[0] + c[0], acc[1] + c[1], acc[2] + c[2]];
                    }
                }
                let k = inv_ss * inv_ss * 255.0;
                rgb.extend(acc.map(|c| (c * k + 0.5).clamp(0.0, 255.0) as u8));
                if !geometry {
                    continue;
                }
                let ray = cam.ray(u, v);
                let hit = centre.unwrap_or_else(|| trace(u as f32 + 0.5, v as f32 + 0.5).0);
                let z = hit.map_or(0.0, |h| h.t);
                depth.push(z);
                points.extend([z * ray[0], z * ray[1], z * ray[2]]);
            }
            (rgb, depth, points)
        })
        .collect();
    let mut rgb = Vec::with_capacity(w * h * 3);
    let mut depth = Vec::with_capacity(w * h);
    let mut points = Vec::with_capacity(w * h * 3);
    for (a, b, c) in rows {
        rgb.extend(a);
        depth.extend(b);
        points.extend(c);
    }
    (rgb, depth, points)
}
