//! A plan as the ego states that the PDM score and the closed loop score: rear-axle poses at
//! navsim's 0.1 s, each with its speed and acceleration.

/// navsim's proposal sampling: 40 intervals of 0.1 s.
pub const INTERVAL_S: f64 = 0.1;
pub const STEPS: usize = 40;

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

fn wrap(a: f64) -> f64 {
    let a = a.rem_euclid(2.0 * std::f64::consts::PI);
    if a > std::f64::consts::PI {
        a - 2.0 * std::f64::consts::PI
    } else {
        a
    }
}
