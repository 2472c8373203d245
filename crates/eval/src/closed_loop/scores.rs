//! The score of a closed-loop episode, in the form of nuPlan's closed-loop score (CLS-NR,
//! `nuplan/planning/metrics/evaluation_metrics/common` and the challenge's metric configs):
//! the product of four multipliers times a weighted mean of four terms,
//!
//! `composite = NC x DAC x DDC x MP x (5 EP + 5 TTC + 4 SL + 2 C) / 16`.
//!
//! Multipliers:
//! - NC, `no_ego_at_fault_collisions`: 0 after an at-fault collision with a vehicle (moving,
//!   stopped or parked), 0.5 with a static object (buildings, poles, trunks), 1 without; fault
//!   as in the open-loop PDM score ([`crate::pdm`]: a stopped ego or a rear-end by the other is
//!   not the ego's fault; a stopped object, a front-bumper hit, or a side hit while straddling
//!   lanes or off road is). The episode ends at the first one.
//! - DAC, `drivable_area_compliance`: 0 once a corner of the ego's box leaves the lanes (nuPlan
//!   allows 0.3 m; the sim's PDM score allows none, and so does this). The episode ends there.
//! - DDC, `driving_direction_compliance`: the ego's progress along the legal direction of the
//!   lane under its centre, summed over every 1 s window; 1 when no window goes more than 2 m
//!   against it, 0.5 up to 6 m, 0 beyond. A junction's square has no direction.
//! - MP, `ego_is_making_progress`: 1 when EP (below) is at least 0.2.
//!
//! Weighted terms:
//! - EP (5), `ego_progress_along_expert_route`: the ego's progress along the route (arc length
//!   of its box centre's projection) over the expert's in the episode's full length (at least
//!   2 m), at most 1. An episode that ended early keeps what it made.
//! - TTC (5), `time_to_collision_within_bound`: 0 when, at any state, the ego's box pushed
//!   ahead at its speed by 0, 0.3, 0.6 or 0.9 s meets an object there and then (as the PDM
//!   score checks it; nuPlan asks for a projected time to collision above 0.95 s), else 1.
//! - SL (4), `speed_limit_compliance`: `1 - (integral of the speed over the limit) / (2.23 m/s
//!   x duration)`, at least 0. The limit is the route's speed (the expert's cruise), lower on a
//!   junction's turn, looked up at the ego's projection on the route.
//! - C (2), `ego_is_comfortable`: navsim's comfort bounds over the whole drive, with the
//!   filters' long window at navsim's 41 samples (4 s) sliding along it.
//!
//! Everything is computed on the drive's states every 0.1 s from t = 0, each with the car's
//! true speed and acceleration (`[dv/dt, v^2 tan(steer) / wheelbase]`).

use serde::Serialize;

use super::super::comfort::comfortable;
use super::super::footprints::ego_center;
use super::super::pdm::TTC_LOOKAHEAD;
use super::super::pdm::{area, time_to_collision, Collisions, Scene};
use super::super::states::{State, INTERVAL_S};
use super::collision::CollisionRecord;
use unidwm_core::error::Result;
use unidwm_sim::{CarState, Episode, Track, SIM_CAR};

/// `ego_is_making_progress`: the least progress ratio.
const MIN_PROGRESS_RATIO: f64 = 0.2;
/// `score_progress_threshold`: the expert's progress counts as at least this (m).
const PROGRESS_FLOOR_M: f64 = 2.0;
/// `driving_direction_compliance`: tolerated and failing distances against the lane (m) over
/// a window of this many seconds.
const AGAINST_TOLERATED_M: f64 = 2.0;
const AGAINST_FAILING_M: f64 = 6.0;
const DIRECTION_WINDOW_S: f64 = 1.0;
/// `speed_limit_compliance`: `max_overspeed_value_threshold` (m/s).
const MAX_OVERSPEED: f64 = 2.23;
/// The filters' long window of the comfort check (navsim's 4 s at 0.1 s).
const COMFORT_WINDOW: usize = 41;
const WEIGHT_PROGRESS: f64 = 5.0;
const WEIGHT_TTC: f64 = 5.0;
const WEIGHT_SPEED_LIMIT: f64 = 4.0;
const WEIGHT_COMFORT: f64 = 2.0;

/// Why an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeEnd {
    Completed,
    AtFaultCollision,
    OffRoad,
}

/// The score of one episode, term by term (see the module's documentation).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ClosedLoopScores {
    pub composite: f64,
    pub no_at_fault_collisions: f64,
    pub drivable_area_compliance: f64,
    pub driving_direction_compliance: f64,
    pub making_progress: f64,
    pub ego_progress: f64,
    pub time_to_collision: f64,
    pub speed_limit_compliance: f64,
    pub comfort: f64,
    /// The ego's and the expert's progress along the route (m).
    pub progress_m: f64,
    pub expert_progress_m: f64,
    /// The most the ego drove against a lane's direction in a 1 s window (m).
    pub against_traffic_m: f64,
}

impl Scene for Episode {
    fn tracks(&self, t: f64) -> Vec<Track> {
        Episode::tracks(self, t)
    }
    fn drivable(&self, p: [f64; 2]) -> bool {
        self.surface(p).drivable()
    }
    fn lanes(&self, p: [f64; 2]) -> Vec<usize> {
        Episode::lanes(self, p)
    }
    fn in_junction(&self, p: [f64; 2]) -> bool {
        Episode::in_junction(self, p)
    }
    fn progress(&self, p: [f64; 2]) -> f64 {
        Episode::progress(self, p)
    }
}

/// A car state as the scorer reads it.
pub(crate) fn scored_state(car: &CarState) -> State {
    State {
        pose: car.pose(),
        speed: car.v,
        accel: [
            car.accel,
            car.v * car.v * car.steer.tan() / SIM_CAR.wheelbase,
        ],
    }
}

/// The events that end an episode, checked state by state as the loop drives.
pub(crate) struct SafetyMonitor {
    collisions: Collisions,
    /// Time and NC score of the first at-fault collision.
    pub at_fault: Option<(f64, f64)>,
    /// What that collision was.
    pub collision: Option<CollisionRecord>,
    pub off_road_at: Option<f64>,
}

impl SafetyMonitor {
    pub fn new(episode: &Episode, start: &State) -> Self {
        let initial = Collisions::initial(&area(episode, start.pose), &episode.tracks(0.0));
        Self {
            collisions: Collisions::new(initial),
            at_fault: None,
            collision: None,
            off_road_at: None,
        }
    }

    /// Checks the state at time `t`; the end it brings, if any.
    pub fn check(&mut self, episode: &Episode, t: f64, state: &State) -> Option<EpisodeEnd> {
        let a = area(episode, state.pose);
        let tracks = episode.tracks(t);
        if let Some((score, other)) = self.collisions.worst_hit(state, &a, &tracks) {
            self.at_fault.get_or_insert((t, score));
            self.collision
                .get_or_insert_with(|| CollisionRecord::new(t, state, other, a.multiple_lanes));
            return Some(EpisodeEnd::AtFaultCollision);
        }
        if a.off_road {
            self.off_road_at.get_or_insert(t);
            return Some(EpisodeEnd::OffRoad);
        }
        None
    }
}

/// Scores the drive `states` (every 0.1 s from t = 0) of an episode `nominal_s` seconds long.
pub(crate) fn score_episode(
    episode: &Episode,
    states: &[State],
    monitor: &SafetyMonitor,
    nominal_s: f64,
) -> Result<ClosedLoopScores> {
    let nc = monitor.at_fault.map_or(1.0, |(_, score)| score);
    let dac = if monitor.off_road_at.is_some() {
        0.0
    } else {
        1.0
    };
    let against = against_traffic_m(episode, states);
    let ddc = if against <= AGAINST_TOLERATED_M {
        1.0
    } else if against <= AGAINST_FAILING_M {
        0.5
    } else {
        0.0
    };
    let progress_of = |pose: [f64; 3]| episode.progress(ego_center(pose));
    let progress = progress_of(states[states.len() - 1].pose) - progress_of(states[0].pose);
    let expert_end = episode.expert(nominal_s)?.pose();
    let expert_progress = progress_of(expert_end) - progress_of(episode.start().pose());
    let ep = (progress / expert_progress.max(PROGRESS_FLOOR_M)).clamp(0.0, 1.0);
    let mp = if ep >= MIN_PROGRESS_RATIO { 1.0 } else { 0.0 };
    let ttc = ttc_within_bound(episode, states);
    let sl = speed_limit_compliance(episode, states);
    let c = if comfortable(states, COMFORT_WINDOW) {
        1.0
    } else {
        0.0
    };
    let weighted =
        (WEIGHT_PROGRESS * ep + WEIGHT_TTC * ttc + WEIGHT_SPEED_LIMIT * sl + WEIGHT_COMFORT * c)
            / (WEIGHT_PROGRESS + WEIGHT_TTC + WEIGHT_SPEED_LIMIT + WEIGHT_COMFORT);
    Ok(ClosedLoopScores {
        composite: nc * dac * ddc * mp * weighted,
        no_at_fault_collisions: nc,
        drivable_area_compliance: dac,
        driving_direction_compliance: ddc,
        making_progress: mp,
        ego_progress: ep,
        time_to_collision: ttc,
        speed_limit_compliance: sl,
        comfort: c,
        progress_m: progress,
        expert_progress_m: expert_progress,
        against_traffic_m: against,
    })
}

/// The most the ego's centre moved against the legal direction of its lane in any window of
/// [`DIRECTION_WINDOW_S`] (m, positive).
fn against_traffic_m(episode: &Episode, states: &[State]) -> f64 {
    let mut along = vec![0.0];
    for w in states.windows(2) {
        let (a, b) = (ego_center(w[0].pose), ego_center(w[1].pose));
        along.push(
            episode
                .lane_headings(b)
                .first()
                .map_or(0.0, |h| (b[0] - a[0]) * h.cos() + (b[1] - a[1]) * h.sin()),
        );
    }
    let n = (DIRECTION_WINDOW_S / INTERVAL_S).round() as usize;
    let worst = (0..along.len())
        .map(|i| along[i.saturating_sub(n)..=i].iter().sum::<f64>())
        .fold(0.0, f64::min);
    worst.abs()
}

/// 1 unless the ego's box pushed ahead at its speed meets an object (the PDM score's TTC).
fn ttc_within_bound(episode: &Episode, states: &[State]) -> f64 {
    let lookahead = TTC_LOOKAHEAD[TTC_LOOKAHEAD.len() - 1];
    let tracks: Vec<Vec<Track>> = (0..states.len() + lookahead)
        .map(|k| episode.tracks(k as f64 * INTERVAL_S))
        .collect();
    let areas: Vec<_> = states.iter().map(|s| area(episode, s.pose)).collect();
    let initial = Collisions::initial(&areas[0], &tracks[0]);
    time_to_collision(episode, &tracks, states, &areas, initial)
}

/// nuPlan's speed-limit compliance over the drive.
fn speed_limit_compliance(episode: &Episode, states: &[State]) -> f64 {
    let duration = (states.len() - 1) as f64 * INTERVAL_S;
    if duration <= 0.0 {
        return 1.0;
    }
    let over: f64 = states
        .iter()
        .map(|s| {
            let limit = episode.speed_limit(episode.progress(ego_center(s.pose)));
            (s.speed - limit).max(0.0) * INTERVAL_S
        })
        .sum();
    (1.0 - over / (MAX_OVERSPEED * duration)).max(0.0)
}
