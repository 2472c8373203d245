//! World-model commands: `info`, `init`, `plan`, `reconstruct`, `predict` and `bench-world`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor};
use clap::{Args, Subcommand};
use image::RgbImage;

use unidwm::embedded::{load_model, EMBEDDED_PRESET};
use unidwm_core::camera::CameraConfig;
use unidwm_core::domain::{DrivingCommand, EgoInput};
use unidwm_core::rng::Rng;
use unidwm_kernels::precision::Compute;
use unidwm_kernels::selection::KernelChoice;
use unidwm_models::world_model::{
    model_static_arch, parameter_counts, preset_static_encoder, Component, StaticEncoderArch,
    WorldModel, WorldModelConfig,
};
use unidwm_runtime::export::{reconstruction_npz, reconstruction_ply};
use unidwm_runtime::info::kernel_report;
use unidwm_runtime::pipeline::Pipeline;
use unidwm_runtime::request::{
    validate, History, PlanRequest, PredictRequest, RawEgo, RawFrame, RawNumber, RawOptions,
    RawRequest, ReconstructRequest, RequestError, Sampling, TaskInput, DEFAULT_MAX_ANSWER_PIXELS,
};

use super::timing::timed;
use unidwm::{Error, Result};

#[derive(Args)]
pub struct RequestArgs {
    /// A model directory (from `unidwm init` or training); the embedded default model (the
    /// trained `sim` preset in `weights/default`) when absent.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Driving command: left, straight, right or unknown.
    #[arg(long, default_value = "unknown")]
    command: String,
    /// A JSON file of ego status: one object for every frame or an array with one per frame, each
    /// `{"velocity": [vx, vy], "acceleration": [ax, ay], "command": "left"}` (all optional).
    #[arg(long)]
    ego: Option<PathBuf>,
    /// Seed of the diffusion noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Euler steps of the command's DiT, as the server's `steps`: the trajectory DiT's for
    /// `plan`, the frame DiT's for `predict` (default: the model's).
    #[arg(long, visible_aliases = ["frame-steps", "trajectory-steps"])]
    steps: Option<u64>,
    /// History frames (PNG or JPEG), oldest first.
    #[arg(required = true)]
    images: Vec<PathBuf>,
}

#[derive(Subcommand)]
pub enum WorldCommand {
    /// Print the parameter count of each component, the precision and how the kernel was
    /// chosen (the CPU, each candidate's measured speed, the self-check) as JSON.
    Info {
        /// A preset: tiny, unidwm-dinov3-b, unidwm-dcae.
        #[arg(long, conflicts_with = "model")]
        preset: Option<String>,
        /// A model directory; the embedded default model when neither this nor --preset is
        /// given.
        #[arg(long)]
        model: Option<PathBuf>,
    },
    /// Write a model directory with seeded random weights (marked untrained).
    Init {
        #[arg(long)]
        preset: String,
        #[arg(long)]
        out: PathBuf,
        /// A Hugging Face static encoder folder to reference instead of writing a random one.
        #[arg(long)]
        static_encoder: Option<PathBuf>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Plan a trajectory; prints `{"trajectory": {"poses": [[x, y, heading], ...],
    /// "interval_s": 0.5}}`.
    Plan(RequestArgs),
    /// Reconstruct depth, points and confidences of every frame into `.npz` or `.ply`.
    Reconstruct {
        #[command(flatten)]
        request: RequestArgs,
        /// Output file: `.npz` (depth, depth_conf, points, points_conf, ego_poses) or `.ply`.
        #[arg(long)]
        out: PathBuf,
    },
    /// Predict future frames; writes `frame_K.png` and `depth_K.png` into `--out`.
    Predict {
        #[command(flatten)]
        request: RequestArgs,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Future frames to roll out, 0.5 s apart (`--frames` is the old name).
        #[arg(long, visible_alias = "frames", default_value_t = 1)]
        horizon: usize,
        /// `reprojected`: the newest frame carried to each predicted frame's pose through its
        /// predicted depth, the decoded frame where the camera did not see; `decoded`: the RGB
        /// decoder's frame alone.
        #[arg(long, default_value = "reprojected")]
        render: String,
    },
    /// Copy a model directory with its weights in f16 (half the size; loads as f32), as the
    /// shipped default in `weights/default` is stored.
    Pack {
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Time each stage of the world model on random inputs; prints JSON.
    BenchWorld {
        #[arg(long, default_value = "tiny")]
        preset: String,
        /// History frames at the preset's input size.
        #[arg(long, default_value_t = 4)]
        frames: usize,
        /// Timed iterations per stage, after one warm-up.
        #[arg(long, default_value_t = 3)]
        iters: usize,
        /// Frame DiT steps of the timed `predict` (default: the model's).
        #[arg(long)]
        frame_steps: Option<usize>,
        /// Working size HEIGHTxWIDTH instead of the preset's: what a model that runs at the
        /// camera's resolution would cost.
        #[arg(long, value_parser = crate::parse_size)]
        size: Option<crate::Size>,
    },
}

impl WorldCommand {
    /// The model directory the command loads, if it names one.
    pub fn model_dir(&self) -> Option<&Path> {
        match self {
            WorldCommand::Info { model, .. } => model.as_deref(),
            WorldCommand::Pack { model, .. } => Some(model),
            WorldCommand::Plan(r)
            | WorldCommand::Reconstruct { request: r, .. }
            | WorldCommand::Predict { request: r, .. } => r.model.as_deref(),
            WorldCommand::Init { .. } | WorldCommand::BenchWorld { .. } => None,
        }
    }

    /// The preset the command builds, if it names one.
    pub fn preset(&self) -> Option<&str> {
        match self {
            WorldCommand::Info { preset, .. } => preset.as_deref(),
            WorldCommand::Init { preset, .. } | WorldCommand::BenchWorld { preset, .. } => {
                Some(preset)
            }
            _ => None,
        }
    }
}

/// Runs one `unidwm world` command, its models built to run on the chosen kernel.
pub fn run(cmd: WorldCommand, kernels: &KernelChoice) -> Result<()> {
    let compute = kernels.compute;
    match cmd {
        WorldCommand::Info { preset, model } => info(preset.as_deref(), model.as_deref(), kernels),
        WorldCommand::Init {
            preset,
            out,
            static_encoder,
            seed,
        } => init(&preset, &out, static_encoder.as_deref(), seed, compute),
        WorldCommand::Pack { model, out } => {
            unidwm_models::weights::pack_model_dir(
                &model,
                &out,
                unidwm_models::weights::SHIPPED_DTYPE,
            )?;
            // The packed model must load as it will be served.
            WorldModel::load(&out, &Device::Cpu, compute)?;
            eprintln!("packed {} into {} (f16)", model.display(), out.display());
            Ok(())
        }
        WorldCommand::Plan(req) => {
            let (pipeline, request) = prepare::<PlanRequest>(&req, RawOptions::default(), compute)?;
            let plan = pipeline.plan(&request)?;
            println!("{}", to_json(&plan)?);
            note_embedded(&req);
            Ok(())
        }
        WorldCommand::Reconstruct { request, out } => {
            reconstruct(&request, &out, compute)?;
            note_embedded(&request);
            Ok(())
        }
        WorldCommand::Predict {
            request,
            out,
            horizon,
            render,
        } => {
            predict(&request, &out, (horizon, render), compute)?;
            note_embedded(&request);
            Ok(())
        }
        WorldCommand::BenchWorld {
            preset,
            frames,
            iters,
            frame_steps,
            size,
        } => bench(&preset, frames, iters, frame_steps, size, compute),
    }
}

fn to_json<T: serde::Serialize>(v: &T) -> Result<String> {
    serde_json::to_string(v).map_err(|e| Error::invalid(format!("JSON output: {e}")))
}

/// The camera a preset's model sees: the synthetic world's for the small presets, which train
/// on it; none for the paper's, whose users describe their cameras per request.
fn preset_camera(preset: &str) -> Option<CameraConfig> {
    matches!(preset, "tiny" | "sim").then_some(unidwm_sim::FRONT_CAMERA)
}

pub fn preset_config(preset: &str) -> Result<(WorldModelConfig, StaticEncoderArch)> {
    let arch = preset_static_encoder(preset)?;
    let cfg = WorldModelConfig::preset(preset, &arch, "static_encoder", preset_camera(preset))?;
    Ok((cfg, arch))
}

fn info(preset: Option<&str>, model: Option<&Path>, kernels: &KernelChoice) -> Result<()> {
    let (cfg, arch) = match (preset, model) {
        (_, Some(dir)) => model_static_arch(dir)?,
        (Some(p), None) => preset_config(p)?,
        (None, None) => model_static_arch(&unidwm::embedded::embedded_model_dir()?)?,
    };
    let counts = parameter_counts(&cfg, &arch)?;
    // Components in the documented order (a JSON map would sort them).
    let components: Vec<String> = Component::ALL
        .iter()
        .map(|c| {
            let name = c.name();
            format!("\"{name}\":{}", counts.get(name).copied().unwrap_or(0))
        })
        .collect();
    println!(
        "{{\"preset\":{},\"input\":{},\"working_size\":{},\"max_answer_pixels\":{},\"components\":{{{}}},\"precision\":\"{}\",\"kernel\":\"{}\",\"kernels\":{}}}",
        to_json(&cfg.preset)?,
        to_json(&cfg.input)?,
        to_json(&[cfg.input.height, cfg.input.width])?,
        DEFAULT_MAX_ANSWER_PIXELS,
        components.join(","),
        kernels.compute.precision_name(),
        kernels.compute.kernel_name(),
        kernel_report(kernels)
    );
    Ok(())
}

fn init(
    preset: &str,
    out: &Path,
    static_dir: Option<&Path>,
    seed: u64,
    compute: Compute,
) -> Result<()> {
    let device = Device::Cpu;
    let arch = match static_dir {
        Some(dir) => StaticEncoderArch::read(dir)?,
        None => preset_static_encoder(preset)?,
    };
    let enc_path = match static_dir {
        Some(dir) => std::fs::canonicalize(dir)
            .map_err(|e| Error::io(dir, e))?
            .to_string_lossy()
            .into_owned(),
        None => "static_encoder".to_string(),
    };
    let mut cfg = WorldModelConfig::preset(preset, &arch, &enc_path, preset_camera(preset))?;
    cfg.seed = Some(seed);
    if out.join("config.json").exists() {
        return Err(Error::config(
            out,
            "already holds a model (config.json exists)",
        ));
    }
    let created = WorldModel::random(cfg, &arch, static_dir, seed, &device, compute)?;
    WorldModel::save_created(&created, &arch, out)?;
    println!(
        "{}",
        serde_json::json!({"model": out.display().to_string(), "preset": preset, "seed": seed, "trained": false})
    );
    Ok(())
}

/// After a successful request on the embedded model, says that its weights are untrained
/// (after the output, so that a failure stays one line).
fn note_embedded(args: &RequestArgs) {
    if args.model.is_none() && !unidwm::embedded::embedded_is_trained() {
        eprintln!(
            "note: no --model given; used the embedded `{EMBEDDED_PRESET}` model, which is untrained (random weights)"
        );
    }
}

/// The model and the request, through the same contract as the server's: the CLI refuses what
/// the server refuses, with the same message.
fn prepare<T: TaskInput>(
    args: &RequestArgs,
    mut options: RawOptions,
    compute: Compute,
) -> Result<(Pipeline, T)> {
    let frames = args
        .images
        .iter()
        .map(|p| {
            let bytes = std::fs::read(p).map_err(|e| Error::io(p, e))?;
            Ok(RawFrame::Encoded {
                name: p.display().to_string(),
                bytes,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let ego = match &args.ego {
        Some(path) => RawEgo::Json(std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?),
        None => RawEgo::Absent,
    };
    if T::KIND.options().contains(&"seed") {
        options.seed = Some(RawNumber::Unsigned(args.seed));
    }
    if let Some(steps) = args.steps {
        options.steps = Some(RawNumber::Unsigned(steps));
    }
    let raw = RawRequest {
        frames,
        ego,
        command: Some(args.command.clone()),
        options,
    };
    let pipeline = Pipeline::new(load_model(args.model.as_deref(), &Device::Cpu, compute)?);
    let request = validate::<T>(raw, &pipeline.limits()).map_err(|e| refusal(e, args))?;
    Ok((pipeline, request))
}

/// The contract's refusal with the flag it comes from named first; frame problems keep the
/// server's message as it is.
fn refusal(e: RequestError, args: &RequestArgs) -> Error {
    let flag = match e.field.as_str() {
        "command" => "--command".to_string(),
        "ego" => match &args.ego {
            Some(path) => format!("--ego {}", path.display()),
            None => "--ego".to_string(),
        },
        "steps" => "--steps".to_string(),
        "horizon" => "--horizon".to_string(),
        "render" => "--render".to_string(),
        _ => return e.into(),
    };
    Error::invalid(format!("{flag}: {}", e.message))
}

fn reconstruct(args: &RequestArgs, out: &Path, compute: Compute) -> Result<()> {
    let ext = out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    if !matches!(ext.as_deref(), Some("npz") | Some("ply")) {
        return Err(Error::invalid(format!(
            "--out {}: the extension must be .npz or .ply",
            out.display()
        )));
    }
    let (pipeline, request) = prepare::<ReconstructRequest>(args, RawOptions::default(), compute)?;
    let rec = pipeline.reconstruct(&request)?;
    let n = rec.frames.len();
    let (h, w) = (rec.frames[0].height, rec.frames[0].width);
    let bytes = if ext.as_deref() == Some("npz") {
        reconstruction_npz(&rec)?
    } else {
        reconstruction_ply(&rec, request.history.frames(), None)?
    };
    std::fs::write(out, bytes).map_err(|e| Error::io(out, e))?;
    println!(
        "{}",
        serde_json::json!({
            "out": out.display().to_string(),
            "frames": n,
            "height": h,
            "width": w,
            "ego_poses": rec.ego_poses,
        })
    );
    Ok(())
}

fn save_png(img: &RgbImage, path: &Path) -> Result<()> {
    img.save(path)
        .map_err(|e| Error::io(path, std::io::Error::other(e.to_string())))
}

/// Depth as an 8-bit grey image, near bright, scaled to the frame's range.
fn depth_image(depth: &[f32], h: usize, w: usize) -> RgbImage {
    let (lo, hi) = depth
        .iter()
        .filter(|v| v.is_finite())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| {
            (a.min(*v), b.max(*v))
        });
    let span = (hi - lo).max(f32::EPSILON);
    let data: Vec<u8> = depth
        .iter()
        .flat_map(|d| {
            let g = if d.is_finite() {
                (255.0 * (1.0 - (d - lo) / span)).round() as u8
            } else {
                0
            };
            [g, g, g]
        })
        .collect();
    RgbImage::from_raw(w as u32, h as u32, data).expect("depth image buffer matches its size")
}

/// `unidwm predict`: `(horizon, render)` are its options.
fn predict(
    args: &RequestArgs,
    out: &Path,
    (future, render): (usize, String),
    compute: Compute,
) -> Result<()> {
    let options = RawOptions {
        horizon: Some(RawNumber::Unsigned(future as u64)),
        render: Some(render),
        ..RawOptions::default()
    };
    let (pipeline, request) = prepare::<PredictRequest>(args, options, compute)?;
    let pred = pipeline.predict(&request)?;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let mut files = Vec::new();
    for (k, f) in pred.frames.iter().enumerate() {
        let img = f
            .image
            .to_image()
            .ok_or_else(|| Error::internal("predicted image has an inconsistent size"))?;
        let frame_path = out.join(format!("frame_{k}.png"));
        save_png(&img, &frame_path)?;
        let g = &f.geometry;
        let depth_path = out.join(format!("depth_{k}.png"));
        save_png(&depth_image(&g.depth, g.height, g.width), &depth_path)?;
        files.push(serde_json::json!({
            "image": frame_path.display().to_string(),
            "depth": depth_path.display().to_string(),
            "ego_pose": f.ego_pose,
        }));
    }
    println!(
        "{}",
        serde_json::json!({"frames": files, "trajectory": pred.trajectory})
    );
    Ok(())
}

/// Median seconds of `iters` runs after one warm-up, and of more for a stage that fast: at
/// least a second of runs in all (at most 50), so that a burst of other work on the host does
/// not decide the median of a 0.1 s stage.
fn time<T>(iters: usize, mut f: impl FnMut() -> Result<T>) -> Result<f64> {
    let first = timed(iters, &mut f)?.median_s;
    let wanted = ((1.0 / first.max(1e-6)).ceil() as usize).min(50);
    if wanted <= iters {
        return Ok(first);
    }
    Ok(timed(wanted, f)?.median_s)
}

fn bench(
    preset: &str,
    frames: usize,
    iters: usize,
    frame_steps: Option<usize>,
    size: Option<crate::Size>,
    compute: Compute,
) -> Result<()> {
    let (mut cfg, arch) = preset_config(preset)?;
    cfg.seed = Some(0);
    if let Some(crate::Size { height, width }) = size {
        (cfg.input.height, cfg.input.width) = (height, width);
        cfg.validate()
            .map_err(|e| Error::invalid(format!("--size {height}x{width}: {e}")))?;
    }
    let start = Instant::now();
    let model = WorldModel::random(cfg, &arch, None, 0, &Device::Cpu, compute)?.model;
    let init_s = start.elapsed().as_secs_f64();
    let pipeline = Pipeline::new(model);
    let cfg = pipeline.config().clone();
    let history = noise_history(&pipeline, frames)?;
    let mut stages = serde_json::Map::new();
    let mut put = |name: &str, s: f64| {
        stages.insert(name.to_string(), serde_json::json!((s * 1e4).round() / 1e4));
    };
    time_components(&pipeline, &history, iters, &mut put)?;
    time_tasks(&pipeline, &history, frame_steps, iters, &mut put)?;
    let counts = parameter_counts(&cfg, &arch)?;
    println!(
        "{}",
        serde_json::json!({
            "preset": preset,
            "frames": frames,
            "input": [cfg.input.height, cfg.input.width],
            "frame_steps": frame_steps.unwrap_or(cfg.sampling.frame_steps),
            "trajectory_steps": cfg.sampling.trajectory_steps,
            "threads": rayon::current_num_threads(),
            "precision": compute.precision_name(),
            "kernel": compute.kernel_name(),
            "unquantized_kernel": compute.unquantized().kernel_name(),
            "random_init_s": (init_s * 100.0).round() / 100.0,
            "median_s": stages,
            "parameters": counts,
        })
    );
    Ok(())
}

/// `frames` frames of seeded noise at the model's input size, as a checked history.
fn noise_history(pipeline: &Pipeline, frames: usize) -> Result<History> {
    let cfg = pipeline.config();
    let (h, w) = (cfg.input.height, cfg.input.width);
    let images: Vec<RgbImage> = (0..frames)
        .map(|i| {
            let data = Rng::new(i as u64)
                .normals(h * w * 3)
                .into_iter()
                .map(|v| (128.0 + 40.0 * v).clamp(0.0, 255.0) as u8)
                .collect();
            RgbImage::from_raw(w as u32, h as u32, data).expect("image buffer matches its size")
        })
        .collect();
    Ok(History::from_images(
        &images,
        EgoInput::default(),
        DrivingCommand::Straight,
        &pipeline.limits(),
    )?)
}

/// Median times of each network on `history`: the encoders, the decoders and one step of each
/// DiT.
fn time_components(
    pipeline: &Pipeline,
    history: &History,
    iters: usize,
    put: &mut impl FnMut(&str, f64),
) -> Result<()> {
    let cfg = pipeline.config();
    let frames = history.frames().len();
    let tokens = pipeline.static_tokens(history.frames())?;
    let (ego, command) = pipeline.ego_tensors(history)?;
    let z = pipeline.dynamic(&tokens, &ego)?;
    let last = z.narrow(1, frames - 1, 1)?;
    let model = pipeline.model();
    let ctx = model.frame_dit.context(&z, &command)?;
    let tctx = model
        .trajectory_dit
        .context(&z.get(0)?.narrow(0, frames - 1, 1)?, &ego)?;
    let pose = Tensor::zeros(
        (1, cfg.trajectory_dit.poses, 3),
        candle_core::DType::F32,
        &Device::Cpu,
    )?;
    let origins = vec![unidwm_core::domain::ORIGIN; frames];
    put(
        "static_encoder",
        time(iters, || pipeline.static_tokens(history.frames()))?,
    );
    put(
        "dynamic_encoder",
        time(iters, || pipeline.dynamic(&tokens, &ego))?,
    );
    put(
        "geometry_decoder",
        time(iters, || pipeline.geometry(&z, &origins))?,
    );
    put(
        "rgb_decoder_per_frame",
        time(iters, || pipeline.rgb(&last))?,
    );
    put("ego_decoder", time(iters, || pipeline.ego_poses(&z))?);
    put(
        "frame_dit_context",
        time(iters, || model.frame_dit.context(&z, &command))?,
    );
    put(
        "frame_dit_step",
        time(iters, || {
            model.frame_dit.velocity(&last, &[0.5], &command, &ctx)
        })?,
    );
    put(
        "trajectory_dit_step",
        time(iters, || {
            model
                .trajectory_dit
                .velocity(&pose, &[0.5], &command, &tctx)
        })?,
    );
    Ok(())
}

/// Median times of the three tasks, whole, on `history`.
fn time_tasks(
    pipeline: &Pipeline,
    history: &History,
    frame_steps: Option<usize>,
    iters: usize,
    put: &mut impl FnMut(&str, f64),
) -> Result<()> {
    let plan_request = PlanRequest {
        history: history.clone(),
        sampling: Sampling::default(),
    };
    let reconstruct_request = ReconstructRequest {
        history: history.clone(),
    };
    let predict_request = PredictRequest::new(history.clone(), 1, Sampling::new(frame_steps, 0)?)?;
    put("plan", time(iters, || pipeline.plan(&plan_request))?);
    put(
        "reconstruct",
        time(iters, || pipeline.reconstruct(&reconstruct_request))?,
    );
    put(
        "predict_1_frame",
        time(iters, || pipeline.predict(&predict_request))?,
    );
    Ok(())
}
