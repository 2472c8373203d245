//! The sim car as a kinematic bicycle model at the rear axle: its limits and one integration
//! step. The expert's drive ([`super::ego`]) and the closed loop's ego move by the same step.

use super::sequence::EgoState;

/// Rear axle to front axle (m).
pub const WHEELBASE: f64 = 2.7;
/// Steering limit (rad).
pub const MAX_STEER: f64 = 0.6;
/// Ego front bumper ahead of the rear axle; half the length and width of every vehicle.
pub const EGO_FRONT: f64 = 3.7;
pub const VEHICLE_HALF_LEN: f64 = 2.25;
pub const VEHICLE_HALF_WIDTH: f64 = 0.9;
/// Ego rear bumper behind the rear axle: the ego is the same 4.5 m x 1.8 m car as the others.
pub const EGO_REAR: f64 = 2.0 * VEHICLE_HALF_LEN - EGO_FRONT;

/// What the sim car can do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CarLimits {
    /// Rear axle to front axle (m).
    pub wheelbase: f64,
    /// Largest front-wheel angle (rad).
    pub max_steer: f64,
    /// Fastest change of the front-wheel angle (rad/s).
    pub max_steer_rate: f64,
    /// Largest acceleration (m/s^2).
    pub max_accel: f64,
    /// Largest deceleration (m/s^2, positive).
    pub max_decel: f64,
    /// Top speed (m/s); the car never reverses.
    pub max_speed: f64,
}

/// The sim car: the expert drives with these limits (steering rate 0.8 rad/s, acceleration
/// -7 to +2 m/s^2). Its top speed, 20 m/s, is above every route's speed limit (6 to 14 m/s),
/// so a planner can break the limit and be scored for it.
pub const SIM_CAR: CarLimits = CarLimits {
    wheelbase: WHEELBASE,
    max_steer: MAX_STEER,
    max_steer_rate: 0.8,
    max_accel: 2.0,
    max_decel: 7.0,
    max_speed: 20.0,
};

/// The car's state: rear-axle pose, speed, and the steering angle and acceleration it applies
/// over the step that starts here.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CarState {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    /// m/s, along the heading.
    pub v: f64,
    /// Front-wheel angle (rad, left positive).
    pub steer: f64,
    /// dv/dt (m/s^2).
    pub accel: f64,
}

impl CarState {
    /// The ego status a planner reads, as the sim's sequences state it: velocity `[v, 0]`,
    /// acceleration `[dv/dt, v * yaw rate]`.
    pub fn ego_status(&self) -> EgoState {
        EgoState {
            velocity: [self.v as f32, 0.0],
            acceleration: [
                self.accel as f32,
                (self.v * self.v * self.steer.tan() / SIM_CAR.wheelbase) as f32,
            ],
        }
    }

    pub fn pose(&self) -> [f64; 3] {
        [self.x, self.y, self.yaw]
    }

    /// The state `dt` seconds later under the commanded acceleration and steering angle, each
    /// held within the limits (the angle moves towards its command at the steering rate).
    pub fn step(&self, accel_cmd: f64, steer_cmd: f64, dt: f64, limits: &CarLimits) -> CarState {
        let target = steer_cmd.clamp(-limits.max_steer, limits.max_steer);
        let rate = limits.max_steer_rate * dt;
        let steer = self.steer + (target - self.steer).clamp(-rate, rate);
        let a = accel_cmd.clamp(-limits.max_decel, limits.max_accel);
        let v_new = (self.v + a * dt).clamp(0.0, limits.max_speed);
        let (x, y, yaw) = advance(
            (self.x, self.y, self.yaw),
            (self.v, v_new),
            steer,
            limits.wheelbase,
            dt,
        );
        CarState {
            x,
            y,
            yaw,
            v: v_new,
            steer,
            accel: (v_new - self.v) / dt,
        }
    }
}

/// One step of the kinematic bicycle at the rear axle from `pose` while the speed goes from
/// `v` to `v_new` at a steering angle `steer`: the mean speed along the midpoint heading.
pub(crate) fn advance(
    (x, y, yaw): (f64, f64, f64),
    (v, v_new): (f64, f64),
    steer: f64,
    wheelbase: f64,
    dt: f64,
) -> (f64, f64, f64) {
    let vm = 0.5 * (v + v_new);
    let dyaw = vm * steer.tan() / wheelbase * dt;
    (
        x + vm * dt * (yaw + 0.5 * dyaw).cos(),
        y + vm * dt * (yaw + 0.5 * dyaw).sin(),
        yaw + dyaw,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at_rest() -> CarState {
        CarState {
            x: 0.0,
            y: 0.0,
            yaw: 0.0,
            v: 0.0,
            steer: 0.0,
            accel: 0.0,
        }
    }

    #[test]
    fn the_limits_hold_whatever_is_commanded() {
        let mut s = at_rest();
        for _ in 0..400 {
            let next = s.step(100.0, 10.0, 0.05, &SIM_CAR);
            assert!(next.accel <= SIM_CAR.max_accel + 1e-9, "{next:?}");
            assert!((next.steer - s.steer).abs() <= SIM_CAR.max_steer_rate * 0.05 + 1e-12);
            assert!(next.steer <= SIM_CAR.max_steer && next.v <= SIM_CAR.max_speed);
            s = next;
        }
        assert_eq!(s.v, SIM_CAR.max_speed);
        assert_eq!(s.steer, SIM_CAR.max_steer);
        // Braking stops the car; it does not reverse.
        for _ in 0..200 {
            let next = s.step(-100.0, 0.0, 0.05, &SIM_CAR);
            assert!(next.accel >= -SIM_CAR.max_decel - 1e-9, "{next:?}");
            s = next;
        }
        assert_eq!(s.v, 0.0);
    }

    #[test]
    fn a_held_steering_angle_drives_a_circle_of_the_bicycle_radius() {
        let steer = 0.1f64;
        let mut s = CarState {
            v: 10.0,
            steer,
            ..at_rest()
        };
        let radius = SIM_CAR.wheelbase / steer.tan();
        for _ in 0..200 {
            s = s.step(0.0, steer, 0.05, &SIM_CAR);
            // The circle's centre is (0, radius).
            let r = s.x.hypot(s.y - radius);
            assert!((r - radius).abs() < 1e-3 * radius, "{s:?}");
        }
        assert!((s.yaw - 10.0 * 10.0 / radius).abs() < 1e-9, "{s:?}");
        let status = s.ego_status();
        assert!((status.acceleration[1] as f64 - 100.0 / radius).abs() < 1e-4);
    }
}
