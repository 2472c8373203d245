//! NAVSIM's non-reactive PDM score (navsim `planning/simulation/planner/pdm_planner/scoring/`:
//! `pdm_scorer.py`, `pdm_scorer_utils.py`, `pdm_comfort_metrics.py`, and the scoring config
//! `default_scoring_parameters.yaml`), computed on the sim's exact ground truth.
//!
//! A plan (8 poses at 0.5 s) is interpolated to 41 states at 0.1 s (0 to 4 s, the first the
//! ego at t = 0) and scored together with the privileged reference, as navsim scores an agent
//! together with PDM-Closed:
//! - NC: at-fault collisions (the ego front-bumps a moving object, hits a stopped one, or
//!   side-swipes one while straddling lanes or off the road) score 0 with vehicles and 0.5
//!   with static objects; a parked or stopped vehicle is a vehicle, so hitting one scores 0.
//! - DAC: every corner of the ego's box on a lane or marking.
//! - EP: progress along the route, over the larger of the plan's and the reference's (each
//!   times its NC x DAC); 1 when neither exceeds 5 m.
//! - TTC: the ego's box pushed ahead along its heading by 0, 0.3, 0.6, 0.9 s at its speed
//!   meets an object ahead (or one not behind, while straddling lanes, off road or in a
//!   junction).
//! - C: navsim's bounds on the Savitzky-Golay-filtered longitudinal and lateral acceleration,
//!   jerk, longitudinal jerk, yaw rate and yaw acceleration.
//! - PDMS = NC x DAC x (5 EP + 5 TTC + 2 C) / 12.
//!
//! Where the sim deviates from navsim: the plan is scored as interpolated (navsim tracks it
//! with an LQR controller and a bicycle model first), speeds and accelerations are finite
//! differences of the poses (the first state is the true ego status), lateral acceleration is
//! speed x yaw rate (navsim's bicycle model leaves it 0 after the first state), and a
//! junction's square has no lanes.

use serde::Serialize;

use super::baselines::INTERVAL_S as PLAN_INTERVAL_S;
use super::metrics::PlanningAccumulator;
use unidwm_core::error::{Error, Result};
use unidwm_sim::{Track, Truth, EGO_FRONT, EGO_REAR, VEHICLE_HALF_WIDTH};

/// navsim's proposal sampling: 40 intervals of 0.1 s.
pub const INTERVAL_S: f64 = 0.1;
pub const STEPS: usize = 40;
/// TTC looks this many intervals ahead (0, 0.3, 0.6, 0.9 s).
const TTC_LOOKAHEAD: [usize; 4] = [0, 3, 6, 9];
/// Below this ego speed (m/s) navsim skips the TTC check.
const TTC_STOPPED_SPEED: f64 = 5e-3;
/// At most this speed (m/s) an ego or a track counts as stopped in a collision.
const STOPPED_SPEED: f64 = 5e-2;
/// EP is 1 for everyone when no plan progresses more than this (m).
const PROGRESS_THRESHOLD: f64 = 5.0;
/// An object is ahead within this angle of the ego's heading, behind beyond the other (deg).
const AHEAD_DEG: f64 = 30.0;
const BEHIND_DEG: f64 = 150.0;
const WEIGHT_EP: f64 = 5.0;
const WEIGHT_TTC: f64 = 5.0;
const WEIGHT_C: f64 = 2.0;

/// navsim's comfort bounds (`pdm_comfort_metrics.py`).
const MAX_LON_ACCEL: f64 = 2.40;
const MIN_LON_ACCEL: f64 = -4.05;
const MAX_ABS_LAT_ACCEL: f64 = 4.89;
const MAX_ABS_JERK: f64 = 8.37;
const MAX_ABS_LON_JERK: f64 = 4.13;
const MAX_ABS_YAW_ACCEL: f64 = 1.93;
const MAX_ABS_YAW_RATE: f64 = 0.95;

/// What the scorer reads of a world, in the ego frame at t = 0 (x forward, y left).
pub trait Scene {
    /// Every object at `t` seconds (0 ..= 4.9).
    fn tracks(&self, t: f64) -> Vec<Track>;
    fn drivable(&self, p: [f64; 2]) -> bool;
    /// Ids of the lanes containing a point.
    fn lanes(&self, p: [f64; 2]) -> Vec<usize>;
    fn in_junction(&self, p: [f64; 2]) -> bool;
    /// Arc length along the route of a point's projection.
    fn progress(&self, p: [f64; 2]) -> f64;
}

impl Scene for Truth {
    fn tracks(&self, t: f64) -> Vec<Track> {
        Truth::tracks(self, t)
    }
    fn drivable(&self, p: [f64; 2]) -> bool {
        self.surface(p).drivable()
    }
    fn lanes(&self, p: [f64; 2]) -> Vec<usize> {
        Truth::lanes(self, p)
    }
    fn in_junction(&self, p: [f64; 2]) -> bool {
        Truth::in_junction(self, p)
    }
    fn progress(&self, p: [f64; 2]) -> f64 {
        Truth::progress(self, p)
    }
}

/// One scored ego state: rear-axle pose, speed along the heading, acceleration (longitudinal,
/// lateral).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    pub pose: [f64; 3],
    pub speed: f64,
    pub accel: [f64; 2],
}

/// The 41 rear-axle poses at 0.1 s of a plan of poses at `plan_dt`, the ego at the origin at
/// t = 0 before them: linear in position and (unwrapped) heading, held after the last pose.
pub fn interpolate(plan: &[[f32; 3]], plan_dt: f64) -> Vec<[f64; 3]> {
    let mut knots = vec![[0.0f64; 3]];
    for p in plan {
        let prev = knots[knots.len() - 1][2];
        let h = prev + wrap(p[2] as f64 - prev);
        knots.push([p[0] as f64, p[1] as f64, h]);
    }
    (0..=STEPS)
        .map(|k| {
            let u = (k as f64 * INTERVAL_S / plan_dt).min((knots.len() - 1) as f64);
            let i = (u.floor() as usize).min(knots.len().saturating_sub(2));
            let f = u - i as f64;
            let (a, b) = (knots[i], knots[(i + 1).min(knots.len() - 1)]);
            std::array::from_fn(|j| a[j] + f * (b[j] - a[j]))
        })
        .collect()
}

/// States of poses at 0.1 s: the first with the true speed and acceleration, the others from
/// central differences (backward at the end).
pub fn states(poses: &[[f64; 3]], speed0: f64, accel0: [f64; 2]) -> Vec<State> {
    let n = poses.len();
    let span = |k: usize| (k.saturating_sub(1), (k + 1).min(n - 1));
    let heading_rate = |k: usize| {
        let (a, b) = span(k);
        wrap(poses[b][2] - poses[a][2]) / ((b - a) as f64 * INTERVAL_S)
    };
    let speeds: Vec<f64> = (0..n)
        .map(|k| {
            if k == 0 {
                return speed0;
            }
            let (a, b) = span(k);
            let (dx, dy) = (poses[b][0] - poses[a][0], poses[b][1] - poses[a][1]);
            let h = poses[k][2];
            (dx * h.cos() + dy * h.sin()) / ((b - a) as f64 * INTERVAL_S)
        })
        .collect();
    (0..n)
        .map(|k| {
            let accel = if k == 0 {
                accel0
            } else {
                let (a, b) = span(k);
                [
                    (speeds[b] - speeds[a]) / ((b - a) as f64 * INTERVAL_S),
                    speeds[k] * heading_rate(k),
                ]
            };
            State {
                pose: poses[k],
                speed: speeds[k],
                accel,
            }
        })
        .collect()
}

/// The sub-scores of one plan (means over sequences in reports).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PdmScores {
    pub pdms: f32,
    pub nc: f32,
    pub dac: f32,
    pub ep: f32,
    pub ttc: f32,
    pub c: f32,
}

/// What each trajectory scores on its own (EP still needs the other's progress).
struct Partial {
    nc: f64,
    dac: f64,
    ttc: f64,
    c: f64,
    progress: f64,
}

/// Scores `plan` against `scene` with `reference` as the progress yardstick (both 41 states
/// at 0.1 s from t = 0).
pub fn score(scene: &dyn Scene, reference: &[State], plan: &[State]) -> Result<PdmScores> {
    for (name, s) in [("reference", reference), ("plan", plan)] {
        if s.len() != STEPS + 1 {
            return Err(Error::internal(format!(
                "pdm: the {name} has {} states, the scorer needs {}",
                s.len(),
                STEPS + 1
            )));
        }
    }
    let tracks: Vec<Vec<Track>> = (0..=STEPS + TTC_LOOKAHEAD[3])
        .map(|k| scene.tracks(k as f64 * INTERVAL_S))
        .collect();
    let r = partial(scene, &tracks, reference);
    let p = partial(scene, &tracks, plan);
    let raw = |t: &Partial| t.progress * t.nc * t.dac;
    let best = raw(&r).max(raw(&p));
    let ep = if best > PROGRESS_THRESHOLD {
        raw(&p) / best
    } else if p.nc * p.dac == 0.0 {
        0.0
    } else {
        1.0
    };
    let weighted = (WEIGHT_EP * ep + WEIGHT_TTC * p.ttc + WEIGHT_C * p.c)
        / (WEIGHT_EP + WEIGHT_TTC + WEIGHT_C);
    Ok(PdmScores {
        pdms: (p.nc * p.dac * weighted) as f32,
        nc: p.nc as f32,
        dac: p.dac as f32,
        ep: ep as f32,
        ttc: p.ttc as f32,
        c: p.c as f32,
    })
}

/// Scores a plan of 8 poses at 0.5 s in a sim world against its privileged reference.
pub fn score_plan(truth: &Truth, plan: &[[f32; 3]], plan_dt: f64) -> Result<PdmScores> {
    let reference = reference_states(truth)?;
    score(truth, &reference, &plan_states(truth, plan, plan_dt))
}

/// The reference drive of a sim world as scored states.
pub fn reference_states(truth: &Truth) -> Result<Vec<State>> {
    let ego = truth.ego();
    Ok(states(
        &truth.reference(INTERVAL_S, STEPS)?,
        ego.velocity[0] as f64,
        ego.acceleration.map(f64::from),
    ))
}

/// A plan in a sim world as scored states.
pub fn plan_states(truth: &Truth, plan: &[[f32; 3]], plan_dt: f64) -> Vec<State> {
    let ego = truth.ego();
    states(
        &interpolate(plan, plan_dt),
        ego.velocity[0] as f64,
        ego.acceleration.map(f64::from),
    )
}

/// Means of [`PdmScores`] over sequences.
#[derive(Debug, Clone, Default)]
pub struct PdmAccumulator {
    sum: [f64; 6],
    n: usize,
}

impl PdmAccumulator {
    pub fn add(&mut self, s: PdmScores) {
        for (acc, v) in self
            .sum
            .iter_mut()
            .zip([s.pdms, s.nc, s.dac, s.ep, s.ttc, s.c])
        {
            *acc += v as f64;
        }
        self.n += 1;
    }

    /// NaN (null in JSON) for no sequences.
    pub fn mean(&self) -> PdmScores {
        let m = |i: usize| (self.sum[i] / self.n as f64) as f32;
        PdmScores {
            pdms: m(0),
            nc: m(1),
            dac: m(2),
            ep: m(3),
            ttc: m(4),
            c: m(5),
        }
    }
}

/// ADE / FDE and the PDM score of one planner (means over sequences).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PlannerScores {
    pub ade: f32,
    pub fde: f32,
    #[serde(flatten)]
    pub pdm: PdmScores,
}

/// Accumulates [`PlannerScores`] of plans of 8 poses at 0.5 s in sim worlds.
#[derive(Debug, Clone, Default)]
pub struct PlannerAccumulator {
    ade_fde: PlanningAccumulator,
    pdm: PdmAccumulator,
}

impl PlannerAccumulator {
    /// A plan against the ground-truth future `gt`, scored with `reference` (from
    /// [`reference_states`] of the same world) as the progress yardstick.
    pub fn add(
        &mut self,
        truth: &Truth,
        reference: &[State],
        plan: &[[f32; 3]],
        gt: &[[f32; 3]],
    ) -> Result<()> {
        let dt = PLAN_INTERVAL_S as f64;
        self.pdm
            .add(score(truth, reference, &plan_states(truth, plan, dt))?);
        self.ade_fde.add(plan, gt);
        Ok(())
    }

    /// The privileged reference itself: its 0.5 s poses against `gt`, its 10 Hz states scored
    /// against themselves (as navsim scores PDM-Closed).
    pub fn add_reference(
        &mut self,
        truth: &Truth,
        reference: &[State],
        gt: &[[f32; 3]],
    ) -> Result<()> {
        self.pdm.add(score(truth, reference, reference)?);
        let poses: Vec<[f32; 3]> = truth
            .reference(PLAN_INTERVAL_S as f64, gt.len())?
            .iter()
            .skip(1)
            .map(|p| p.map(|v| v as f32))
            .collect();
        self.ade_fde.add(&poses, gt);
        Ok(())
    }

    pub fn count(&self) -> usize {
        self.ade_fde.count()
    }

    pub fn mean(&self) -> PlannerScores {
        let (ade, fde) = self.ade_fde.mean();
        PlannerScores {
            ade,
            fde,
            pdm: self.pdm.mean(),
        }
    }
}

fn wrap(a: f64) -> f64 {
    let a = a.rem_euclid(2.0 * std::f64::consts::PI);
    if a > std::f64::consts::PI {
        a - 2.0 * std::f64::consts::PI
    } else {
        a
    }
}

/// Corners of the ego's box at a rear-axle pose: front left, rear left, rear right, front right
/// (navsim's order).
fn ego_corners([x, y, h]: [f64; 3]) -> [[f64; 2]; 4] {
    let (c, s) = (h.cos(), h.sin());
    let at = |l: f64, w: f64| [x + c * l - s * w, y + s * l + c * w];
    let w = VEHICLE_HALF_WIDTH;
    [
        at(EGO_FRONT, w),
        at(-EGO_REAR, w),
        at(-EGO_REAR, -w),
        at(EGO_FRONT, -w),
    ]
}

fn ego_center([x, y, h]: [f64; 3]) -> [f64; 2] {
    let l = 0.5 * (EGO_FRONT - EGO_REAR);
    [x + h.cos() * l, y + h.sin() * l]
}

fn track_corners(t: &Track) -> [[f64; 2]; 4] {
    let (c, s) = (t.yaw.cos(), t.yaw.sin());
    let [hl, hw] = t.half;
    let at = |l: f64, w: f64| [t.center[0] + c * l - s * w, t.center[1] + s * l + c * w];
    [at(hl, hw), at(-hl, hw), at(-hl, -hw), at(hl, -hw)]
}

/// Whether two convex polygons (or a segment and a polygon) touch: no separating axis among
/// their edge normals.
fn intersects(a: &[[f64; 2]], b: &[[f64; 2]]) -> bool {
    let separated = |poly: &[[f64; 2]]| {
        (0..poly.len()).any(|i| {
            let (p, q) = (poly[i], poly[(i + 1) % poly.len()]);
            let axis = [p[1] - q[1], q[0] - p[0]];
            let range = |pts: &[[f64; 2]]| {
                pts.iter()
                    .map(|v| v[0] * axis[0] + v[1] * axis[1])
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), d| {
                        (lo.min(d), hi.max(d))
                    })
            };
            let ((alo, ahi), (blo, bhi)) = (range(a), range(b));
            ahi < blo || bhi < alo
        })
    };
    !separated(a) && !separated(b)
}

/// The angle (rad) between the ego's heading and the direction to a point; NaN on the ego.
fn relative_angle([x, y, h]: [f64; 3], p: [f64; 2]) -> f64 {
    let (dx, dy) = (p[0] - x, p[1] - y);
    ((h.cos() * dx + h.sin() * dy) / dx.hypot(dy)).acos()
}

fn is_ahead(pose: [f64; 3], p: [f64; 2]) -> bool {
    relative_angle(pose, p) < AHEAD_DEG.to_radians()
}

fn is_behind(pose: [f64; 3], p: [f64; 2]) -> bool {
    relative_angle(pose, p) > BEHIND_DEG.to_radians()
}

/// Where the ego's box is at one state.
struct Area {
    corners: [[f64; 2]; 4],
    multiple_lanes: bool,
    off_road: bool,
}

fn area(scene: &dyn Scene, pose: [f64; 3]) -> Area {
    let corners = ego_corners(pose);
    let lanes: Vec<Vec<usize>> = corners.iter().map(|&c| scene.lanes(c)).collect();
    let mut touched: Vec<usize> = lanes.iter().flatten().copied().collect();
    touched.sort_unstable();
    touched.dedup();
    // navsim: more than one lane holds a corner, and no lane holds all four.
    let multiple_lanes =
        touched.len() > 1 && !touched.iter().any(|l| lanes.iter().all(|c| c.contains(l)));
    Area {
        corners,
        multiple_lanes,
        off_road: corners.iter().any(|&c| !scene.drivable(c)),
    }
}

fn partial(scene: &dyn Scene, tracks: &[Vec<Track>], states: &[State]) -> Partial {
    let areas: Vec<Area> = states.iter().map(|s| area(scene, s.pose)).collect();
    // Objects the ego already overlaps at t = 0 are never blamed on the plan.
    let initial: Vec<usize> = tracks[0]
        .iter()
        .filter(|t| intersects(&areas[0].corners, &track_corners(t)))
        .map(|t| t.id)
        .collect();
    Partial {
        nc: no_collision(tracks, states, &areas, initial.clone()),
        dac: if areas.iter().any(|a| a.off_road) {
            0.0
        } else {
            1.0
        },
        ttc: time_to_collision(scene, tracks, states, &areas, initial),
        c: if comfortable(states) { 1.0 } else { 0.0 },
        progress: (scene.progress(ego_center(states[STEPS].pose))
            - scene.progress(ego_center(states[0].pose)))
        .max(0.0),
    }
}

fn no_collision(
    tracks: &[Vec<Track>],
    states: &[State],
    areas: &[Area],
    mut ignored: Vec<usize>,
) -> f64 {
    let mut score = 1.0f64;
    for (k, (s, a)) in states.iter().zip(areas).enumerate() {
        for t in &tracks[k] {
            let corners = track_corners(t);
            if ignored.contains(&t.id) || !intersects(&a.corners, &corners) {
                continue;
            }
            // navsim's collision types: a stopped ego or a rear-end by the other is not the
            // ego's fault; a stopped object, a front-bumper hit, or a side hit while
            // straddling lanes or off road is.
            let at_fault = if s.speed.abs() <= STOPPED_SPEED {
                false
            } else if !t.vehicle || t.speed <= STOPPED_SPEED {
                true
            } else if is_behind(s.pose, t.center) {
                false
            } else {
                let bumper = [a.corners[0], a.corners[3]];
                intersects(&bumper, &corners) || a.multiple_lanes || a.off_road
            };
            if at_fault {
                score = score.min(if t.vehicle { 0.0 } else { 0.5 });
            } else {
                ignored.push(t.id);
            }
        }
    }
    score
}

fn time_to_collision(
    scene: &dyn Scene,
    tracks: &[Vec<Track>],
    states: &[State],
    areas: &[Area],
    mut ignored: Vec<usize>,
) -> f64 {
    for (k, (s, a)) in states.iter().zip(areas).enumerate() {
        let speed = s.speed.abs();
        if speed < TTC_STOPPED_SPEED {
            continue;
        }
        let [_, _, h] = s.pose;
        for j in TTC_LOOKAHEAD {
            let d = speed * j as f64 * INTERVAL_S;
            let ahead = a.corners.map(|c| [c[0] + h.cos() * d, c[1] + h.sin() * d]);
            for t in &tracks[k + j] {
                if ignored.contains(&t.id) || !intersects(&ahead, &track_corners(t)) {
                    continue;
                }
                let exposed =
                    a.multiple_lanes || a.off_road || scene.in_junction([s.pose[0], s.pose[1]]);
                if is_ahead(s.pose, t.center) || (exposed && !is_behind(s.pose, t.center)) {
                    return 0.0;
                }
                ignored.push(t.id);
            }
        }
    }
    1.0
}

/// Savitzky-Golay filtering as scipy's `savgol_filter(mode="interp")` does it: the `deriv`-th
/// derivative of the least-squares polynomial of order `poly` over the `window` samples around
/// each one (the first or last `window` at the ends), samples `delta` apart. An even window
/// is evaluated at the sample rather than half a sample off its centre.
fn savgol(y: &[f64], window: usize, poly: usize, deriv: usize, delta: f64) -> Vec<f64> {
    let n = y.len();
    let w = window.min(n);
    let half = w / 2;
    (0..n)
        .map(|i| {
            let start = i.saturating_sub(half).min(n - w);
            // Normal equations of the fit in u = (sample - i) * delta.
            let m = poly + 1;
            let mut ata = vec![vec![0.0f64; m]; m];
            let mut aty = vec![0.0f64; m];
            for (j, &v) in y.iter().enumerate().skip(start).take(w) {
                let u = (j as f64 - i as f64) * delta;
                let pows: Vec<f64> = (0..m).map(|e| u.powi(e as i32)).collect();
                for r in 0..m {
                    aty[r] += pows[r] * v;
                    for c in 0..m {
                        ata[r][c] += pows[r] * pows[c];
                    }
                }
            }
            let coef = solve(ata, aty);
            coef[deriv] * (1..=deriv).product::<usize>() as f64
        })
        .collect()
}

/// Gaussian elimination with partial pivoting of a small dense system.
fn solve(mut a: Vec<Vec<f64>>, mut b: Vec<f64>) -> Vec<f64> {
    let m = b.len();
    for col in 0..m {
        let pivot = (col..m)
            .max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))
            .unwrap_or(col);
        a.swap(col, pivot);
        b.swap(col, pivot);
        let pivot_row = a[col].clone();
        for row in col + 1..m {
            let f = a[row][col] / pivot_row[col];
            for (x, p) in a[row][col..].iter_mut().zip(&pivot_row[col..]) {
                *x -= f * p;
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = vec![0.0; m];
    for row in (0..m).rev() {
        let rest: f64 = (row + 1..m).map(|c| a[row][c] * x[c]).sum();
        x[row] = (b[row] - rest) / a[row][row];
    }
    x
}

/// navsim's `ego_is_comfortable`, with its filter windows (41 samples for accelerations and
/// jerks, 8 for the acceleration under a jerk, 5 for yaw rate and yaw acceleration).
fn comfortable(states: &[State]) -> bool {
    let n = states.len();
    let within = |v: &[f64], lo: f64, hi: f64| v.iter().all(|&x| x > lo && x < hi);
    let lon: Vec<f64> = states.iter().map(|s| s.accel[0]).collect();
    let lat: Vec<f64> = states.iter().map(|s| s.accel[1]).collect();
    let mag: Vec<f64> = states
        .iter()
        .map(|s| s.accel[0].hypot(s.accel[1]))
        .collect();
    let jerk = |a: &[f64]| savgol(&savgol(a, 8, 2, 0, INTERVAL_S), n, 2, 1, INTERVAL_S);
    let mut heading = Vec::with_capacity(n);
    for s in states {
        let h = match heading.last() {
            Some(&prev) => prev + wrap(s.pose[2] - prev),
            None => s.pose[2],
        };
        heading.push(h);
    }
    within(
        &savgol(&lon, n, 2, 0, INTERVAL_S),
        MIN_LON_ACCEL,
        MAX_LON_ACCEL,
    ) && within(
        &savgol(&lat, n, 2, 0, INTERVAL_S),
        -MAX_ABS_LAT_ACCEL,
        MAX_ABS_LAT_ACCEL,
    ) && within(&jerk(&mag), -MAX_ABS_JERK, MAX_ABS_JERK)
        && within(&jerk(&lon), -MAX_ABS_LON_JERK, MAX_ABS_LON_JERK)
        && within(
            &savgol(&heading, 5, 3, 2, INTERVAL_S),
            -MAX_ABS_YAW_ACCEL,
            MAX_ABS_YAW_ACCEL,
        )
        && within(
            &savgol(&heading, 5, 2, 1, INTERVAL_S),
            -MAX_ABS_YAW_RATE,
            MAX_ABS_YAW_RATE,
        )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn savgol_is_exact_on_polynomials() {
        // A quadratic: any window of order >= 2 recovers it and its derivatives, ends included.
        let y: Vec<f64> = (0..41)
            .map(|i| {
                let t = i as f64 * 0.1;
                1.0 - 2.0 * t + 0.5 * t * t
            })
            .collect();
        for window in [5, 8, 41] {
            let d1 = savgol(&y, window, 2, 1, 0.1);
            let d0 = savgol(&y, window, 2, 0, 0.1);
            for (i, (a, b)) in d0.iter().zip(&d1).enumerate() {
                let t = i as f64 * 0.1;
                assert!((a - y[i]).abs() < 1e-9, "window {window} value at {i}");
                assert!(
                    (b - (-2.0 + t)).abs() < 1e-9,
                    "window {window} slope at {i}"
                );
            }
        }
        let d2 = savgol(&y, 5, 3, 2, 0.1);
        assert!(d2.iter().all(|v| (v - 1.0).abs() < 1e-7), "{d2:?}");
    }

    #[test]
    fn interpolation_passes_the_knots_and_holds_after_them() {
        let plan: Vec<[f32; 3]> = (1..=8)
            .map(|k| [k as f32, 0.5 * k as f32, 0.1 * k as f32])
            .collect();
        let poses = interpolate(&plan, 0.5);
        assert_eq!(poses.len(), STEPS + 1);
        assert_eq!(poses[0], [0.0, 0.0, 0.0]);
        for (k, p) in plan.iter().enumerate() {
            let q = poses[5 * (k + 1)];
            assert!((q[0] - p[0] as f64).abs() < 1e-6 && (q[2] - p[2] as f64).abs() < 1e-6);
        }
        assert!((poses[2][0] - 0.4).abs() < 1e-9);
        // Headings unwrap across +-pi.
        let turn = [[1.0, 0.0, 3.0], [2.0, 0.0, -3.0]];
        let h = interpolate(&turn, 0.5)[7][2];
        assert!(
            (h - (3.0 + 0.4 * (2.0 * std::f64::consts::PI - 6.0))).abs() < 1e-6,
            "{h}"
        );
        // A two-pose plan covers 1 s; later states hold its last pose.
        assert_eq!(interpolate(&turn, 0.5)[40][0], 2.0);
    }

    #[test]
    fn states_differentiate_the_poses() {
        // A circle at 8 m/s and 0.2 rad/s: speed 8, lateral acceleration 1.6.
        let poses: Vec<[f64; 3]> = (0..=STEPS)
            .map(|k| {
                let h = 0.2 * k as f64 * INTERVAL_S;
                [40.0 * h.sin(), 40.0 * (1.0 - h.cos()), h]
            })
            .collect();
        let s = states(&poses, 8.0, [0.0, 1.6]);
        for st in &s[1..] {
            assert!((st.speed - 8.0).abs() < 1e-2, "{st:?}");
            assert!(
                st.accel[0].abs() < 1e-2 && (st.accel[1] - 1.6).abs() < 1e-2,
                "{st:?}"
            );
        }
        assert!(comfortable(&s));
    }

    /// Lane 0 is |y| <= 1.75; lane 1, y >= 0.5, overlaps it (as lane connectors do).
    struct Overlapping;

    impl Scene for Overlapping {
        fn tracks(&self, _: f64) -> Vec<Track> {
            Vec::new()
        }
        fn drivable(&self, p: [f64; 2]) -> bool {
            p[1] >= -1.75
        }
        fn lanes(&self, p: [f64; 2]) -> Vec<usize> {
            let mut lanes = Vec::new();
            if p[1].abs() <= 1.75 {
                lanes.push(0);
            }
            if p[1] >= 0.5 {
                lanes.push(1);
            }
            lanes
        }
        fn in_junction(&self, _: [f64; 2]) -> bool {
            false
        }
        fn progress(&self, p: [f64; 2]) -> f64 {
            p[0]
        }
    }

    #[test]
    fn straddling_means_no_lane_holds_the_whole_box() {
        // At y = 0 the box (|y| <= 0.9) lies in lane 0 and half in lane 1: one lane holds it.
        let inside = area(&Overlapping, [0.0, 0.0, 0.0]);
        assert!(!inside.multiple_lanes && !inside.off_road);
        // At y = 1.2 (0.3 ..= 2.1) no lane holds all four corners.
        assert!(area(&Overlapping, [0.0, 1.2, 0.0]).multiple_lanes);
        // A corner outside every lane is off the road, not in another lane.
        let off = area(&Overlapping, [0.0, -1.5, 0.0]);
        assert!(off.off_road && !off.multiple_lanes);
    }

    #[test]
    fn boxes_touch_or_separate() {
        let a = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
        let shifted = |dx: f64| a.map(|p| [p[0] + dx, p[1] + 0.5]);
        assert!(intersects(&a, &shifted(0.9)));
        assert!(intersects(&a, &shifted(1.0)));
        assert!(!intersects(&a, &shifted(1.01)));
        // A diamond whose bounding box overlaps but whose edges do not.
        let diamond = [[2.3, 1.5], [1.5, 2.3], [0.7, 1.5], [1.5, 0.7]];
        assert!(!intersects(&a, &diamond));
        assert!(intersects(&[[0.5, -1.0], [0.5, 2.0]], &a));
        assert!(!intersects(&[[1.5, -1.0], [1.5, 2.0]], &a));
    }
}
