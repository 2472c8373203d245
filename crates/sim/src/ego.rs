//! Scenario sampling (the route, the lead vehicle, oncoming traffic) and the ego's drive: a
//! kinematic bicycle model at 20 Hz, pure-pursuit steering along the right-lane centre,
//! curve-limited speed planning and IDM car following.

use std::f64::consts::{FRAC_PI_2, PI};

use super::expert::{controls, ExpertCar, LeadSeen};
use super::random::Rand;
use super::road::{Path, Piece, Roads, JUNCTION_HALF, LANE_OFFSET};
pub(crate) use super::route::{JunctionInfo, Lead, Mover, Route, Stop};
use super::scenario::{LeadMode, Scenario};
use super::sequence::{EgoState, Motion, DT, HISTORY_FRAMES, STEPS_PER_FRAME};
use super::vehicle::{advance, EGO_FRONT, VEHICLE_HALF_LEN, WHEELBASE};
use unidwm_core::domain::DrivingCommand;

/// Where the ego starts on its path (the road starts 25 m behind it).
const START_S: f64 = 25.0;
/// Substeps of history before the last history frame plus warm-up.
const MIN_T0: usize = 90;
const FUTURE_STEPS: usize = 8 * STEPS_PER_FRAME;

fn left(h: f64) -> (f64, f64) {
    (-h.sin(), h.cos())
}

pub(crate) fn add_straight(path: &mut Path, roads: &mut Roads, len: f64) {
    let (x, y, h) = path.end();
    let (lx, ly) = left(h);
    roads.add(Piece::straight(
        x + lx * LANE_OFFSET,
        y + ly * LANE_OFFSET,
        h,
        len,
    ));
    path.push(0.0, len, f64::INFINITY);
}

/// A curve of centreline radius `r` turning `sweep` rad, left for sign = +1.
fn add_curve(path: &mut Path, roads: &mut Roads, r: f64, sweep: f64, sign: f64) {
    let (x, y, h) = path.end();
    let (lx, ly) = left(h);
    let (clx, cly) = (x + lx * LANE_OFFSET, y + ly * LANE_OFFSET);
    let (cx, cy) = (clx + lx * sign * r, cly + ly * sign * r);
    roads.add(Piece::Curve {
        cx,
        cy,
        r,
        phi0: (cly - cy).atan2(clx - cx),
        sweep,
        sign,
    });
    let r_ego = r + sign * LANE_OFFSET;
    path.push(sign / r_ego, sweep * r_ego, f64::INFINITY);
}

/// A junction entered at the path's end; returns its centre and the entry heading.
fn add_junction(
    path: &mut Path,
    roads: &mut Roads,
    turn: DrivingCommand,
    cap: f64,
) -> (f64, f64, f64) {
    let (x, y, h) = path.end();
    let (lx, ly) = left(h);
    let (cx, cy) = (
        x + lx * LANE_OFFSET + h.cos() * JUNCTION_HALF,
        y + ly * LANE_OFFSET + h.sin() * JUNCTION_HALF,
    );
    roads.add(Piece::junction(cx, cy, h));
    let out_arm = match turn {
        DrivingCommand::Left => {
            let r = JUNCTION_HALF + LANE_OFFSET;
            path.push(1.0 / r, r * FRAC_PI_2, cap);
            1
        }
        DrivingCommand::Right => {
            let r = JUNCTION_HALF - LANE_OFFSET;
            path.push(-1.0 / r, r * FRAC_PI_2, cap);
            3
        }
        _ => {
            path.push(0.0, 2.0 * JUNCTION_HALF, f64::INFINITY);
            0
        }
    };
    for arm in [0, 1, 3] {
        if arm == out_arm {
            continue;
        }
        let a = h + arm as f64 * FRAC_PI_2;
        roads.add(Piece::straight(
            cx + a.cos() * JUNCTION_HALF,
            cy + a.sin() * JUNCTION_HALF,
            a,
            110.0,
        ));
    }
    (cx, cy, h)
}

/// Vehicles waiting at the junction on the arm in direction `a` (pointing out of the junction).
fn waiting_queue(r: &mut Rand, movers: &mut Vec<Mover>, cx: f64, cy: f64, a: f64) {
    let n = r.below(3);
    let (dx, dy) = (-a.cos(), -a.sin());
    // Right of the travel direction (towards the junction).
    let (rx, ry) = (dy, -dx);
    for i in 0..n {
        movers.push(Mover::OnLine {
            x: cx + rx * LANE_OFFSET,
            y: cy + ry * LANE_OFFSET,
            dx,
            dy,
            q0: -(JUNCTION_HALF + 1.5 + VEHICLE_HALF_LEN) - 7.0 * i as f64 - r.range(0.0, 1.5),
            v: 0.0,
        });
    }
}

pub(crate) fn sample_route(seed: u64, command: Option<DrivingCommand>) -> Route {
    let mut r = Rand::new(seed, "sim.route");
    let kind = match command {
        Some(_) => 0,
        None => r.below(3),
    };
    let target_speed = r.range(6.0, 14.0);
    let turn_speed = r.range(5.0, 7.0);
    let yaw0 = r.range(-PI, PI);
    // Distance travelled from the start to the last history frame (at most target speed).
    let approach = target_speed * 4.5 + 10.0 + r.range(0.0, 20.0);
    let start = RouteStart {
        path: Path::new(0.0, 0.0, yaw0),
        roads: Roads::default(),
        movers: Vec::new(),
        target_speed,
        turn_speed,
        approach,
    };
    match kind {
        0 => intersection_route(&mut r, command, start),
        1 => curve_route(&mut r, start),
        _ => lead_vehicle_route(&mut r, start),
    }
}

/// What every scenario's route starts from: the path and roads so far (none), the other
/// vehicles, and the ego's speeds and approach drawn first.
struct RouteStart {
    path: Path,
    roads: Roads,
    movers: Vec<Mover>,
    target_speed: f64,
    turn_speed: f64,
    /// Distance from the start to the last history frame.
    approach: f64,
}

impl RouteStart {
    /// Where the feature starts given the wanted distance to it at the last history frame:
    /// `(s of the last history frame, s of the feature)`.
    fn place(&self, distance: f64) -> (f64, f64) {
        let mut s_target = START_S + self.approach;
        let mut s_feature = s_target + distance;
        if s_feature < 30.0 {
            s_target += 30.0 - s_feature;
            s_feature = 30.0;
        }
        (s_target, s_feature)
    }
}

/// A junction ahead (turning as `command` says, or a random turn), with oncoming and waiting
/// traffic.
fn intersection_route(
    r: &mut Rand,
    command: Option<DrivingCommand>,
    mut start: RouteStart,
) -> Route {
    let turn = command.unwrap_or_else(|| {
        [
            DrivingCommand::Left,
            DrivingCommand::Straight,
            DrivingCommand::Right,
        ][r.below(3)]
    });
    let distance = if command.is_some() {
        r.range(0.0, 20.0)
    } else {
        r.range(-8.0, 40.0)
    };
    let (s_target, s_feature) = start.place(distance);
    add_straight(&mut start.path, &mut start.roads, s_feature);
    let entry_s = start.path.len();
    let (cx, cy, h) = add_junction(&mut start.path, &mut start.roads, turn, start.turn_speed);
    let exit_s = start.path.len();
    add_straight(&mut start.path, &mut start.roads, 170.0);
    // Oncoming traffic through the junction on the straight-ahead arm (never crossing
    // a left turn), and vehicles waiting on the side arms.
    if turn != DrivingCommand::Left {
        let (dx, dy) = (-h.cos(), -h.sin());
        for _ in 0..r.below(4) {
            start.movers.push(Mover::OnLine {
                x: cx + dy * LANE_OFFSET,
                y: cy - dx * LANE_OFFSET,
                dx,
                dy,
                q0: r.range(-110.0, 40.0),
                v: r.range(5.0, 12.0),
            });
        }
    }
    for arm in [1.0, 3.0] {
        waiting_queue(r, &mut start.movers, cx, cy, h + arm * FRAC_PI_2);
    }
    Route {
        path: start.path,
        roads: start.roads,
        junction: Some(JunctionInfo {
            entry_s,
            exit_s,
            turn,
        }),
        lead: None,
        movers: start.movers,
        scenario: Scenario::Intersection {
            turn,
            distance: distance as f32,
        },
        target_speed: start.target_speed,
        stop: Stop::AtS(s_target),
    }
}

/// A curve ahead, with vehicles along the path.
fn curve_route(r: &mut Rand, mut start: RouteStart) -> Route {
    let radius = r.range(40.0, 150.0);
    let sweep = r.range(0.4, 1.6);
    let sign = if r.chance(0.5) { 1.0 } else { -1.0 };
    let arc = sweep * (radius + sign * LANE_OFFSET);
    let distance = r.range(-(arc + 15.0), 35.0);
    let (s_target, s_feature) = start.place(distance);
    add_straight(&mut start.path, &mut start.roads, s_feature);
    add_curve(&mut start.path, &mut start.roads, radius, sweep, sign);
    add_straight(&mut start.path, &mut start.roads, 170.0);
    for _ in 0..r.below(4) {
        start.movers.push(Mover::OnPath {
            s_rel: r.range(15.0, 160.0),
            v: r.range(5.0, 12.0),
        });
    }
    Route {
        path: start.path,
        roads: start.roads,
        junction: None,
        lead: None,
        movers: start.movers,
        scenario: Scenario::Curve {
            radius: radius as f32,
            angle: (sign * sweep) as f32,
            distance: distance as f32,
        },
        target_speed: start.target_speed,
        stop: Stop::AtS(s_target),
    }
}

/// A straight road behind a lead vehicle that cruises, brakes or stands.
fn lead_vehicle_route(r: &mut Rand, mut start: RouteStart) -> Route {
    add_straight(&mut start.path, &mut start.roads, 700.0);
    let mode = match r.below(20) {
        0..=6 => LeadMode::Cruise,
        7..=12 => LeadMode::BrakeToStop,
        13..=15 => LeadMode::BrakeToSlow,
        _ => LeadMode::Stopped,
    };
    let (v0, gap) = match mode {
        LeadMode::Stopped => (0.0, r.range(35.0, 100.0)),
        LeadMode::Cruise => (
            (start.target_speed * r.range(0.4, 1.0)).max(3.0),
            r.range(10.0, 40.0),
        ),
        _ => (
            (start.target_speed * r.range(0.6, 1.0)).max(3.0),
            r.range(10.0, 35.0),
        ),
    };
    let (t_brake, decel, v_final) = match mode {
        LeadMode::BrakeToStop => (r.range(2.0, 8.0), r.range(1.5, 4.0), 0.0),
        LeadMode::BrakeToSlow => (r.range(2.0, 8.0), r.range(1.5, 3.5), v0 * r.range(0.2, 0.6)),
        _ => (f64::INFINITY, 0.0, v0),
    };
    for _ in 0..r.below(4) {
        start.movers.push(Mover::OnPath {
            s_rel: r.range(15.0, 160.0),
            v: r.range(5.0, 12.0),
        });
    }
    let t0 = ((4.5 + r.range(0.0, 2.5)) / DT).round() as usize;
    Route {
        path: start.path,
        roads: start.roads,
        junction: None,
        lead: Some(Lead {
            s0: START_S + EGO_FRONT + gap + VEHICLE_HALF_LEN,
            v0,
            t_brake,
            decel,
            v_final,
        }),
        movers: start.movers,
        scenario: Scenario::LeadVehicle {
            mode,
            initial_gap: gap as f32,
            speed: v0 as f32,
        },
        target_speed: start.target_speed,
        stop: Stop::AtStep(t0),
    }
}

/// The ego's state at one sub-step; `delta` and `accel` are what it applies during it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Step {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub v: f64,
    pub delta: f64,
    pub accel: f64,
    /// Arc length of the ego's projection on its path.
    pub s: f64,
}

pub(crate) struct Drive {
    pub route: Route,
    pub steps: Vec<Step>,
    /// The lead's arc length along the path at each sub-step.
    pub lead_s: Vec<f64>,
    /// Sub-step of the last history frame.
    pub t0: usize,
}

impl Drive {
    /// Sub-step of frame `f`: 0..=3 history (oldest first), 4 the next frame, 4 + j the j-th
    /// future pose (j = 1..=8 ending at +4 s).
    pub fn frame_step(&self, f: usize) -> usize {
        self.t0 + f * STEPS_PER_FRAME - 3 * STEPS_PER_FRAME
    }

    /// The command at the last history frame.
    pub fn command(&self) -> DrivingCommand {
        self.route.command_at(self.steps[self.t0].s)
    }

    /// Poses (x, y, heading) of the other vehicles at sub-step `i`.
    pub fn vehicles(&self, i: usize) -> Vec<(f64, f64, f64)> {
        self.vehicle_states(i)
            .into_iter()
            .map(|v| (v.x, v.y, v.h))
            .collect()
    }

    /// The other vehicles at sub-step `i` (also past the last stored step), each with a stable
    /// id: 0 the lead, 1 + k the k-th mover.
    pub fn vehicle_states(&self, i: usize) -> Vec<VehicleState> {
        let path = &self.route.path;
        let t = (i as f64 - self.t0 as f64) * DT;
        let mut out = Vec::new();
        if let Some(l) = &self.route.lead {
            let p = path.pose(self.lead_s_at(i));
            out.push(VehicleState {
                id: 0,
                x: p.x,
                y: p.y,
                h: p.h,
                v: l.speed(i as f64 * DT),
            });
        }
        let s_ego0 = self.steps[self.t0].s;
        for (k, m) in self.route.movers.iter().enumerate() {
            let id = 1 + k;
            match *m {
                Mover::OnPath { s_rel, v } => {
                    let s = s_ego0 + s_rel - v * t;
                    if s < 0.0 || s > path.len() {
                        continue;
                    }
                    let p = path.pose(s);
                    let (lx, ly) = left(p.h);
                    out.push(VehicleState {
                        id,
                        x: p.x + lx * 2.0 * LANE_OFFSET,
                        y: p.y + ly * 2.0 * LANE_OFFSET,
                        h: p.h + PI,
                        v,
                    });
                }
                Mover::OnLine {
                    x,
                    y,
                    dx,
                    dy,
                    q0,
                    v,
                } => {
                    let q = q0 + v * t;
                    out.push(VehicleState {
                        id,
                        x: x + dx * q,
                        y: y + dy * q,
                        h: dy.atan2(dx),
                        v,
                    });
                }
            }
        }
        out
    }

    /// The lead's arc length at sub-step `i`; past the drive's end it goes on with the same
    /// integration as [`drive`] (the scorer looks up to 0.9 s beyond the 4 s horizon).
    pub(crate) fn lead_s_at(&self, i: usize) -> f64 {
        let last = self.lead_s.len() - 1;
        let Some(l) = &self.route.lead else {
            return 0.0;
        };
        let mut s = self.lead_s[i.min(last)];
        for j in last..i {
            let t = j as f64 * DT;
            s += 0.5 * (l.speed(t) + l.speed(t + DT)) * DT;
        }
        s
    }
}

/// Another vehicle at one sub-step: world pose and speed (m/s).
#[derive(Debug, Clone, Copy)]
pub(crate) struct VehicleState {
    pub id: usize,
    pub x: f64,
    pub y: f64,
    pub h: f64,
    pub v: f64,
}

pub(crate) fn drive(seed: u64, command: Option<DrivingCommand>) -> Drive {
    drive_route(sample_route(seed, command), FUTURE_STEPS)
}

/// The expert's drive along `route` until `future_steps` sub-steps after the last history
/// frame.
pub(crate) fn drive_route(route: Route, future_steps: usize) -> Drive {
    let path = &route.path;
    let vt = route.target_speed;
    let p0 = path.pose(START_S);
    let (mut x, mut y, mut yaw) = (p0.x, p0.y, p0.h);
    let mut v = vt;
    let mut delta = 0.0f64;
    let mut s = START_S;
    let mut lead_s = route.lead.map(|l| l.s0).unwrap_or(0.0);
    let mut steps = Vec::new();
    let mut leads = Vec::new();
    let mut t0 = None;
    loop {
        let i = steps.len();
        let t = i as f64 * DT;
        s = path.project(x, y, s);
        let v_lead = route.lead.as_ref().map_or(0.0, |l| l.speed(t));
        let lead = route.lead.as_ref().map(|_| LeadSeen {
            s: lead_s,
            v: v_lead,
        });
        let car = ExpertCar {
            x,
            y,
            yaw,
            v,
            delta,
            s,
        };
        let a;
        (delta, a) = controls(&route, &car, lead);
        let v_new = (v + a * DT).max(0.0);
        steps.push(Step {
            x,
            y,
            yaw,
            v,
            delta,
            accel: (v_new - v) / DT,
            s,
        });
        leads.push(lead_s);
        if t0.is_none() {
            let reached = match route.stop {
                Stop::AtS(target) => s >= target,
                Stop::AtStep(k) => i >= k,
            };
            if reached || i >= 3000 {
                t0 = Some(i.max(MIN_T0));
            }
        }
        if let Some(t0) = t0 {
            if i >= t0 + future_steps {
                break;
            }
        }
        (x, y, yaw) = advance((x, y, yaw), (v, v_new), delta, WHEELBASE, DT);
        v = v_new;
        if let Some(l) = &route.lead {
            let v_next = l.speed(t + DT);
            lead_s += 0.5 * (v_lead + v_next) * DT;
        }
    }
    Drive {
        t0: t0.unwrap(),
        route,
        steps,
        lead_s: leads,
    }
}

impl Drive {
    /// Pose (x, y, heading) of sub-step `i` in the last history frame's ego frame.
    pub fn relative_pose(&self, i: usize) -> [f64; 3] {
        let p = &self.steps[i];
        self.to_reference([p.x, p.y, p.yaw])
    }

    /// A world pose in the last history frame's ego frame.
    pub fn to_reference(&self, [x, y, h]: [f64; 3]) -> [f64; 3] {
        let r = &self.steps[self.t0];
        let (dx, dy) = (x - r.x, y - r.y);
        let (c, s) = (r.yaw.cos(), r.yaw.sin());
        [
            c * dx + s * dy,
            -s * dx + c * dy,
            super::road::wrap_angle(h - r.yaw),
        ]
    }

    /// A point of the last history frame's ego frame in the world.
    pub fn to_world(&self, [x, y]: [f64; 2]) -> [f64; 2] {
        let r = &self.steps[self.t0];
        let (c, s) = (r.yaw.cos(), r.yaw.sin());
        [r.x + c * x - s * y, r.y + s * x + c * y]
    }

    pub fn motion(&self, seed: u64) -> Motion {
        let f32s = |p: [f64; 3]| [p[0] as f32, p[1] as f32, p[2] as f32];
        let ego = (0..HISTORY_FRAMES)
            .map(|f| {
                let st = &self.steps[self.frame_step(f)];
                EgoState {
                    velocity: [st.v as f32, 0.0],
                    acceleration: [
                        st.accel as f32,
                        (st.v * st.v * st.delta.tan() / WHEELBASE) as f32,
                    ],
                }
            })
            .collect();
        let history_poses = (0..HISTORY_FRAMES)
            .map(|f| f32s(self.relative_pose(self.frame_step(f))))
            .collect();
        let future_poses =
            std::array::from_fn(|j| f32s(self.relative_pose(self.t0 + (j + 1) * STEPS_PER_FRAME)));
        Motion {
            seed,
            scenario: self.route.scenario,
            command: self.command(),
            ego,
            history_poses,
            future_poses,
            next_speed: self.steps[self.frame_step(HISTORY_FRAMES)].v as f32,
        }
    }
}

impl Drive {
    /// The lead as the expert sees it at sub-step `i`.
    fn lead_seen(&self, i: usize) -> Option<LeadSeen> {
        let l = self.route.lead.as_ref()?;
        Some(LeadSeen {
            s: self.lead_s_at(i),
            v: l.speed(i as f64 * DT),
        })
    }

    /// The expert driven from `car` (world frame, at sub-step `i` of the drive) for `steps`
    /// sub-steps: its world pose `(x, y, heading)` after each.
    pub(crate) fn expert_from(&self, car: ExpertCar, i: usize, steps: usize) -> Vec<[f64; 3]> {
        let path = &self.route.path;
        let mut car = ExpertCar {
            s: path.project(car.x, car.y, car.s),
            ..car
        };
        let mut poses = Vec::with_capacity(steps);
        for k in 0..steps {
            let (delta, a) = controls(&self.route, &car, self.lead_seen(i + k));
            let v_new = (car.v + a * DT).max(0.0);
            let (x, y, yaw) = advance(
                (car.x, car.y, car.yaw),
                (car.v, v_new),
                delta,
                WHEELBASE,
                DT,
            );
            car = ExpertCar {
                x,
                y,
                yaw,
                v: v_new,
                delta,
                s: path.project(x, y, car.s),
            };
            poses.push([x, y, yaw]);
        }
        poses
    }
}
