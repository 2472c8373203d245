//! Planners that need no model: constant velocity and the Ego-MLP (ego status only, as in the
//! open-loop table), and two privileged ones that see the truth: the reference, and the
//! expert's own driving law run from the ego's actual state (the teacher of
//! `unidwm tune-planner`).

use std::collections::VecDeque;

use super::{Observation, Plan, Planner};
use crate::baselines::{constant_velocity, EgoMlp, HISTORY};
use unidwm_core::error::Result;
use unidwm_sim::{CarState, EgoState, Episode, SIM_CAR};

/// A plan's poses come every this many seconds.
const INTERVAL_S: f64 = 0.5;
/// The reference closes a gap to the expert's station over this many seconds.
const CATCH_UP_S: f64 = 2.0;

fn ego_row(ego: &EgoState) -> [f32; 4] {
    [
        ego.velocity[0],
        ego.velocity[1],
        ego.acceleration[0],
        ego.acceleration[1],
    ]
}

/// Straight on at the current velocity.
#[derive(Debug, Clone, Copy, Default)]
pub struct ConstantVelocityPlanner;

impl Planner for ConstantVelocityPlanner {
    fn name(&self) -> String {
        "constant-velocity".into()
    }

    fn plan(&mut self, observation: &Observation<'_>) -> Result<Plan> {
        Ok(constant_velocity(&[ego_row(&observation.ego); HISTORY]))
    }
}

/// The Ego-MLP on the last four ego statuses (the first one repeated until there are four)
/// and the command.
pub struct EgoMlpPlanner<'a> {
    mlp: &'a EgoMlp,
    history: VecDeque<[f32; 4]>,
}

impl<'a> EgoMlpPlanner<'a> {
    pub fn new(mlp: &'a EgoMlp) -> Self {
        Self {
            mlp,
            history: VecDeque::with_capacity(HISTORY),
        }
    }
}

impl Planner for EgoMlpPlanner<'_> {
    fn name(&self) -> String {
        "ego-mlp".into()
    }

    fn plan(&mut self, observation: &Observation<'_>) -> Result<Plan> {
        self.history.push_back(ego_row(&observation.ego));
        while self.history.len() > HISTORY {
            self.history.pop_front();
        }
        let mut rows = [self.history[0]; HISTORY];
        let pad = HISTORY - self.history.len();
        for (i, row) in self.history.iter().enumerate() {
            rows[pad + i] = *row;
        }
        self.mlp.predict(&rows, observation.command)
    }
}

/// The privileged reference: along the route's lane centre from the ego's true position, as
/// far as the expert drives in each 0.5 s (the sim's driver, who keeps its distance to the
/// vehicle ahead and slows for curves and turns), closing any gap to the expert's own station
/// over [`CATCH_UP_S`]. It reads the episode's truth and the observation's true pose.
pub struct ReferencePlanner<'a> {
    episode: &'a Episode,
}

impl<'a> ReferencePlanner<'a> {
    pub fn new(episode: &'a Episode) -> Self {
        Self { episode }
    }

    fn expert_station(&self, t: f64) -> Result<f64> {
        let e = self.episode.expert(t)?;
        Ok(self.episode.progress([e.x, e.y]))
    }
}

impl Planner for ReferencePlanner<'_> {
    fn name(&self) -> String {
        "reference".into()
    }

    fn plan(&mut self, observation: &Observation<'_>) -> Result<Plan> {
        let [x0, y0, h0] = observation.pose;
        let t = observation.time_s;
        let here = self.episode.progress([x0, y0]);
        let lag = self.expert_station(t)? - here;
        let (c, s) = (h0.cos(), h0.sin());
        let mut station = here;
        let mut plan = [[0f32; 3]; 8];
        for (k, pose) in plan.iter_mut().enumerate() {
            let tau = INTERVAL_S * (k + 1) as f64;
            let target = self.expert_station(t + tau)? - lag * (1.0 - tau / CATCH_UP_S).max(0.0);
            station = station.max(target);
            let [x, y, h] = self.episode.route_pose(station);
            let (dx, dy) = (x - x0, y - y0);
            *pose = [
                (c * dx + s * dy) as f32,
                (-s * dx + c * dy) as f32,
                (h - h0).sin().atan2((h - h0).cos()) as f32,
            ];
        }
        Ok(plan)
    }
}

/// Privileged: the sim's expert driver run from the ego's actual state
/// ([`Episode::expert_plan`]): pure pursuit back onto the lane centre, the speed the road ahead
/// allows, IDM behind the lead at the gap the ego actually has. Unlike the reference it does not
/// follow the expert's schedule, so its plan depends only on the state the ego is in, which is
/// what a planner can learn from; it is the teacher of `unidwm tune-planner`.
pub struct ExpertPlanner<'a> {
    episode: &'a Episode,
}

impl<'a> ExpertPlanner<'a> {
    pub fn new(episode: &'a Episode) -> Self {
        Self { episode }
    }
}

impl Planner for ExpertPlanner<'_> {
    fn name(&self) -> String {
        "expert".into()
    }

    fn plan(&mut self, observation: &Observation<'_>) -> Result<Plan> {
        let [x, y, yaw] = observation.pose;
        let v = f64::from(observation.ego.velocity[0]);
        // The loop's lateral acceleration is v^2 tan(steer) / wheelbase; standing, no steer.
        let lateral = f64::from(observation.ego.acceleration[1]);
        let steer = if v > 0.1 {
            (lateral * SIM_CAR.wheelbase / (v * v)).atan()
        } else {
            0.0
        };
        let car = CarState {
            x,
            y,
            yaw,
            v,
            steer,
            accel: f64::from(observation.ego.acceleration[0]),
        };
        let poses = self
            .episode
            .expert_plan(&car, observation.time_s, 8, INTERVAL_S)?;
        let mut plan = [[0f32; 3]; 8];
        for (out, p) in plan.iter_mut().zip(&poses) {
            *out = [p[0] as f32, p[1] as f32, p[2] as f32];
        }
        Ok(plan)
    }
}
