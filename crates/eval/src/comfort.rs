//! navsim's comfort check (`pdm_comfort_metrics.py`): bounds on the Savitzky-Golay-filtered
//! longitudinal and lateral acceleration, jerk, longitudinal jerk, yaw rate and yaw
//! acceleration. Shared by the open-loop PDM score and the closed loop's scores.

use super::states::{State, INTERVAL_S};

/// navsim's comfort bounds (`pdm_comfort_metrics.py`).
const MAX_LON_ACCEL: f64 = 2.40;
const MIN_LON_ACCEL: f64 = -4.05;
const MAX_ABS_LAT_ACCEL: f64 = 4.89;
const MAX_ABS_JERK: f64 = 8.37;
const MAX_ABS_LON_JERK: f64 = 4.13;
const MAX_ABS_YAW_ACCEL: f64 = 1.93;
const MAX_ABS_YAW_RATE: f64 = 0.95;

fn wrap(a: f64) -> f64 {
    let a = a.rem_euclid(2.0 * std::f64::consts::PI);
    if a > std::f64::consts::PI {
        a - 2.0 * std::f64::consts::PI
    } else {
        a
    }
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

/// navsim's `ego_is_comfortable`, with its filter windows (`long_window` samples for
/// accelerations and jerks, navsim's whole 41-sample horizon; 8 for the acceleration under a
/// jerk; 5 for yaw rate and yaw acceleration).
pub(crate) fn comfortable(states: &[State], long_window: usize) -> bool {
    let n = long_window.min(states.len());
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
}
