//! A seed's sequence, with its frames or without them.

use super::ego;
use super::options::{check_command, SimOptions};
use super::sequence::{Motion, Sequence, HISTORY_FRAMES};
use super::world::World;
use unidwm_core::domain::DrivingCommand;
use unidwm_core::error::Result;

/// The full sample of a seed: 4 history frames, the next frame, ego states and poses.
pub fn generate(seed: u64, opts: &SimOptions) -> Result<Sequence> {
    opts.validate()?;
    let world = World::new(seed, opts.command)?;
    let motion = world.motion();
    let history = (0..HISTORY_FRAMES)
        .map(|f| world.render(f, opts))
        .collect::<Result<Vec<_>>>()?;
    let next = world.render(HISTORY_FRAMES, opts)?;
    Ok(Sequence {
        seed,
        command: motion.command,
        history,
        ego: motion.ego,
        history_poses: motion.history_poses,
        next,
        future_poses: motion.future_poses,
    })
}

/// The ego data of a seed without rendering (what [`generate`] returns, less the frames).
pub fn generate_motion(seed: u64) -> Motion {
    ego::drive(seed, None).motion(seed)
}

/// [`generate_motion`] with a forced intersection turn (`Unknown` is an error).
pub fn generate_motion_with(seed: u64, command: Option<DrivingCommand>) -> Result<Motion> {
    check_command(command)?;
    Ok(ego::drive(seed, command).motion(seed))
}
