//! The sim's expert driver as a control law: pure pursuit on the lane centre, the speed that
//! curves, turns and the route's cap allow ahead (reachable at a comfortable deceleration), and
//! IDM behind the lead vehicle. [`super::ego::drive_route`] drives the expert's recorded drive
//! with it; `Drive::expert_from` (in [`super::ego`]) runs it from any state (the closed loop's
//! teacher: what the expert would do from where the ego actually is, at the gap it actually
//! has).

use super::route::Route;
use super::sequence::DT;
use super::vehicle::{EGO_FRONT, MAX_STEER, VEHICLE_HALF_LEN, WHEELBASE};

/// Lateral acceleration limit of the speed planner (m/s^2).
const A_LAT: f64 = 2.5;
/// Comfortable deceleration towards slower parts of the route (m/s^2).
const B_PLAN: f64 = 1.8;

/// The expert's car at one sub-step: pose, speed, steering, arc length of its projection on
/// the path.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ExpertCar {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub v: f64,
    pub delta: f64,
    pub s: f64,
}

/// The lead vehicle as the expert sees it: its arc length along the path and its speed.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LeadSeen {
    pub s: f64,
    pub v: f64,
}

/// One sub-step's controls of the expert at `car` (already projected on the path): the
/// steering after its rate limit, and the acceleration.
pub(crate) fn controls(route: &Route, car: &ExpertCar, lead: Option<LeadSeen>) -> (f64, f64) {
    let path = &route.path;
    let (x, y, yaw, v, s) = (car.x, car.y, car.yaw, car.v, car.s);
    // Pure pursuit on the lane centre.
    let ld = (3.0 + 0.5 * v).clamp(4.0, 12.0);
    let tp = path.pose(s + ld);
    let (dx, dy) = (tp.x - x, tp.y - y);
    let lx = yaw.cos() * dx + yaw.sin() * dy;
    let ly = -yaw.sin() * dx + yaw.cos() * dy;
    let curv = 2.0 * ly / (lx * lx + ly * ly).max(1e-6);
    let cmd = (WHEELBASE * curv).atan().clamp(-MAX_STEER, MAX_STEER);
    let delta = car.delta + (cmd - car.delta).clamp(-0.8 * DT, 0.8 * DT);
    // Speed: curve and turn limits ahead, reachable at a comfortable deceleration.
    let vt = route.target_speed;
    let mut v_allow = vt;
    for j in 0..=40 {
        let ds = 2.0 * j as f64;
        let p = path.pose(s + ds);
        let lim = vt.min(p.cap).min((A_LAT / p.k.abs().max(1e-9)).sqrt());
        v_allow = v_allow.min((lim * lim + 2.0 * B_PLAN * ds).sqrt());
    }
    let mut a = (1.2 * (v_allow - v)).clamp(-4.0, 1.5);
    if let Some(l) = lead {
        let gap = (l.s - VEHICLE_HALF_LEN - (s + EGO_FRONT)).max(0.1);
        let dv = v - l.v;
        let s_star = (2.5 + v * 1.5 + v * dv / (2.0 * (1.5f64 * 2.0).sqrt())).max(0.0);
        let a_idm = 1.5 * (1.0 - (v / vt).powi(4) - (s_star / gap).powi(2));
        a = a.min(a_idm);
    }
    (delta, a.clamp(-7.0, 2.0))
}
