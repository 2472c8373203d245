//! `unidwm sim`: render one synthetic sequence into a folder.

use std::path::{Path, PathBuf};

use clap::Args;

use unidwm::{Error, Result};
use unidwm_core::domain::DrivingCommand;
use unidwm_runtime::export::npy_f32;
use unidwm_sim::{generate, Frame, SimOptions, World, HISTORY_FRAMES, LAST_FRAME};

#[derive(Args)]
pub struct SimArgs {
    /// Seed of the world, scenario and rendering.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output directory (created when missing).
    #[arg(long)]
    out: PathBuf,
    /// Image size as HEIGHTxWIDTH.
    #[arg(long, default_value = "128x224")]
    size: String,
    /// RGB anti-aliasing: supersample x supersample samples per pixel.
    #[arg(long, default_value_t = 2)]
    supersample: usize,
    /// Force an intersection scenario with this turn: left, straight or right.
    #[arg(long)]
    command: Option<String>,
    /// Frames after the history to render, 0.5 s apart: `next.png` (with its depth), then
    /// `future2.png` ... up to 8 (4 s): the truth of a rollout (`predict --horizon K`).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=8))]
    future_frames: u64,
}

fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}

fn write_frame(dir: &Path, png: &str, npy: &str, frame: &Frame) -> Result<()> {
    let path = dir.join(png);
    frame
        .to_image()
        .save(&path)
        .map_err(|e| Error::io(&path, std::io::Error::other(e.to_string())))?;
    write(
        &dir.join(npy),
        &npy_f32(&[frame.height, frame.width], &frame.depth),
    )
}

pub fn run(args: SimArgs) -> Result<()> {
    // Checked here, not by clap, so that a bad size is one line like every other error.
    let crate::Size { height, width } =
        crate::parse_size(&args.size).map_err(|e| Error::invalid(format!("--size: {e}")))?;
    let command = match args.command.as_deref() {
        None => None,
        Some(c) => {
            let c: DrivingCommand = c.parse()?;
            if c == DrivingCommand::Unknown {
                return Err(Error::invalid("--command: must be left, straight or right"));
            }
            Some(c)
        }
    };
    let opts = SimOptions {
        height,
        width,
        supersample: args.supersample,
        command,
    };
    opts.validate()
        .map_err(|e| Error::invalid(format!("{e} (--size / --supersample)")))?;
    let start = std::time::Instant::now();
    let seq = generate(args.seed, &opts)?;
    let elapsed = start.elapsed().as_secs_f64();
    let dir = &args.out;
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let mut names = Vec::new();
    for (i, frame) in seq.history.iter().enumerate() {
        let png = format!("frame{i}.png");
        write_frame(dir, &png, &format!("depth{i}.npy"), frame)?;
        names.push(png);
    }
    write_frame(dir, "next.png", "next_depth.npy", &seq.next)?;
    let mut future = vec!["next.png".to_string()];
    let world = World::new(args.seed, command)?;
    for f in HISTORY_FRAMES + 1..(HISTORY_FRAMES + args.future_frames as usize).min(LAST_FRAME + 1)
    {
        let png = format!("future{}.png", f - HISTORY_FRAMES + 1);
        let path = dir.join(&png);
        world
            .render_rgb(f, &opts)?
            .save(&path)
            .map_err(|e| Error::io(&path, std::io::Error::other(e.to_string())))?;
        future.push(png);
    }
    let cam = unidwm_sim::front_camera(height, width);
    let ego: Vec<serde_json::Value> = seq
        .ego
        .iter()
        .map(|e| serde_json::json!({"velocity": e.velocity, "acceleration": e.acceleration}))
        .collect();
    let json = serde_json::json!({
        "seed": seq.seed,
        "command": seq.command.name(),
        "ego": ego,
        "future_poses": seq.future_poses,
        "history_poses": seq.history_poses,
        "frames": names,
        "next": "next.png",
        "future": future,
        "camera": {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy},
    });
    let text = serde_json::to_string_pretty(&json)
        .map_err(|e| Error::invalid(format!("sequence.json: {e}")))?;
    write(&dir.join("sequence.json"), text.as_bytes())?;
    let last = seq.future_poses[seq.future_poses.len() - 1];
    println!(
        "seed {}: command {}, speed {:.1} m/s, pose at +4 s ({:.1}, {:.1}, {:.2} rad), \
         {height}x{width} frames in {:.0} ms -> {}",
        seq.seed,
        seq.command.name(),
        seq.ego[seq.ego.len() - 1].velocity[0],
        last[0],
        last[1],
        last[2],
        elapsed * 1e3,
        dir.display()
    );
    Ok(())
}
