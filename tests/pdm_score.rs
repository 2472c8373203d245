//! NAVSIM's PDM score (`unidwm::eval::pdm`): hand-made scenes with known scores, then the sim's
//! own worlds (the ground-truth future against the privileged reference, a plan into a
//! stopped vehicle, a plan off the road).

use unidwm::eval::pdm::{
    interpolate, plan_states, reference_states, score, score_plan, states, PdmScores, Scene, State,
};
use unidwm::sim::{generate_motion, Scenario, Track, Truth, EGO_FRONT, VEHICLE_HALF_LEN};

/// A straight road along x: the ego's lane |y| <= 1.75 (lane 0), the next lane up to y = 5.25
/// (lane 1), kerbs beyond; progress is x. Objects move at constant velocity.
struct Road {
    objects: Vec<(Track, [f64; 2])>,
}

impl Road {
    fn new() -> Self {
        Self {
            objects: Vec::new(),
        }
    }

    /// A 4.5 m x 1.8 m object centred at (x, y) at t = 0, moving at `v` (m/s, x and y).
    fn with(mut self, vehicle: bool, x: f64, y: f64, v: [f64; 2]) -> Self {
        let track = Track {
            id: self.objects.len(),
            vehicle,
            center: [x, y],
            half: [VEHICLE_HALF_LEN, 0.9],
            yaw: 0.0,
            speed: v[0].hypot(v[1]),
        };
        self.objects.push((track, v));
        self
    }
}

impl Scene for Road {
    fn tracks(&self, t: f64) -> Vec<Track> {
        self.objects
            .iter()
            .map(|(tr, v)| Track {
                center: [tr.center[0] + v[0] * t, tr.center[1] + v[1] * t],
                ..*tr
            })
            .collect()
    }
    fn drivable(&self, p: [f64; 2]) -> bool {
        (-1.75..=5.25).contains(&p[1])
    }
    fn lanes(&self, p: [f64; 2]) -> Vec<usize> {
        let mut lanes = Vec::new();
        if (-1.75..=1.75).contains(&p[1]) {
            lanes.push(0);
        }
        if (1.75..=5.25).contains(&p[1]) {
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

/// Scored states of a plan given as (x, y) at 0.5 .. 4 s, headings along its motion, the ego
/// starting at `speed0` straight ahead.
fn plan(xy: impl Fn(f64) -> [f64; 2], speed0: f64) -> Vec<State> {
    let mut prev = [0.0, 0.0];
    let poses: Vec<[f32; 3]> = (1..=8)
        .map(|k| {
            let p = xy(0.5 * k as f64);
            let (dx, dy) = (p[0] - prev[0], p[1] - prev[1]);
            let h = if dx.hypot(dy) > 1e-9 {
                dy.atan2(dx)
            } else {
                0.0
            };
            prev = p;
            [p[0] as f32, p[1] as f32, h as f32]
        })
        .collect();
    states(&interpolate(&poses, 0.5), speed0, [0.0, 0.0])
}

fn straight(v: f64) -> Vec<State> {
    plan(|t| [v * t, 0.0], v)
}

fn close(a: f32, b: f64) -> bool {
    (a as f64 - b).abs() < 1e-4
}

fn assert_scores(s: PdmScores, nc: f64, dac: f64, ep: f64, ttc: f64, c: f64) {
    let pdms = nc * dac * (5.0 * ep + 5.0 * ttc + 2.0 * c) / 12.0;
    assert!(
        close(s.nc, nc)
            && close(s.dac, dac)
            && close(s.ep, ep)
            && close(s.ttc, ttc)
            && close(s.c, c)
            && close(s.pdms, pdms),
        "{s:?}, expected nc {nc} dac {dac} ep {ep} ttc {ttc} c {c} pdms {pdms}"
    );
}

#[test]
fn a_clear_road_scores_one_and_progress_is_relative_to_the_reference() {
    let road = Road::new();
    let reference = straight(10.0);
    assert_scores(
        score(&road, &reference, &reference).unwrap(),
        1.0,
        1.0,
        1.0,
        1.0,
        1.0,
    );
    // Half the reference's 40 m: EP 0.5, PDMS (5 x 0.5 + 5 + 2) / 12.
    let half = score(&road, &reference, &straight(5.0)).unwrap();
    assert_scores(half, 1.0, 1.0, 0.5, 1.0, 1.0);
    assert!(close(half.pdms, 9.5 / 12.0));
    // A plan ahead of the reference caps EP at 1.
    assert_scores(
        score(&road, &straight(5.0), &reference).unwrap(),
        1.0,
        1.0,
        1.0,
        1.0,
        1.0,
    );
    // NAVSIM's threshold: when nobody progresses more than 5 m, EP is 1.
    let crawl = score(&road, &straight(1.2), &straight(0.4)).unwrap();
    assert_scores(crawl, 1.0, 1.0, 1.0, 1.0, 1.0);
}

#[test]
fn a_plan_through_a_stopped_vehicle_scores_nc_zero_and_a_static_object_half() {
    // NAVSIM (pdm_scorer.py): hitting a stopped track is at fault, and scores 0 when the
    // track is a vehicle (a parked car included) and 0.5 when it is a static object.
    // The reference stops 3 m short of the object (16 m of progress).
    let stop = plan(|t| [(10.0 * t - 1.5 * t * t).min(16.0), 0.0], 10.0);
    let parked = Road::new().with(true, 25.0, 0.0, [0.0, 0.0]);
    assert_eq!(score(&parked, &stop, &stop).unwrap().nc, 1.0);
    // Through it at 10 m/s: NC 0 (so EP 0 and PDMS 0), TTC 0.
    let s = score(&parked, &stop, &straight(10.0)).unwrap();
    assert_scores(s, 0.0, 1.0, 0.0, 0.0, 1.0);
    assert_eq!(s.pdms, 0.0);
    // Through a static object: NC 0.5; its 40 m x 0.5 beats the reference's 16 m, so EP 1.
    let cone = Road::new().with(false, 25.0, 0.0, [0.0, 0.0]);
    let s = score(&cone, &stop, &straight(10.0)).unwrap();
    assert_scores(s, 0.5, 1.0, 1.0, 0.0, 1.0);
    assert!(close(s.pdms, 0.5 * 7.0 / 12.0));
}

#[test]
fn a_plan_off_the_kerb_scores_dac_zero() {
    // Drifting 0.5 m/s to the right: the front right corner passes the kerb at y = -1.75
    // after about 1.3 s.
    let off = plan(|t| [10.0 * t, -0.5 * t], 10.0);
    let s = score(&Road::new(), &straight(10.0), &off).unwrap();
    assert_eq!((s.dac, s.pdms), (0.0, 0.0), "{s:?}");
    assert_eq!(s.nc, 1.0);
    // The same drift for 1 s only (0.5 m) keeps every corner on the lane.
    let near = plan(|t| [10.0 * t, -0.5 * t.min(1.0)], 10.0);
    assert_eq!(
        score(&Road::new(), &straight(10.0), &near).unwrap().dac,
        1.0
    );
}

#[test]
fn ttc_catches_a_slower_lead_that_is_not_hit_within_the_horizon() {
    // A lead at 5 m/s with a 22 m gap to the ego's front bumper: contact after 4.4 s, but at
    // 4 s the ego projected 0.9 s ahead (closing 4.5 m) overlaps it.
    let gap = |g: f64| EGO_FRONT + g + VEHICLE_HALF_LEN;
    let reference = straight(10.0);
    let close_lead = Road::new().with(true, gap(22.0), 0.0, [5.0, 0.0]);
    let s = score(&close_lead, &reference, &straight(10.0)).unwrap();
    assert_scores(s, 1.0, 1.0, 1.0, 0.0, 1.0);
    assert!(close(s.pdms, 7.0 / 12.0));
    // With 40 m the gap never falls below 4.5 m.
    let far_lead = Road::new().with(true, gap(40.0), 0.0, [5.0, 0.0]);
    assert_scores(
        score(&far_lead, &reference, &straight(10.0)).unwrap(),
        1.0,
        1.0,
        1.0,
        1.0,
        1.0,
    );
}

#[test]
fn only_at_fault_collisions_count() {
    let reference = straight(10.0);
    // Rear-ended by a faster car: not the ego's fault. TTC is 0 all the same, as in NAVSIM,
    // which compares the ego's pose now with the car's position 0.9 s later (ahead of it).
    let chaser = Road::new().with(true, -10.0, 0.0, [15.0, 0.0]);
    let s = score(&chaser, &reference, &straight(10.0)).unwrap();
    assert_eq!((s.nc, s.ttc), (1.0, 0.0), "{s:?}");
    // A slower chaser that never reaches the ego projected ahead leaves TTC at 1.
    let slow = Road::new().with(true, -10.0, 0.0, [11.0, 0.0]);
    assert_eq!(score(&slow, &reference, &straight(10.0)).unwrap().ttc, 1.0);
    // A car in the next lane drifts into the ego's side while the ego keeps its lane: not at
    // fault.
    let drifter = Road::new().with(true, 1.0, 3.5, [10.0, -0.5]);
    assert_eq!(
        score(&drifter, &reference, &straight(10.0)).unwrap().nc,
        1.0
    );
    // The ego changes lanes into a car beside it: a side collision while straddling lanes is
    // at fault.
    let beside = Road::new().with(true, 1.0, 3.5, [10.0, 0.0]);
    let change = plan(|t| [10.0 * t, 0.6 * t], 10.0);
    assert_eq!(score(&beside, &reference, &change).unwrap().nc, 0.0);
    // An object the ego already overlaps at t = 0 is never blamed on the plan.
    let overlapping = Road::new().with(true, 1.0, 0.0, [10.0, 0.0]);
    assert_eq!(
        score(&overlapping, &reference, &straight(10.0)).unwrap().nc,
        1.0
    );
}

#[test]
fn comfort_flags_hard_braking_and_fast_yaw() {
    let road = Road::new();
    let reference = straight(10.0);
    // 10 m/s to a stop in 1 s: -10 m/s^2, beyond NAVSIM's -4.05.
    let brake = plan(
        |t| [if t < 1.0 { 10.0 * t - 5.0 * t * t } else { 5.0 }, 0.0],
        10.0,
    );
    let s = score(&road, &reference, &brake).unwrap();
    assert_eq!(s.c, 0.0, "{s:?}");
    // A gentle stop (1.5 m/s^2) is comfortable.
    let gentle = plan(|t| [10.0 * t - 0.75 * t * t, 0.0], 10.0);
    assert_eq!(score(&road, &reference, &gentle).unwrap().c, 1.0);
    // 1.2 rad/s at 3 m/s (3.6 m/s^2 lateral, within 4.89): the yaw rate exceeds 0.95 rad/s.
    let (v, w) = (3.0, 1.2);
    let circle: Vec<[f64; 3]> = (0..=40)
        .map(|k| {
            let h = w * k as f64 * 0.1;
            [v / w * h.sin(), v / w * (1.0 - h.cos()), h]
        })
        .collect();
    let spin = states(&circle, v, [0.0, v * w]);
    assert_eq!(score(&road, &reference, &spin).unwrap().c, 0.0);
    let (v, w) = (6.0, 0.5);
    let arc: Vec<[f64; 3]> = (0..=40)
        .map(|k| {
            let h = w * k as f64 * 0.1;
            [v / w * h.sin(), v / w * (1.0 - h.cos()), h]
        })
        .collect();
    assert_eq!(
        score(&road, &reference, &states(&arc, v, [0.0, v * w]))
            .unwrap()
            .c,
        1.0
    );
}

#[test]
fn the_ground_truth_future_scores_close_to_the_reference() {
    let (mut gt, mut reference, mut n) = (0.0, 0.0, 0);
    for seed in 1_000_000..1_000_040u64 {
        let truth = Truth::new(seed, None).unwrap();
        let motion = generate_motion(seed);
        let refs = reference_states(&truth).unwrap();
        let r = score(&truth, &refs, &refs).unwrap();
        let g = score_plan(&truth, &motion.future_poses, 0.5).unwrap();
        assert!(
            (g.pdms - r.pdms).abs() <= 0.5,
            "seed {seed}: ground truth {g:?} vs reference {r:?}"
        );
        gt += g.pdms as f64;
        reference += r.pdms as f64;
        n += 1;
    }
    let (gt, reference) = (gt / n as f64, reference / n as f64);
    eprintln!("mean PDMS: ground truth {gt:.3}, reference {reference:.3}");
    assert!(reference > 0.9, "{reference}");
    assert!((gt - reference).abs() < 0.03, "{gt} vs {reference}");
}

/// The first held-out seed whose world has a stopped vehicle 15-40 m ahead, within 10 m of
/// the ego's heading line.
fn stopped_vehicle_ahead() -> (Truth, Track) {
    for seed in 1_000_000..1_000_300u64 {
        let truth = Truth::new(seed, None).unwrap();
        if let Some(t) = truth.tracks(0.0).into_iter().find(|t| {
            t.vehicle
                && t.speed == 0.0
                && (15.0..40.0).contains(&t.center[0])
                && t.center[1].abs() < 10.0
        }) {
            return (truth, t);
        }
    }
    panic!("no stopped vehicle ahead in 300 seeds");
}

#[test]
fn a_plan_into_a_sim_vehicle_collides() {
    let (truth, car) = stopped_vehicle_ahead();
    // Straight at its centre, arriving at 3 s.
    let [cx, cy] = car.center;
    let h = cy.atan2(cx) as f32;
    let poses: Vec<[f32; 3]> = (1..=8)
        .map(|k| {
            let f = (0.5 * k as f64 / 3.0).min(1.0);
            [(cx * f) as f32, (cy * f) as f32, h]
        })
        .collect();
    let s = score_plan(&truth, &poses, 0.5).unwrap();
    assert_eq!((s.nc, s.pdms), (0.0, 0.0), "{s:?} into {car:?}");
}

#[test]
fn a_plan_across_the_sidewalk_leaves_the_drivable_area() {
    // A lead-vehicle scenario is a straight road: 15 m to the left is beyond the kerb.
    let seed = (1_000_000..1_000_100u64)
        .find(|&s| matches!(generate_motion(s).scenario, Scenario::LeadVehicle { .. }))
        .unwrap();
    let truth = Truth::new(seed, None).unwrap();
    let refs = reference_states(&truth).unwrap();
    assert_eq!(score(&truth, &refs, &refs).unwrap().dac, 1.0);
    let poses: Vec<[f32; 3]> = (1..=8)
        .map(|k| [2.0 * k as f32, 2.0 * k as f32, std::f32::consts::FRAC_PI_4])
        .collect();
    let s = score(&truth, &refs, &plan_states(&truth, &poses, 0.5)).unwrap();
    assert_eq!((s.dac, s.pdms), (0.0, 0.0), "{s:?}");
}

#[test]
fn lanes_continue_across_road_pieces_and_junctions_have_none() {
    let mut curves = 0;
    let mut junctions = 0;
    for seed in 1_000_000..1_000_100u64 {
        let truth = Truth::new(seed, None).unwrap();
        let path = truth.reference(0.1, 40).unwrap();
        match generate_motion(seed).scenario {
            // Drives that enter or leave the curve within 4 s cross from one piece to the next.
            Scenario::Curve { distance, .. } if distance.abs() < 20.0 => {
                curves += 1;
                let own = truth.lanes([path[0][0], path[0][1]]);
                assert_eq!(own.len(), 1, "seed {seed}: {own:?}");
                for &[x, y, h] in &path {
                    assert_eq!(truth.lanes([x, y]), own, "seed {seed} at ({x}, {y})");
                    assert!(!truth.in_junction([x, y]));
                    // 3.5 m to the left: the oncoming lane.
                    let left = truth.lanes([x - 3.5 * h.sin(), y + 3.5 * h.cos()]);
                    assert!(
                        left.len() == 1 && left != own,
                        "seed {seed}: {left:?} {own:?}"
                    );
                }
            }
            Scenario::Intersection { distance, .. } if (-5.0..10.0).contains(&distance) => {
                junctions += 1;
                let inside: Vec<bool> = path
                    .iter()
                    .map(|p| truth.in_junction([p[0], p[1]]))
                    .collect();
                assert!(inside.iter().any(|&b| b), "seed {seed}");
                for (p, &b) in path.iter().zip(&inside) {
                    assert_eq!(
                        b,
                        truth.lanes([p[0], p[1]]).is_empty(),
                        "seed {seed} at {p:?}"
                    );
                }
            }
            _ => {}
        }
    }
    assert!(
        curves >= 3 && junctions >= 3,
        "{curves} curves, {junctions} junctions"
    );
}
