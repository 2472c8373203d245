//! A closed-loop episode's world: the seed's route laid out long enough for
//! [`EPISODE_SECONDS`] of driving and the expert's future beyond it, the other vehicles on
//! their scripted motion for as long (non-reactive, as nuPlan's CLS-NR), the expert's own
//! drive of it (the sim's route-following driver), and the front camera rendered from any ego
//! pose at any time.
//!
//! Everything is in the episode frame: the expert's ego frame at t = 0 (x forward, y left,
//! origin at the rear axle), with t = 0 at the seed's last history frame. The expert's first
//! seconds are the seed's sequence (the same route, decor, vehicles and drive; the route only
//! goes on farther), so an episode starts where the open-loop sample of its seed does.

use image::RgbImage;

use super::ego::{add_straight, drive_route, sample_route};
use super::options::{check_command, SimOptions};
use super::road::{wrap_angle, Surface};
use super::sequence::DT;
use super::truth::{Track, Truth};
use super::vehicle::CarState;
use super::world::World;
use unidwm_core::domain::DrivingCommand;
use unidwm_core::error::{Error, Result};

/// The closed loop's default length (40 plans at 2 Hz).
pub const EPISODE_SECONDS: f64 = 20.0;
/// How long past [`EPISODE_SECONDS`] the expert and the other vehicles go on: the expert's
/// 4 s future of the last plan and the scorer's 0.9 s look-ahead.
pub const EPISODE_MARGIN_SECONDS: f64 = 5.0;
/// Road added past every route's last straight: 25 s at the fastest route speed (14 m/s)
/// beyond the shortest route after its feature, plus the camera's range.
const EXTENSION_M: f64 = 400.0;
/// Static decor within this distance of the start can be reached in the episode.
const STATIC_RADIUS: f64 = 650.0;

/// The world of one closed-loop episode.
pub struct Episode {
    seed: u64,
    truth: Truth,
}

impl Episode {
    /// The episode of `seed` (an intersection with that turn when `command` is given).
    pub fn new(seed: u64, command: Option<DrivingCommand>) -> Result<Self> {
        check_command(command)?;
        let mut route = sample_route(seed, command);
        add_straight(&mut route.path, &mut route.roads, EXTENSION_M);
        let future = ((EPISODE_SECONDS + EPISODE_MARGIN_SECONDS) / DT).round() as usize;
        let world = World::with_drive(seed, drive_route(route, future));
        Ok(Self {
            seed,
            truth: Truth::from_world(world, STATIC_RADIUS),
        })
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    fn world(&self) -> &World {
        self.truth.world()
    }

    /// The sub-step of time `t` (a multiple of the sim's 0.05 s step within the drive).
    fn step_of(&self, t: f64) -> Result<usize> {
        let drive = self.world().drive();
        let k = (t / DT).round();
        let i = drive.t0 as f64 + k;
        if (k * DT - t).abs() > 1e-6 || i < 0.0 || i >= drive.steps.len() as f64 {
            return Err(Error::invalid(format!(
                "sim: no episode state at t = {t} s (multiples of {DT} s from -{} to {} s)",
                drive.t0 as f64 * DT,
                (drive.steps.len() - 1 - drive.t0) as f64 * DT
            )));
        }
        Ok(i as usize)
    }

    /// The expert's state at time `t` (history before 0 included).
    pub fn expert(&self, t: f64) -> Result<CarState> {
        let drive = self.world().drive();
        let st = &drive.steps[self.step_of(t)?];
        let [x, y, yaw] = drive.to_reference([st.x, st.y, st.yaw]);
        Ok(CarState {
            x,
            y,
            yaw,
            v: st.v,
            steer: st.delta,
            accel: st.accel,
        })
    }

    /// Where the ego starts: the expert at t = 0.
    pub fn start(&self) -> CarState {
        self.expert(0.0)
            .expect("every drive has its last history frame")
    }

    /// Every object at time `t` (the 20 Hz sub-step nearest to it).
    pub fn tracks(&self, t: f64) -> Vec<Track> {
        self.truth.tracks(t)
    }

    pub fn surface(&self, p: [f64; 2]) -> Surface {
        self.truth.surface(p)
    }

    pub fn lanes(&self, p: [f64; 2]) -> Vec<usize> {
        self.truth.lanes(p)
    }

    pub fn in_junction(&self, p: [f64; 2]) -> bool {
        self.truth.in_junction(p)
    }

    /// The legal driving directions (headings) of the lanes containing a point.
    pub fn lane_headings(&self, p: [f64; 2]) -> Vec<f64> {
        let drive = self.world().drive();
        let [x, y] = drive.to_world(p);
        let yaw0 = drive.steps[drive.t0].yaw;
        drive
            .route
            .roads
            .lane_headings(x, y)
            .into_iter()
            .map(|h| wrap_angle(h - yaw0))
            .collect()
    }

    /// Arc length (m) along the route's lane centre of a point's projection, from the start's.
    pub fn progress(&self, p: [f64; 2]) -> f64 {
        let drive = self.world().drive();
        let [x, y] = drive.to_world(p);
        drive.route.path.project_any(x, y) - drive.steps[drive.t0].s
    }

    /// The lane-centre pose `s` metres along the route from the start's projection.
    pub fn route_pose(&self, s: f64) -> [f64; 3] {
        let drive = self.world().drive();
        let p = drive.route.path.pose(drive.steps[drive.t0].s + s);
        drive.to_reference([p.x, p.y, p.h])
    }

    /// The speed limit (m/s) `s` metres along the route: the route's speed, lower on a
    /// junction's turn.
    pub fn speed_limit(&self, s: f64) -> f64 {
        let drive = self.world().drive();
        let p = drive.route.path.pose(drive.steps[drive.t0].s + s);
        drive.route.target_speed.min(p.cap)
    }

    /// The driving command `s` metres along the route.
    pub fn command(&self, s: f64) -> DrivingCommand {
        let drive = self.world().drive();
        drive.route.command_at(drive.steps[drive.t0].s + s)
    }

    /// What the sim's expert would drive from the ego's `car` state (episode frame) at time
    /// `t`: its poses every `interval_s` for `poses` of them, in the ego frame of `car` (the
    /// plan a planner would make there). The expert's own law (pure pursuit on the lane
    /// centre, the speed curves and turns allow, IDM behind the lead at the gap the ego
    /// actually has), run from the ego's pose, speed and steering: the closed loop's teacher.
    pub fn expert_plan(
        &self,
        car: &CarState,
        t: f64,
        poses: usize,
        interval_s: f64,
    ) -> Result<Vec<[f64; 3]>> {
        let drive = self.world().drive();
        let i = self.step_of(t)?;
        let per_pose = (interval_s / DT).round() as usize;
        if per_pose == 0 || ((per_pose as f64) * DT - interval_s).abs() > 1e-9 {
            return Err(Error::invalid(format!(
                "sim: an expert plan's interval is a multiple of {DT} s, not {interval_s}"
            )));
        }
        let [x, y] = drive.to_world([car.x, car.y]);
        let yaw = car.yaw + drive.steps[drive.t0].yaw;
        let start = crate::expert::ExpertCar {
            x,
            y,
            yaw,
            v: car.v,
            delta: car.steer,
            s: drive.route.path.project_any(x, y),
        };
        let path = drive.expert_from(start, i, poses * per_pose);
        let (c, s) = (yaw.cos(), yaw.sin());
        Ok(path
            .chunks_exact(per_pose)
            .map(|chunk| {
                let [px, py, ph] = chunk[per_pose - 1];
                let (dx, dy) = (px - x, py - y);
                [c * dx + s * dy, -s * dx + c * dy, wrap_angle(ph - yaw)]
            })
            .collect())
    }

    /// The front camera's RGB image of an ego at `pose` (episode frame) at time `t`.
    pub fn render(&self, pose: [f64; 3], t: f64, opts: &SimOptions) -> Result<RgbImage> {
        let drive = self.world().drive();
        let [x, y] = drive.to_world([pose[0], pose[1]]);
        let yaw = pose[2] + drive.steps[drive.t0].yaw;
        self.world()
            .render_rgb_at([x, y, yaw], self.step_of(t)?, opts)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::World;

    /// From the expert's own state the teacher's plan is the expert's own drive; from a state
    /// a metre to the left of it, the plan steers back towards the lane centre.
    #[test]
    fn the_expert_plan_from_the_experts_state_is_its_own_future() {
        let e = Episode::new(12_000_003, None).unwrap();
        let t = 2.0;
        let car = e.expert(t).unwrap();
        let plan = e.expert_plan(&car, t, 8, 0.5).unwrap();
        for (k, p) in plan.iter().enumerate() {
            let truth = e.expert(t + 0.5 * (k + 1) as f64).unwrap();
            let (dx, dy) = (truth.x - car.x, truth.y - car.y);
            let (c, s) = (car.yaw.cos(), car.yaw.sin());
            let want = [c * dx + s * dy, -s * dx + c * dy];
            let gap = ((p[0] - want[0]).powi(2) + (p[1] - want[1]).powi(2)).sqrt();
            assert!(gap < 1e-6, "pose {k}: {p:?} vs {want:?}");
        }
        let left = CarState {
            x: car.x - car.yaw.sin(),
            y: car.y + car.yaw.cos(),
            ..car
        };
        let back = e.expert_plan(&left, t, 8, 0.5).unwrap();
        assert!(back[7][1] < -0.7, "{:?}", back[7]);
        assert!(e.expert_plan(&car, t, 8, 0.33).is_err());
    }

    #[test]
    fn an_episode_starts_as_its_seeds_sequence_and_lasts() {
        for seed in [12_000_000u64, 12_000_001, 12_000_002, 12_000_003] {
            let episode = Episode::new(seed, None).unwrap();
            let world = World::new(seed, None).unwrap();
            let motion = world.motion();
            // The same start and expert future as the open-loop sequence of the seed.
            let start = episode.start();
            assert_eq!(start.pose(), [0.0, 0.0, 0.0]);
            assert!((start.v as f32 - motion.ego[3].velocity[0]).abs() < 1e-4);
            for (k, p) in motion.future_poses.iter().enumerate() {
                let e = episode.expert(0.5 * (k + 1) as f64).unwrap();
                assert!((e.x as f32 - p[0]).abs() < 1e-2 && (e.y as f32 - p[1]).abs() < 1e-2);
            }
            // The expert drives the whole episode and its margin on the road.
            let end = EPISODE_SECONDS + EPISODE_MARGIN_SECONDS;
            let mut t = 0.0;
            while t <= end {
                let e = episode.expert(t).unwrap();
                assert!(episode.surface([e.x, e.y]).drivable(), "seed {seed} t {t}");
                t += 0.5;
            }
            assert!(episode.expert(end + 0.5).is_err());
            let last = episode.expert(end).unwrap();
            assert!(episode.progress([last.x, last.y]) > 50.0, "seed {seed}");
        }
    }

    #[test]
    fn the_camera_renders_from_any_pose_and_time() {
        let episode = Episode::new(12_000_004, None).unwrap();
        let opts = SimOptions {
            height: 16,
            width: 28,
            supersample: 1,
            command: None,
        };
        let a = episode.render([0.0, 0.0, 0.0], 0.0, &opts).unwrap();
        let b = episode.render([0.0, 0.0, 0.0], 0.0, &opts).unwrap();
        let turned = episode.render([0.0, 0.0, 1.0], 0.0, &opts).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, turned);
        assert_eq!((a.width(), a.height()), (28, 16));
        assert!(episode.render([0.0, 0.0, 0.0], 0.01, &opts).is_err());
    }

    #[test]
    fn the_route_runs_along_the_lane_and_obeys_its_own_limits() {
        let episode = Episode::new(12_000_005, None).unwrap();
        for s in [0.0, 25.0, 100.0, 250.0] {
            let p = episode.route_pose(s);
            assert!((episode.progress([p[0], p[1]]) - s).abs() < 1e-6, "{s}");
            assert!(episode.surface([p[0], p[1]]).drivable());
            // The lane centre's legal direction is the route's heading.
            let legal = episode.lane_headings([p[0], p[1]]);
            assert!(
                episode.in_junction([p[0], p[1]])
                    || legal.iter().any(|h| wrap_angle(h - p[2]).abs() < 1e-6),
                "{s}: {legal:?} vs {}",
                p[2]
            );
            assert!(episode.speed_limit(s) >= 5.0 && episode.speed_limit(s) <= 14.0);
        }
    }
}
