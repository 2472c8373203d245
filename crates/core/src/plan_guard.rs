//! The plan checked against the model's own geometry: whatever stands in the path a plan
//! drives (the newest frame's predicted depth, unprojected through the camera, above the road)
//! bounds how far the plan may go before it stops. The trajectory DiT alone does not stop for
//! a car standing in its lane: it plans from the ego status, which in the closed loop is the
//! car's own and still cruising (`docs/closed_loop.md`). The guard keeps the plan's path and
//! slows its timing to a braking curve that stops short of the first obstacle on it, as a
//! path-speed decomposition does; a plan that already stops in time is left as it is.
//!
//! Every obstacle is taken as standing still. Behind a moving lead the guard therefore keeps
//! the gap a sudden stop of that lead would need, and in an open-loop plan it brakes where the
//! lead drives on (re-planned every half second, the closed loop drives only the first step of
//! that). Two ways of measuring an obstacle's speed from the model's own depth were built and
//! dropped: from the frame before, and a line through all four history frames. At the shipped
//! default's 64 x 112 the depth of a car 20-40 m ahead is 10-40 % long and its error moves
//! from frame to frame, so standing cars read as moving and the closed loop collided more
//! (`docs/closed_loop.md`).

use serde::{Deserialize, Serialize};

use crate::camera::CameraConfig;
use crate::domain::Pose;

/// The model's `plan_guard` section: the ego's size and how it brakes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanGuardConfig {
    /// Half the width of the corridor the ego sweeps along its path (its half width and a
    /// margin), metres.
    pub corridor_half_width_m: f32,
    /// The ego's front bumper ahead of its origin (the rear axle), metres.
    pub front_m: f32,
    /// How far short of an obstacle the front stops, metres.
    pub stop_gap_m: f32,
    /// Heights above the road of the points that count as obstacles: above the road's own
    /// depth errors, below bridges and signs.
    pub min_height_m: f32,
    pub max_height_m: f32,
    /// Pixels that must fall in the corridor before something counts as there: the
    /// `min_points`-th nearest is the obstacle, so a few stray depths stop nothing.
    pub min_points: usize,
    /// The braking the guard plans with when it has room, m/s^2; harder, up to `max_decel`,
    /// when it has less.
    pub decel_mps2: f32,
    pub max_decel_mps2: f32,
}

impl PlanGuardConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        let positive = [
            ("corridor_half_width_m", self.corridor_half_width_m),
            ("decel_mps2", self.decel_mps2),
            ("max_decel_mps2", self.max_decel_mps2),
        ];
        if let Some((name, v)) = positive.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
            return Err(format!("plan_guard.{name} must be positive, got {v}"));
        }
        let finite = [
            self.front_m,
            self.stop_gap_m,
            self.min_height_m,
            self.max_height_m,
        ];
        if finite.iter().any(|v| !v.is_finite()) || self.min_height_m >= self.max_height_m {
            return Err(
                "plan_guard: front_m, stop_gap_m and the heights must be finite, \
                        min_height_m below max_height_m"
                    .into(),
            );
        }
        if self.min_points == 0 || self.max_decel_mps2 < self.decel_mps2 {
            return Err(
                "plan_guard: min_points must be at least 1, max_decel_mps2 at least \
                        decel_mps2"
                    .into(),
            );
        }
        Ok(())
    }
}

/// What the guard found, and what it did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GuardOutcome {
    /// Distance along the plan's path from the ego's front to the first obstacle on it,
    /// metres; `None` when nothing stands on the path.
    pub obstacle_m: Option<f32>,
    /// Whether the plan was slowed to stop short of it.
    pub braked: bool,
}

/// The ground-plane positions `(x, y)`, in the ego frame of the frame, of the pixels of a
/// `height x width` depth map (z-depth, metres; 0 for sky) whose points stand between the
/// guard's heights above the road, below the horizon and ahead of the ego's front.
pub fn obstacle_points(
    camera: &CameraConfig,
    guard: &PlanGuardConfig,
    depth: &[f32],
    (height, width): (usize, usize),
) -> Vec<[f32; 2]> {
    let cam = camera.intrinsics(height, width);
    depth
        .iter()
        .enumerate()
        .filter(|(_, d)| d.is_finite() && **d > 0.0)
        .filter_map(|(i, &d)| {
            let r = cam.ray(i % width, i / width);
            // Camera (x right, y down, z forward), mounted level: ego x forward, y left, z up.
            let (x, y, z) = (camera.forward_m + d, -r[0] * d, camera.height_m - r[1] * d);
            // Below the horizon only: whatever stands on the road up to the camera's height
            // shows there, and the sky (no depth in truth, some in a decoder's) cannot. Ahead
            // of the front only: nothing nearer can be outside the ego.
            let standing = z >= guard.min_height_m && z <= guard.max_height_m;
            (r[1] > 0.0 && x > guard.front_m && standing).then_some([x, y])
        })
        .collect()
}

/// The path a plan drives: the origin, then its poses.
fn path_of(poses: &[Pose]) -> Vec<Pose> {
    std::iter::once([0.0; 3])
        .chain(poses.iter().copied())
        .collect()
}

/// Arc length at each vertex of a path.
fn arc_lengths(path: &[Pose]) -> Vec<f32> {
    let mut s = vec![0.0];
    for w in path.windows(2) {
        let step = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
        s.push(s.last().copied().unwrap_or(0.0) + step);
    }
    s
}

/// A point's arc length along `path` (extended straight past its end by `beyond` metres)
/// where it lies within `half_width` of it; `None` when it is off the corridor.
fn along_corridor(
    path: &[Pose],
    s: &[f32],
    p: [f32; 2],
    half_width: f32,
    beyond: f32,
) -> Option<f32> {
    let last = path.len() - 1;
    let mut best: Option<f32> = None;
    for i in 0..=last {
        // Segment i runs from vertex i to i + 1; the last one is the straight extension.
        let a = path[i];
        let (dir, len) = if i < last {
            let b = path[i + 1];
            let len = (b[0] - a[0]).hypot(b[1] - a[1]);
            if len < 1e-4 {
                continue;
            }
            ([(b[0] - a[0]) / len, (b[1] - a[1]) / len], len)
        } else {
            ([a[2].cos(), a[2].sin()], beyond)
        };
        let (dx, dy) = (p[0] - a[0], p[1] - a[1]);
        let t = dx * dir[0] + dy * dir[1];
        let lateral = (dy * dir[0] - dx * dir[1]).abs();
        if (0.0..=len).contains(&t) && lateral <= half_width {
            let at = s[i] + t;
            best = Some(best.map_or(at, |b| b.min(at)));
        }
    }
    best
}

/// The pose at arc length `at` along `path`.
fn pose_at(path: &[Pose], s: &[f32], at: f32) -> Pose {
    let i = s.partition_point(|&v| v <= at).clamp(1, path.len() - 1);
    let (a, b) = (path[i - 1], path[i]);
    let span = s[i] - s[i - 1];
    let f = if span > 1e-6 {
        ((at - s[i - 1]) / span).clamp(0.0, 1.0)
    } else {
        1.0
    };
    std::array::from_fn(|k| a[k] + f * (b[k] - a[k]))
}

/// Substeps of the speed profile per second.
const PROFILE_HZ: f32 = 100.0;
/// How fast the guarded profile may regain the plan's speed, m/s^2 (from a stop behind a lead
/// that drives off, for example).
const REGAIN_MPS2: f32 = 2.0;

/// Arc length covered at each plan time `k * interval_s` (k = 1..=steps) by a speed profile
/// that starts at `speed`, follows the plan's own speed (`s`: its arc lengths at those times)
/// and never exceeds the braking curve `sqrt(2 decel (free - s))`: where it is over that
/// curve, it brakes down to it at up to `max_decel`.
fn braking_profile(
    guard: &PlanGuardConfig,
    s: &[f32],
    interval_s: f32,
    speed: f32,
    free: f32,
) -> Vec<f32> {
    let steps = s.len() - 1;
    let plan_speed = |t: f32| {
        let k = ((t / interval_s) as usize).min(steps - 1);
        (s[k + 1] - s[k]) / interval_s
    };
    let dt = 1.0 / PROFILE_HZ;
    let per_step = (interval_s * PROFILE_HZ).round().max(1.0) as usize;
    let (mut v, mut at, mut out) = (speed, 0.0f32, Vec::with_capacity(steps));
    for i in 0..steps * per_step {
        let cap = (2.0 * guard.decel_mps2 * (free - at).max(0.0)).sqrt();
        let target = plan_speed(i as f32 * dt).min(cap);
        v = if v > target {
            (v - guard.max_decel_mps2 * dt).max(target)
        } else {
            (v + REGAIN_MPS2 * dt).min(target)
        };
        at = (at + v * dt).min(free);
        if (i + 1) % per_step == 0 {
            out.push(at);
        }
    }
    out
}

/// `poses` (every `interval_s`, from the ego at speed `speed`) kept on their path and slowed
/// where they would drive into an obstacle of `points`; with what was found.
pub fn guard_plan(
    guard: &PlanGuardConfig,
    poses: &[Pose],
    interval_s: f32,
    speed: f32,
    points: &[[f32; 2]],
) -> (Vec<Pose>, GuardOutcome) {
    let clear = GuardOutcome {
        obstacle_m: None,
        braked: false,
    };
    if poses.is_empty() || interval_s.is_nan() || interval_s <= 0.0 {
        return (poses.to_vec(), clear);
    }
    let path = path_of(poses);
    let s = arc_lengths(&path);
    let speed = if speed.is_finite() {
        speed.max(0.0)
    } else {
        0.0
    };
    // Past the plan's end: as far as its front and a stop from its last step's speed reach.
    let end_speed = (s[s.len() - 1] - s[s.len() - 2]) / interval_s;
    let beyond =
        guard.front_m + guard.stop_gap_m + end_speed * end_speed / (2.0 * guard.decel_mps2);
    let mut hits: Vec<f32> = points
        .iter()
        .filter_map(|&p| along_corridor(&path, &s, p, guard.corridor_half_width_m, beyond))
        .collect();
    hits.sort_by(f32::total_cmp);
    let Some(&obstacle) = hits.get(guard.min_points - 1) else {
        return (poses.to_vec(), clear);
    };
    let free = (obstacle - guard.front_m - guard.stop_gap_m).max(0.0);
    let allowed = braking_profile(guard, &s, interval_s, speed, free);
    let mut braked = false;
    let guarded = allowed
        .iter()
        .enumerate()
        .map(|(i, &allowed)| {
            if s[i + 1] > allowed + 1e-3 {
                braked = true;
                pose_at(&path, &s, allowed)
            } else {
                path[i + 1]
            }
        })
        .collect();
    let outcome = GuardOutcome {
        obstacle_m: Some(obstacle - guard.front_m),
        braked,
    };
    (guarded, outcome)
}

#[cfg(test)]
mod tests {
    use super::*;

    const GUARD: PlanGuardConfig = PlanGuardConfig {
        corridor_half_width_m: 1.2,
        front_m: 3.7,
        stop_gap_m: 2.0,
        min_height_m: 0.5,
        max_height_m: 2.5,
        min_points: 3,
        decel_mps2: 3.0,
        max_decel_mps2: 7.0,
    };

    /// Eight poses at `speed` straight ahead, every 0.5 s.
    fn cruise(speed: f32) -> Vec<Pose> {
        (1..=8)
            .map(|k| [speed * 0.5 * k as f32, 0.0, 0.0])
            .collect()
    }

    fn wall(x: f32, y: f32) -> Vec<[f32; 2]> {
        (0..5).map(|i| [x, y + 0.1 * i as f32]).collect()
    }

    /// Nothing in the corridor (or too little of it) leaves the plan as it is.
    #[test]
    fn a_clear_path_is_not_touched() {
        let plan = cruise(8.0);
        for points in [vec![], wall(20.0, 2.0), wall(20.0, 0.0)[..2].to_vec()] {
            let (out, outcome) = guard_plan(&GUARD, &plan, 0.5, 8.0, &points);
            assert_eq!(out, plan);
            assert_eq!(
                outcome,
                GuardOutcome {
                    obstacle_m: None,
                    braked: false
                }
            );
        }
    }

    /// A car standing 30 m ahead of a plan cruising at 8 m/s: the plan keeps its path, slows
    /// monotonically and stops with its front `stop_gap_m` short of it.
    #[test]
    fn an_obstacle_on_the_path_stops_the_plan_short_of_it() {
        let (out, outcome) = guard_plan(&GUARD, &cruise(8.0), 0.5, 8.0, &wall(30.0, -0.2));
        assert!(outcome.braked);
        assert!((outcome.obstacle_m.unwrap() - (30.0 - 3.7)).abs() < 1e-4);
        let xs: Vec<f32> = out.iter().map(|p| p[0]).collect();
        assert!(xs.windows(2).all(|w| w[1] >= w[0]), "{xs:?}");
        // Cruising on to 13.6 m, then braking at 3 m/s^2: at 4 s a few centimetres short.
        let stop = 30.0 - 3.7 - 2.0;
        assert!(xs[7] <= stop && xs[7] > stop - 0.3, "{xs:?}");
        assert!((xs[2] - 12.0).abs() < 1e-3, "cruises at first: {xs:?}");
        assert!(out.iter().all(|p| p[1] == 0.0 && p[2] == 0.0));
        // A plan that already stops in time is left alone.
        let slow: Vec<Pose> = (1..=8)
            .map(|k| [(2.0 * k as f32).min(10.0), 0.0, 0.0])
            .collect();
        let (kept, outcome) = guard_plan(&GUARD, &slow, 0.5, 4.0, &wall(30.0, 0.0));
        assert_eq!((kept, outcome.braked), (slow, false));
    }

    /// The corridor follows the plan's curve: a point on the curve ahead stops it, the same
    /// point is clear of a straight plan, and one beside a straight plan is clear of it.
    #[test]
    fn the_corridor_follows_the_path() {
        // A left curve of radius 20 m at 6 m/s.
        let curve: Vec<Pose> = (1..=8)
            .map(|k| {
                let a = 3.0 * k as f32 / 20.0;
                [20.0 * a.sin(), 20.0 * (1.0 - a.cos()), a]
            })
            .collect();
        let on_curve = wall(20.0 * 0.9f32.sin(), 20.0 * (1.0 - 0.9f32.cos()) - 0.2);
        let (_, outcome) = guard_plan(&GUARD, &curve, 0.5, 6.0, &on_curve);
        assert!(outcome.braked);
        let (_, outcome) = guard_plan(&GUARD, &cruise(6.0), 0.5, 6.0, &on_curve);
        assert!(!outcome.braked);
    }

    /// Closer than the plan can stop at the guard's braking: harder, up to the maximum; at
    /// no room at all, the plan stays where the ego is.
    #[test]
    fn too_close_brakes_harder_and_at_contact_stands() {
        // 10 m/s with 10.3 m to go: over the 3 m/s^2 curve (7.9 m/s there), so the profile
        // drops to it at 7 m/s^2 and then follows it to a stop.
        let (out, _) = guard_plan(&GUARD, &cruise(10.0), 0.5, 10.0, &wall(16.0, 0.0));
        let stop = 16.0 - 3.7 - 2.0;
        assert!((out[7][0] - stop).abs() < 0.05, "{out:?}");
        assert!(out[0][0] < 4.3 && out[0][0] > 3.5, "{out:?}");
        let (out, outcome) = guard_plan(&GUARD, &cruise(10.0), 0.5, 10.0, &wall(4.0, 0.0));
        assert!(outcome.braked && out.iter().all(|p| p[0] == 0.0));
        // From a stop behind a lead 12 m ahead, it may creep up to the gap, no further.
        let (out, _) = guard_plan(&GUARD, &cruise(4.0), 0.5, 0.0, &wall(12.0, 0.0));
        assert!(
            out[0][0] > 0.0 && out[7][0] <= 12.0 - 3.7 - 2.0 + 1e-4,
            "{out:?}"
        );
    }

    /// Depth through a level camera: a pixel row above the horizon at some depth stands above
    /// the road, the road itself does not count.
    #[test]
    fn points_are_what_stands_above_the_road() {
        let camera = CameraConfig {
            hfov_deg: 64.0,
            height_m: 1.5,
            forward_m: 1.5,
        };
        let (h, w) = (8, 8);
        let cam = camera.intrinsics(h, w);
        // The road's own depth everywhere below the horizon, and none above it.
        let road: Vec<f32> = (0..h * w)
            .map(|i| {
                let r = cam.ray(i % w, i / w);
                if r[1] > 0.0 {
                    1.5 / r[1]
                } else {
                    0.0
                }
            })
            .collect();
        assert!(obstacle_points(&camera, &GUARD, &road, (h, w)).is_empty());
        // A wall 10 m ahead of the camera over the whole frame: the rows below the horizon
        // whose points stand 0.5 m or more above the road, and none above the horizon.
        let wall = vec![10.0; h * w];
        let points = obstacle_points(&camera, &GUARD, &wall, (h, w));
        let rows_below = (h / 2..h)
            .filter(|&v| 1.5 - cam.ray(0, v)[1] * 10.0 >= 0.5)
            .count();
        assert!(rows_below > 0);
        assert_eq!(points.len(), rows_below * w);
        assert!(
            points.iter().all(|p| (p[0] - 11.5).abs() < 1e-4),
            "{points:?}"
        );
        // Depth that would put a point inside the ego (behind its front) is no obstacle.
        assert!(obstacle_points(&camera, &GUARD, &vec![1.0; h * w], (h, w)).is_empty());
    }
}
