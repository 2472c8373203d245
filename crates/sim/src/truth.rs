//! What a plan is scored against (the PDM score of `unidwm eval`): the drivable surface, its
//! lanes and junctions, progress along the route, every other object's box over time and the
//! privileged reference drive, all in the last history frame's ego frame (x forward, y left,
//! origin at the rear axle) with t = 0 at that frame.

use super::ego::Drive;
use super::render::ObjectKind;
use super::road::Surface;
use super::sequence::EgoState;
use super::sequence::DT;
use super::vehicle::{VEHICLE_HALF_LEN, VEHICLE_HALF_WIDTH};
use super::world::World;
use unidwm_core::domain::DrivingCommand;
use unidwm_core::error::{Error, Result};

/// Static decor farther than this from the ego at t = 0 cannot be reached in 5 s.
const STATIC_RADIUS: f64 = 150.0;

/// An object's footprint at one time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Track {
    /// Stable over time within a world.
    pub id: usize,
    /// A vehicle (driving, waiting or parked), not static decor (buildings, poles, trunks).
    pub vehicle: bool,
    pub center: [f64; 2],
    /// Half length (along `yaw`) and half width.
    pub half: [f64; 2],
    pub yaw: f64,
    /// m/s.
    pub speed: f64,
}

/// The ground truth of one seed's world.
pub struct Truth {
    world: World,
    statics: Vec<Track>,
}

impl Truth {
    pub fn new(seed: u64, command: Option<DrivingCommand>) -> Result<Self> {
        Ok(Self::from_world(World::new(seed, command)?, STATIC_RADIUS))
    }

    /// The truth of a world, with the static decor within `static_radius` metres of the ego at
    /// t = 0.
    pub(crate) fn from_world(world: World, static_radius: f64) -> Self {
        let drive = world.drive();
        // Ids after the lead (0) and the movers (1..).
        let first_static = 1 + drive.route.movers.len();
        let statics = world
            .static_boxes()
            .iter()
            .enumerate()
            .filter_map(|(j, b)| {
                let [x, y, yaw] =
                    drive.to_reference([b.center[0] as f64, b.center[1] as f64, b.yaw as f64]);
                (x.hypot(y) < static_radius).then_some(Track {
                    id: first_static + j,
                    vehicle: b.kind == ObjectKind::Vehicle,
                    center: [x, y],
                    half: [b.half[0] as f64, b.half[1] as f64],
                    yaw,
                    speed: 0.0,
                })
            })
            .collect();
        Self { world, statics }
    }

    pub(crate) fn world(&self) -> &World {
        &self.world
    }

    fn drive(&self) -> &Drive {
        self.world.drive()
    }

    /// The ego status at t = 0.
    pub fn ego(&self) -> EgoState {
        *self
            .world
            .motion()
            .ego
            .last()
            .expect("a drive has history frames")
    }

    /// Every object at time `t` seconds (rounded to the 20 Hz sub-step; any t >= 0).
    pub fn tracks(&self, t: f64) -> Vec<Track> {
        let drive = self.drive();
        let i = drive.t0 + (t.max(0.0) / DT).round() as usize;
        let half = [VEHICLE_HALF_LEN, VEHICLE_HALF_WIDTH];
        let mut out: Vec<Track> = drive
            .vehicle_states(i)
            .into_iter()
            .map(|v| {
                let [x, y, yaw] = drive.to_reference([v.x, v.y, v.h]);
                Track {
                    id: v.id,
                    vehicle: true,
                    center: [x, y],
                    half,
                    yaw,
                    speed: v.v,
                }
            })
            .collect();
        out.extend_from_slice(&self.statics);
        out
    }

    /// The privileged reference: the sim's own route-following drive from the true state (the
    /// ego's ground-truth future), as rear-axle poses at t = k * dt, k = 0..=n.
    pub fn reference(&self, dt: f64, n: usize) -> Result<Vec<[f64; 3]>> {
        let drive = self.drive();
        let every = (dt / DT).round() as usize;
        let last = drive.t0 + n * every;
        if every == 0 || ((every as f64) * DT - dt).abs() > 1e-9 || last >= drive.steps.len() {
            return Err(Error::internal(format!(
                "sim: no reference at {n} steps of {dt} s (a multiple of {DT} s up to {} s)",
                (drive.steps.len() - 1 - drive.t0) as f64 * DT
            )));
        }
        Ok((0..=n)
            .map(|k| drive.relative_pose(drive.t0 + k * every))
            .collect())
    }

    pub fn surface(&self, p: [f64; 2]) -> Surface {
        let [x, y] = self.drive().to_world(p);
        self.drive().route.roads.surface(x, y)
    }

    /// Ids of the lanes containing a point (none inside a junction's square).
    pub fn lanes(&self, p: [f64; 2]) -> Vec<usize> {
        let [x, y] = self.drive().to_world(p);
        self.drive().route.roads.lanes(x, y)
    }

    pub fn in_junction(&self, p: [f64; 2]) -> bool {
        let [x, y] = self.drive().to_world(p);
        self.drive().route.roads.in_junction(x, y)
    }

    /// Arc length (m) along the route's lane centre of a point's projection, from the ego's
    /// projection at t = 0.
    pub fn progress(&self, p: [f64; 2]) -> f64 {
        let drive = self.drive();
        let s0 = drive.steps[drive.t0].s;
        let [x, y] = drive.to_world(p);
        // The path is searched near the guess; the forward distance is close to the arc length
        // ahead and behind.
        drive.route.path.project(x, y, s0 + p[0]) - s0
    }
}
