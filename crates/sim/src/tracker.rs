//! Following a plan: how the closed loop turns a planner's poses into the car's motion, as
//! nuPlan and NAVSIM track a plan with a controller on a kinematic bicycle model (they use an
//! LQR; this is pure pursuit for the steering and a PD loop on the planned station for the
//! speed, which follows the sim's smooth plans as closely, see the tests).
//!
//! A plan is `n` rear-axle poses `(x, y, heading)` at `interval` seconds in the ego frame of
//! the state it was planned from (x forward, y left). The tracker joins the start and the poses
//! by cubic Hermite curves whose tangents follow the poses' headings (so an arc stays an arc,
//! not a polygon), and times the station along that path by a cubic Hermite through the poses'
//! stations, starting at the car's speed. Past the last pose the path goes straight on and the
//! speed holds.

use super::vehicle::{CarLimits, CarState};

/// Station error gain (1/s^2) and speed error gain (1/s): critically damped (2 sqrt(1) = 2).
const STATION_GAIN: f64 = 1.0;
const SPEED_GAIN: f64 = 2.0;
/// Pure-pursuit look-ahead distance: this many seconds at the car's speed, within bounds (m).
const LOOKAHEAD_TIME: f64 = 0.6;
const MIN_LOOKAHEAD: f64 = 3.0;
const MAX_LOOKAHEAD: f64 = 12.0;
/// Samples of the reference path per interval of the plan.
const SAMPLES: usize = 16;

/// A plan made ready to follow, in the world frame.
#[derive(Debug, Clone)]
pub struct PlanTracker {
    /// The reference path: `(x, y, heading, arc length)` from the start pose.
    path: Vec<[f64; 4]>,
    /// Station (arc length) and speed of the reference at each pose, the start first.
    knot_s: Vec<f64>,
    knot_v: Vec<f64>,
    interval: f64,
}

/// The cubic Hermite basis at `u` in [0, 1]: weights of p0, m0, p1, m1.
fn hermite(u: f64) -> [f64; 4] {
    let (u2, u3) = (u * u, u * u * u);
    [
        2.0 * u3 - 3.0 * u2 + 1.0,
        u3 - 2.0 * u2 + u,
        -2.0 * u3 + 3.0 * u2,
        u3 - u2,
    ]
}

impl PlanTracker {
    /// The plan `poses` (at `interval` s, in the ego frame of `start`) in the world frame.
    pub fn new(start: &CarState, poses: &[[f32; 3]], interval: f64) -> Self {
        let (c, s) = (start.yaw.cos(), start.yaw.sin());
        let mut knots = vec![[start.x, start.y, start.yaw]];
        for p in poses {
            let (x, y) = (p[0] as f64, p[1] as f64);
            let prev = knots[knots.len() - 1][2];
            let h = start.yaw + p[2] as f64;
            // Unwrapped against the previous knot, so a heading near +-pi does not spin.
            let h = prev + super::road::wrap_angle(h - prev);
            knots.push([start.x + c * x - s * y, start.y + s * x + c * y, h]);
        }
        let mut path = vec![[start.x, start.y, start.yaw, 0.0]];
        let mut knot_s = vec![0.0];
        for w in knots.windows(2) {
            let ([x0, y0, h0], [x1, y1, h1]) = (w[0], w[1]);
            let chord = (x1 - x0).hypot(y1 - y0);
            let (m0, m1) = (
                [chord * h0.cos(), chord * h0.sin()],
                [chord * h1.cos(), chord * h1.sin()],
            );
            for j in 1..=SAMPLES {
                let u = j as f64 / SAMPLES as f64;
                let b = hermite(u);
                let x = b[0] * x0 + b[1] * m0[0] + b[2] * x1 + b[3] * m1[0];
                let y = b[0] * y0 + b[1] * m0[1] + b[2] * y1 + b[3] * m1[1];
                let [px, py, ph, ps] = path[path.len() - 1];
                let d = (x - px).hypot(y - py);
                let h = if d > 1e-6 { (y - py).atan2(x - px) } else { ph };
                path.push([x, y, h, ps + d]);
            }
            knot_s.push(path[path.len() - 1][3]);
        }
        let n = knot_s.len() - 1;
        let knot_v = (0..=n)
            .map(|i| match i {
                0 => start.v,
                _ if i == n => (knot_s[n] - knot_s[n - 1]) / interval,
                _ => (knot_s[i + 1] - knot_s[i - 1]) / (2.0 * interval),
            })
            .collect();
        Self {
            path,
            knot_s,
            knot_v,
            interval,
        }
    }

    /// Station, speed and acceleration of the reference `tau` seconds after the start.
    fn reference(&self, tau: f64) -> (f64, f64, f64) {
        let n = self.knot_s.len() - 1;
        let i = ((tau / self.interval).floor().max(0.0) as usize).min(n);
        if n == 0 || tau >= n as f64 * self.interval {
            let v = self.knot_v[n];
            return (
                self.knot_s[n] + v * (tau - n as f64 * self.interval),
                v,
                0.0,
            );
        }
        let d = self.interval;
        let u = (tau - i as f64 * d) / d;
        let (p0, p1) = (self.knot_s[i], self.knot_s[i + 1]);
        let (m0, m1) = (self.knot_v[i] * d, self.knot_v[i + 1] * d);
        let b = hermite(u);
        let s = b[0] * p0 + b[1] * m0 + b[2] * p1 + b[3] * m1;
        // The basis's first and second derivatives in u, then the chain rule to tau.
        let db = [
            6.0 * u * u - 6.0 * u,
            3.0 * u * u - 4.0 * u + 1.0,
            -6.0 * u * u + 6.0 * u,
            3.0 * u * u - 2.0 * u,
        ];
        let ddb = [
            12.0 * u - 6.0,
            6.0 * u - 4.0,
            -12.0 * u + 6.0,
            6.0 * u - 2.0,
        ];
        let ds = db[0] * p0 + db[1] * m0 + db[2] * p1 + db[3] * m1;
        let dds = ddb[0] * p0 + ddb[1] * m0 + ddb[2] * p1 + ddb[3] * m1;
        (s, ds / d, dds / (d * d))
    }

    /// The point of the path at arc length `s` (straight on past its end).
    fn point_at(&self, s: f64) -> [f64; 2] {
        let k = self
            .path
            .partition_point(|p| p[3] < s)
            .clamp(1, self.path.len() - 1);
        let ([x0, y0, _, s0], [x1, y1, h1, s1]) = (self.path[k - 1], self.path[k]);
        if s > s1 {
            return [x1 + (s - s1) * h1.cos(), y1 + (s - s1) * h1.sin()];
        }
        let f = if s1 > s0 { (s - s0) / (s1 - s0) } else { 0.0 };
        [x0 + f * (x1 - x0), y0 + f * (y1 - y0)]
    }

    /// Arc length of the path point nearest to (x, y) (along the last heading past the end).
    fn station_of(&self, x: f64, y: f64) -> f64 {
        let mut best = (f64::INFINITY, 0.0);
        let last = self.path.len() - 1;
        for k in 1..=last {
            let ([x0, y0, _, s0], [x1, y1, _, s1]) = (self.path[k - 1], self.path[k]);
            let (dx, dy) = (x1 - x0, y1 - y0);
            let len2 = dx * dx + dy * dy;
            let mut f = if len2 > 0.0 {
                ((x - x0) * dx + (y - y0) * dy) / len2
            } else {
                0.0
            };
            f = if k == last {
                f.max(0.0)
            } else {
                f.clamp(0.0, 1.0)
            };
            let d2 = (x0 + f * dx - x).powi(2) + (y0 + f * dy - y).powi(2);
            if d2 < best.0 {
                best = (d2, s0 + f * (s1 - s0));
            }
        }
        best.1
    }

    /// The acceleration and steering angle to command `tau` seconds after the start.
    pub fn command(&self, tau: f64, car: &CarState, limits: &CarLimits) -> (f64, f64) {
        let (s_ref, v_ref, a_ref) = self.reference(tau);
        let s_car = self.station_of(car.x, car.y);
        let accel = a_ref + SPEED_GAIN * (v_ref.max(0.0) - car.v) + STATION_GAIN * (s_ref - s_car);
        let lookahead = (LOOKAHEAD_TIME * car.v).clamp(MIN_LOOKAHEAD, MAX_LOOKAHEAD);
        let [tx, ty] = self.point_at(s_car + lookahead);
        let (dx, dy) = (tx - car.x, ty - car.y);
        let (c, s) = (car.yaw.cos(), car.yaw.sin());
        let (lx, ly) = (c * dx + s * dy, -s * dx + c * dy);
        let curvature = 2.0 * ly / (lx * lx + ly * ly).max(1e-6);
        (accel, (limits.wheelbase * curvature).atan())
    }
}

/// The car's states every `dt` seconds (not the start) while it follows `poses` (at `interval`
/// s in its ego frame) for `duration` seconds.
pub fn track(
    start: &CarState,
    poses: &[[f32; 3]],
    interval: f64,
    duration: f64,
    dt: f64,
    limits: &CarLimits,
) -> Vec<CarState> {
    let tracker = PlanTracker::new(start, poses, interval);
    let steps = (duration / dt).round() as usize;
    let mut car = *start;
    (0..steps)
        .map(|k| {
            let (accel, steer) = tracker.command(k as f64 * dt, &car, limits);
            car = car.step(accel, steer, dt, limits);
            car
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::super::vehicle::SIM_CAR;
    use super::*;

    const DT: f64 = 0.05;

    fn moving(v: f64) -> CarState {
        CarState {
            x: 0.0,
            y: 0.0,
            yaw: 0.0,
            v,
            steer: 0.0,
            accel: 0.0,
        }
    }

    /// Poses at 0.5 s for 4 s of a circle of radius `r` (left positive) at speed `v`, in the
    /// frame of a car on it at the origin heading along +x.
    fn arc(r: f64, v: f64) -> Vec<[f32; 3]> {
        (1..=8)
            .map(|k| {
                let th = v * 0.5 * k as f64 / r;
                [
                    (r * th.sin()) as f32,
                    (r * (1.0 - th.cos())) as f32,
                    th as f32,
                ]
            })
            .collect()
    }

    #[test]
    fn a_straight_plan_is_followed_exactly() {
        let plan: Vec<[f32; 3]> = (1..=8).map(|k| [5.0 * k as f32, 0.0, 0.0]).collect();
        let states = track(&moving(10.0), &plan, 0.5, 4.0, DT, &SIM_CAR);
        assert_eq!(states.len(), 80);
        for (k, s) in states.iter().enumerate() {
            let t = (k + 1) as f64 * DT;
            assert!(s.y.abs() < 1e-9 && s.yaw.abs() < 1e-9, "{s:?}");
            assert!(
                (s.x - 10.0 * t).abs() < 1e-6 && (s.v - 10.0).abs() < 1e-6,
                "{s:?}"
            );
        }
    }

    #[test]
    fn an_arc_is_followed_within_ten_centimetres() {
        // Radius 40 m at 10 m/s (2.5 m/s^2 sideways, the expert's bound), from a straight wheel.
        let (r, v) = (40.0, 10.0);
        let states = track(&moving(v), &arc(r, v), 0.5, 4.0, DT, &SIM_CAR);
        let worst = states
            .iter()
            .map(|s| (s.x.hypot(s.y - r) - r).abs())
            .fold(0.0, f64::max);
        assert!(worst < 0.1, "off the arc by {worst} m");
        let end = states.last().unwrap();
        let goal = arc(r, v)[7];
        let miss = (end.x - goal[0] as f64).hypot(end.y - goal[1] as f64);
        assert!(miss < 0.3 && (end.v - v).abs() < 0.1, "{miss} m, {end:?}");
    }

    /// The plan a planner that knows the circle (centre (0, r), radius |r|, at speed v) makes
    /// from `car`: the circle's poses from its point nearest the car, in the car's frame.
    fn circle_plan(car: &CarState, r: f64, v: f64) -> Vec<[f32; 3]> {
        let (dx, dy) = (car.x, car.y - r);
        let angle = dy.atan2(dx);
        let (ox, oy) = (angle.cos() * r.abs(), r + angle.sin() * r.abs());
        let tangent = angle + r.signum() * std::f64::consts::FRAC_PI_2;
        let (ct, st) = (tangent.cos(), tangent.sin());
        let (c, s) = (car.yaw.cos(), car.yaw.sin());
        arc(r, v)
            .iter()
            .map(|p| {
                let (px, py) = (p[0] as f64, p[1] as f64);
                let x = ox + ct * px - st * py - car.x;
                let y = oy + st * px + ct * py - car.y;
                let h = tangent + p[2] as f64 - car.yaw;
                [(c * x + s * y) as f32, (-s * x + c * y) as f32, h as f32]
            })
            .collect()
    }

    #[test]
    fn replanning_every_half_second_stays_on_a_right_turn() {
        // The closed loop's use: every 0.5 s a fresh plan from where the car is, for 20 s round
        // a 12 m radius to the right at 6 m/s (3 m/s^2 sideways).
        let (r, v) = (-12.0, 6.0);
        let mut car = moving(v);
        for _ in 0..40 {
            let states = track(&car, &circle_plan(&car, r, v), 0.5, 0.5, DT, &SIM_CAR);
            for st in &states {
                let off = st.x.hypot(st.y - r) - r.abs();
                assert!(off.abs() < 0.15, "off the circle by {off} m at {st:?}");
            }
            car = *states.last().unwrap();
        }
        assert!((car.v - v).abs() < 0.1, "{car:?}");
        // 120 m round a 12 m circle: 10 rad.
        assert!((car.yaw + 120.0 / 12.0).abs() < 0.1, "{car:?}");
    }

    #[test]
    fn a_stop_is_reached_where_the_plan_stops() {
        // From 10 m/s to a stop 16 m ahead at 3 s (about -3.3 m/s^2), then standing.
        let plan: Vec<[f32; 3]> = (1..=8)
            .map(|k| {
                let t = (0.5 * k as f32).min(3.2);
                [10.0 * t - 10.0 * t * t / 6.4, 0.0, 0.0]
            })
            .collect();
        let states = track(&moving(10.0), &plan, 0.5, 4.0, DT, &SIM_CAR);
        let end = states.last().unwrap();
        assert!((end.x - 16.0).abs() < 0.5 && end.v < 0.3, "{end:?}");
        assert!(states.iter().all(|s| s.v >= 0.0 && s.x < 16.5));
    }

    #[test]
    fn impossible_plans_are_followed_within_the_cars_limits() {
        // 0 to 40 m/s in 4 s and a 3 m radius turn: the car does what it can.
        let fast: Vec<[f32; 3]> = (1..=8)
            .map(|k| [5.0 * (0.5 * k as f32).powi(2), 0.0, 0.0])
            .collect();
        let tight = arc(3.0, 5.0);
        for (plan, v0) in [(fast, 0.0), (tight, 5.0)] {
            let mut prev = moving(v0);
            for s in track(&moving(v0), &plan, 0.5, 4.0, DT, &SIM_CAR) {
                assert!(s.accel <= SIM_CAR.max_accel + 1e-9 && s.v <= SIM_CAR.max_speed);
                assert!(s.accel >= -SIM_CAR.max_decel - 1e-9);
                assert!(s.steer.abs() <= SIM_CAR.max_steer + 1e-12);
                assert!((s.steer - prev.steer).abs() <= SIM_CAR.max_steer_rate * DT + 1e-12);
                prev = s;
            }
        }
    }
}
