//! The closed loop on the sim: the reference planner drives its routes, the baselines through
//! the same loop, the events that end an episode, and what an episode records. Seeds from
//! `CLOSED_LOOP_DEV_SEEDS`.

use unidwm_core::error::Result;
use unidwm_eval::closed_loop::{
    run_episode, ConstantVelocityPlanner, EpisodeEnd, EpisodeOptions, Observation, Plan, Planner,
    ReferencePlanner,
};
use unidwm_sim::{Episode, LeadMode, Scenario, CLOSED_LOOP_DEV_SEEDS};

fn dev_seeds(n: u64) -> std::ops::Range<u64> {
    CLOSED_LOOP_DEV_SEEDS.start..CLOSED_LOOP_DEV_SEEDS.start + n
}

#[test]
fn the_reference_completes_its_routes_and_beats_constant_velocity() {
    let opts = EpisodeOptions::default();
    let (mut reference_sum, mut cv_sum, mut n) = (0.0, 0.0, 0.0);
    for seed in dev_seeds(8) {
        let episode = Episode::new(seed, None).unwrap();
        let reference = run_episode(&episode, &mut ReferencePlanner::new(&episode), &opts).unwrap();
        let s = reference.scores;
        eprintln!("seed {seed}: reference {s:?}");
        assert_eq!(reference.end, EpisodeEnd::Completed, "seed {seed}");
        assert_eq!(s.no_at_fault_collisions, 1.0, "seed {seed}");
        assert_eq!(s.drivable_area_compliance, 1.0, "seed {seed}");
        assert_eq!(s.driving_direction_compliance, 1.0, "seed {seed}");
        assert!(s.ego_progress > 0.95, "seed {seed}: {s:?}");
        assert!(s.composite > 0.85, "seed {seed}: {s:?}");
        let cv = run_episode(&episode, &mut ConstantVelocityPlanner, &opts).unwrap();
        eprintln!(
            "seed {seed}: constant velocity {:?} {:?}",
            cv.end, cv.scores
        );
        reference_sum += s.composite;
        cv_sum += cv.scores.composite;
        n += 1.0;
    }
    eprintln!(
        "mean composite: reference {:.3}, constant velocity {:.3}",
        reference_sum / n,
        cv_sum / n
    );
    assert!(
        reference_sum > cv_sum + 0.1 * n,
        "{reference_sum} vs {cv_sum}"
    );
}

#[test]
fn an_episode_records_every_step_and_repeats_itself() {
    let seed = CLOSED_LOOP_DEV_SEEDS.start + 20;
    let episode = Episode::new(seed, None).unwrap();
    let opts = EpisodeOptions::default();
    let a = run_episode(&episode, &mut ReferencePlanner::new(&episode), &opts).unwrap();
    let b = run_episode(&episode, &mut ReferencePlanner::new(&episode), &opts).unwrap();
    assert_eq!(a, b);
    assert_eq!(a.steps.len(), 40);
    // 20 s at 0.05 s, t = 0 included.
    assert_eq!(a.poses.len(), 401);
    assert_eq!(a.poses[0], [0.0, 0.0, 0.0]);
    assert!((a.duration_s - 20.0).abs() < 1e-9);
    for (k, step) in a.steps.iter().enumerate() {
        assert_eq!(step.pose, a.poses[10 * k]);
    }
    let json = serde_json::to_value(&a).unwrap();
    for key in ["poses", "steps", "scores", "end", "planner"] {
        assert!(json.get(key).is_some(), "{key}");
    }
    assert!(json["scores"]["composite"].is_number());
    assert_eq!(json["end"], "completed");
    let short = EpisodeOptions { steps: 4, ..opts };
    let c = run_episode(&episode, &mut ReferencePlanner::new(&episode), &short).unwrap();
    assert_eq!(c.poses[..], a.poses[..41]);
    assert!(run_episode(
        &episode,
        &mut ConstantVelocityPlanner,
        &EpisodeOptions { steps: 41, ..opts }
    )
    .is_err());
}

/// The first dev seed whose lead vehicle stands still.
fn stopped_lead_seed() -> u64 {
    CLOSED_LOOP_DEV_SEEDS
        .clone()
        .find(|&seed| {
            matches!(
                unidwm_sim::generate_motion(seed).scenario,
                Scenario::LeadVehicle {
                    mode: LeadMode::Stopped,
                    ..
                }
            )
        })
        .expect("a dev seed with a stopped lead")
}

#[test]
fn running_into_a_stopped_car_ends_the_episode_at_fault() {
    let seed = stopped_lead_seed();
    let episode = Episode::new(seed, None).unwrap();
    let opts = EpisodeOptions::default();
    let cv = run_episode(&episode, &mut ConstantVelocityPlanner, &opts).unwrap();
    assert_eq!(
        cv.end,
        EpisodeEnd::AtFaultCollision,
        "seed {seed}: {:?}",
        cv.scores
    );
    assert!(cv.duration_s < 20.0);
    assert_eq!(cv.scores.no_at_fault_collisions, 0.0);
    assert_eq!(cv.scores.composite, 0.0);
    // The reference stops behind it.
    let reference = run_episode(&episode, &mut ReferencePlanner::new(&episode), &opts).unwrap();
    assert_eq!(
        reference.end,
        EpisodeEnd::Completed,
        "{:?}",
        reference.scores
    );
    assert!(reference.speeds.last().unwrap() < &0.5);
}

/// Stands still from the start.
struct Standing;

impl Planner for Standing {
    fn name(&self) -> String {
        "standing".into()
    }
    fn plan(&mut self, _: &Observation<'_>) -> Result<Plan> {
        Ok([[0.0; 3]; 8])
    }
}

/// Turns hard left at its current speed.
struct HardLeft;

impl Planner for HardLeft {
    fn name(&self) -> String {
        "hard-left".into()
    }
    fn plan(&mut self, o: &Observation<'_>) -> Result<Plan> {
        let v = o.ego.velocity[0].max(3.0);
        let r = 15.0f32;
        Ok(std::array::from_fn(|k| {
            let th = v * 0.5 * (k + 1) as f32 / r;
            [r * th.sin(), r * (1.0 - th.cos()), th]
        }))
    }
}

#[test]
fn standing_still_makes_no_progress_and_leaving_the_road_ends_the_episode() {
    let seed = CLOSED_LOOP_DEV_SEEDS.start + 3;
    let episode = Episode::new(seed, None).unwrap();
    let opts = EpisodeOptions::default();
    let stand = run_episode(&episode, &mut Standing, &opts).unwrap();
    assert_eq!(stand.end, EpisodeEnd::Completed);
    assert_eq!(stand.scores.making_progress, 0.0, "{:?}", stand.scores);
    assert_eq!(stand.scores.composite, 0.0);
    assert!(stand.speeds.last().unwrap() < &1e-6);
    let left = run_episode(&episode, &mut HardLeft, &opts).unwrap();
    assert!(
        matches!(left.end, EpisodeEnd::OffRoad | EpisodeEnd::AtFaultCollision),
        "{:?}",
        left.end
    );
    assert!(left.duration_s < 10.0, "{}", left.duration_s);
    assert_eq!(left.scores.composite, 0.0);
    // Across the oncoming lane before it left the road.
    assert!(
        left.scores.drivable_area_compliance == 0.0 || left.scores.no_at_fault_collisions < 1.0
    );
}

#[test]
fn the_animation_has_a_frame_per_plan_with_the_plan_drawn() {
    let seed = CLOSED_LOOP_DEV_SEEDS.start + 7;
    let episode = Episode::new(seed, None).unwrap();
    let opts = EpisodeOptions {
        steps: 3,
        ..EpisodeOptions::default()
    };
    let record = run_episode(&episode, &mut ReferencePlanner::new(&episode), &opts).unwrap();
    let path = std::env::temp_dir().join(format!("unidwm-animation-{}.png", std::process::id()));
    unidwm_eval::closed_loop::write_animation(&path, &episode, &record).unwrap();
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let control = reader.info().animation_control.expect("an animated PNG");
    assert_eq!(control.num_frames, 3);
    let (w, h) = (reader.info().width, reader.info().height);
    assert_eq!((w, h), (448 + 4 + 256, 256));
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let mut frames = 0;
    while reader.next_frame(&mut buf).is_ok() {
        // The plan's colour on both panels: the camera's left part and the bird's-eye view.
        let plan = |u0: u32, u1: u32| {
            (0..h).any(|v| {
                (u0..u1).any(|u| {
                    let i = 3 * (v * w + u) as usize;
                    buf[i..i + 3] == [0, 230, 255]
                })
            })
        };
        assert!(plan(0, 448), "frame {frames}: no plan on the camera");
        assert!(
            plan(452, w),
            "frame {frames}: no plan on the bird's-eye view"
        );
        frames += 1;
    }
    assert_eq!(frames, 3);
    std::fs::remove_file(&path).unwrap();
}
