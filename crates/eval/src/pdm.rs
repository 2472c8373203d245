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
use super::comfort::comfortable;
use super::footprints::{ego_center, ego_corners, intersects, is_ahead, is_behind, track_corners};
use super::metrics::PlanningAccumulator;
pub use super::states::{interpolate, states, State, INTERVAL_S, STEPS};
use unidwm_core::error::{Error, Result};
use unidwm_sim::{Track, Truth};

/// TTC looks this many intervals ahead (0, 0.3, 0.6, 0.9 s).
pub(crate) const TTC_LOOKAHEAD: [usize; 4] = [0, 3, 6, 9];
/// Below this ego speed (m/s) navsim skips the TTC check.
const TTC_STOPPED_SPEED: f64 = 5e-3;
/// At most this speed (m/s) an ego or a track counts as stopped in a collision.
pub(crate) const STOPPED_SPEED: f64 = 5e-2;
/// EP is 1 for everyone when no plan progresses more than this (m).
const PROGRESS_THRESHOLD: f64 = 5.0;
const WEIGHT_EP: f64 = 5.0;
const WEIGHT_TTC: f64 = 5.0;
const WEIGHT_C: f64 = 2.0;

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

/// Where the ego's box is at one state.
pub(crate) struct Area {
    pub corners: [[f64; 2]; 4],
    pub multiple_lanes: bool,
    pub off_road: bool,
}

pub(crate) fn area(scene: &dyn Scene, pose: [f64; 3]) -> Area {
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
    let initial = Collisions::initial(&areas[0], &tracks[0]);
    Partial {
        nc: no_collision(tracks, states, &areas, initial.clone()),
        dac: if areas.iter().any(|a| a.off_road) {
            0.0
        } else {
            1.0
        },
        ttc: time_to_collision(scene, tracks, states, &areas, initial),
        c: if comfortable(states, states.len()) {
            1.0
        } else {
            0.0
        },
        progress: (scene.progress(ego_center(states[STEPS].pose))
            - scene.progress(ego_center(states[0].pose)))
        .max(0.0),
    }
}

fn no_collision(
    tracks: &[Vec<Track>],
    states: &[State],
    areas: &[Area],
    ignored: Vec<usize>,
) -> f64 {
    let mut collisions = Collisions::new(ignored);
    let mut score = 1.0f64;
    for (k, (s, a)) in states.iter().zip(areas).enumerate() {
        if let Some(at_fault) = collisions.check(s, a, &tracks[k]) {
            score = score.min(at_fault);
        }
    }
    score
}

/// The at-fault collisions of a drive, state by state: an object the ego touches without
/// fault is not blamed later either.
pub(crate) struct Collisions {
    ignored: Vec<usize>,
}

impl Collisions {
    /// `ignored`: objects never blamed (those the ego already overlaps at the start).
    pub(crate) fn new(ignored: Vec<usize>) -> Self {
        Self { ignored }
    }

    /// The ids of the objects the ego's box overlaps at the start.
    pub(crate) fn initial(area: &Area, tracks: &[Track]) -> Vec<usize> {
        tracks
            .iter()
            .filter(|t| intersects(&area.corners, &track_corners(t)))
            .map(|t| t.id)
            .collect()
    }

    /// The worst at-fault collision at one state: 0 with a vehicle, 0.5 with a static object,
    /// None without one.
    pub(crate) fn check(&mut self, s: &State, a: &Area, tracks: &[Track]) -> Option<f64> {
        self.worst_hit(s, a, tracks).map(|(score, _)| score)
    }

    /// [`Collisions::check`], with the object of that worst collision.
    pub(crate) fn worst_hit<'t>(
        &mut self,
        s: &State,
        a: &Area,
        tracks: &'t [Track],
    ) -> Option<(f64, &'t Track)> {
        let mut worst: Option<(f64, &'t Track)> = None;
        for t in tracks {
            let corners = track_corners(t);
            if self.ignored.contains(&t.id) || !intersects(&a.corners, &corners) {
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
                let score = if t.vehicle { 0.0 } else { 0.5 };
                if worst.is_none_or(|(w, _)| score < w) {
                    worst = Some((score, t));
                }
            } else {
                self.ignored.push(t.id);
            }
        }
        worst
    }
}

pub(crate) fn time_to_collision(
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

#[cfg(test)]
mod tests {
    use super::*;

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
        assert!(comfortable(&s, s.len()));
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
}
