//! Footprints of the ego and the other objects, and how they meet: box corners, the
//! separating-axis test, and where an object lies from the ego's heading (ahead, behind).
//! Shared by the open-loop PDM score and the closed loop's scores.

use unidwm_sim::{Track, EGO_FRONT, EGO_REAR, VEHICLE_HALF_WIDTH};

/// An object is ahead within this angle of the ego's heading, behind beyond the other (deg).
const AHEAD_DEG: f64 = 30.0;
const BEHIND_DEG: f64 = 150.0;

/// Corners of the ego's box at a rear-axle pose: front left, rear left, rear right, front right
/// (navsim's order).
pub(crate) fn ego_corners([x, y, h]: [f64; 3]) -> [[f64; 2]; 4] {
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

pub(crate) fn ego_center([x, y, h]: [f64; 3]) -> [f64; 2] {
    let l = 0.5 * (EGO_FRONT - EGO_REAR);
    [x + h.cos() * l, y + h.sin() * l]
}

pub(crate) fn track_corners(t: &Track) -> [[f64; 2]; 4] {
    let (c, s) = (t.yaw.cos(), t.yaw.sin());
    let [hl, hw] = t.half;
    let at = |l: f64, w: f64| [t.center[0] + c * l - s * w, t.center[1] + s * l + c * w];
    [at(hl, hw), at(-hl, hw), at(-hl, -hw), at(hl, -hw)]
}

/// Whether two convex polygons (or a segment and a polygon) touch: no separating axis among
/// their edge normals.
pub(crate) fn intersects(a: &[[f64; 2]], b: &[[f64; 2]]) -> bool {
    // Apart along x or y: they cannot touch (a cheap exit; the edge normals decide the rest).
    let bounds = |pts: &[[f64; 2]], k: usize| {
        pts.iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p[k]), hi.max(p[k]))
            })
    };
    for k in 0..2 {
        let ((alo, ahi), (blo, bhi)) = (bounds(a, k), bounds(b, k));
        if ahi < blo || bhi < alo {
            return false;
        }
    }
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

pub(crate) fn is_ahead(pose: [f64; 3], p: [f64; 2]) -> bool {
    relative_angle(pose, p) < AHEAD_DEG.to_radians()
}

pub(crate) fn is_behind(pose: [f64; 3], p: [f64; 2]) -> bool {
    relative_angle(pose, p) > BEHIND_DEG.to_radians()
}

#[cfg(test)]
mod tests {
    use super::*;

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
