//! The `unidwm` command line.

mod cli;

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::ExitCode;

use candle_core::{Device, Tensor};
use clap::{Parser, Subcommand};

use cli::timing::timed;
use unidwm::{Error, Result};
use unidwm_kernels::precision::{Compute, Precision};
use unidwm_models::image_input::read_image;
use unidwm_models::static_encoder::StaticEncoder;

/// Freed blocks above glibc's mmap ceiling (DC-AE's full-resolution activations) are kept for
/// the next tensor of their size rather than unmapped and faulted in again.
#[global_allocator]
static ALLOCATOR: unidwm_core::large_blocks::KeepLargeBlocks =
    unidwm_core::large_blocks::KeepLargeBlocks;

#[derive(Parser)]
#[command(name = "unidwm", version, about = "UniDWM driving world model")]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// GEMM precision: f32, bf16 (f32 accumulation, on AMX or AVX512-BF16), int8 (linear
    /// layers dynamically quantised: int8 weights per channel, 7-bit activations per row, on
    /// AMX-INT8, AVX512-VNNI, AVX-VNNI or AVX2; the rest f32), int8+bf16 (the rest bf16) or auto (the
    /// fastest of these measured on this CPU, never one slower than f32). Default: f32 for
    /// encode, train and sim, auto otherwise.
    #[arg(long, global = true, env = "UNIDWM_PRECISION", value_parser = parse_precision)]
    precision: Option<Precision>,
    /// Where `auto` keeps the kernel timings it measured on this machine, so that later
    /// processes make the same choice without timing again: a file, or `off`. Default:
    /// `kernels.json` in the cache directory (`$UNIDWM_CACHE_DIR`, else
    /// `$XDG_CACHE_HOME/unidwm`, else `~/.cache/unidwm`).
    #[arg(long, global = true, env = "UNIDWM_KERNEL_CACHE")]
    kernel_cache: Option<String>,
}

fn parse_precision(s: &str) -> std::result::Result<Precision, String> {
    s.parse()
}

/// `HxW`, for example `224x384`.
#[derive(Clone, Copy, Debug)]
struct Size {
    height: usize,
    width: usize,
}

fn parse_size(s: &str) -> std::result::Result<Size, String> {
    let (h, w) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("`{s}` is not HEIGHTxWIDTH, for example 224x384"))?;
    let parse = |v: &str| {
        v.trim()
            .parse::<usize>()
            .ok()
            .filter(|n| *n > 0)
            .ok_or_else(|| format!("`{s}` is not HEIGHTxWIDTH with positive integers"))
    };
    Ok(Size {
        height: parse(h)?,
        width: parse(w)?,
    })
}

#[derive(Subcommand)]
enum Command {
    #[command(flatten)]
    World(cli::world::WorldCommand),
    /// Train a model on the synthetic world (stages 0-2, resumable).
    Train(cli::train::TrainArgs),
    /// Render one synthetic driving sequence (frames, depth, ego data) into a folder.
    Sim(cli::sim::SimArgs),
    /// Evaluate a model and the planning baselines on held-out synthetic sequences; prints JSON.
    Eval(cli::eval::EvalArgs),
    /// Evaluate a static autoencoder alone (its reconstruction of held-out sim frames, as
    /// `eval` scores `reconstruction`); prints JSON.
    EvalAutoencoder(cli::eval::EvalAutoencoderArgs),
    /// Drive one closed-loop episode of the sim with a planner (the model by default) and
    /// write DIR/episode.json: every pose, plan and score (docs/closed_loop.md).
    Drive(cli::drive::DriveArgs),
    /// Tune the model's planner on the states its own closed-loop driving reaches, labelled by
    /// the sim's expert run from each of them (DAgger, on training seeds; docs/closed_loop.md).
    TunePlanner(cli::tune_planner::TunePlannerArgs),
    /// Serve the model over HTTP (task API, Open Inference Protocol) and gRPC.
    Serve(unidwm::server::config::ServeArgs),
    /// Encode images with a static encoder from a Hugging Face folder.
    Encode {
        /// An unmodified Hugging Face model folder (config.json + safetensors).
        #[arg(long)]
        encoder: PathBuf,
        /// Input size as HEIGHTxWIDTH.
        #[arg(long, default_value = "224x384", value_parser = parse_size)]
        size: Size,
        /// Output safetensors file.
        #[arg(long)]
        out: PathBuf,
        /// Images to encode (PNG or JPEG), in order.
        #[arg(required = true)]
        images: Vec<PathBuf>,
        /// Images per forward pass.
        #[arg(long, default_value_t = 4)]
        batch_size: usize,
        /// Also decode the latents back to images (`reconstruction`, DC-AE only).
        #[arg(long)]
        decode: bool,
    },
    /// Time a static encoder's forward pass (and a DC-AE's decoder on the resulting latent);
    /// prints JSON with the median seconds.
    Bench {
        /// An unmodified Hugging Face model folder.
        #[arg(long)]
        encoder: PathBuf,
        /// A safetensors file holding `pixel_values` [N, 3, H, W]; random when absent.
        #[arg(long)]
        input: Option<PathBuf>,
        /// Random input batch size (without --input); with `--precision auto`, the batch whose
        /// GEMM shapes are timed.
        #[arg(long, default_value_t = 4)]
        batch: usize,
        /// Random input size (without --input).
        #[arg(long, default_value = "224x384", value_parser = parse_size)]
        size: Size,
        /// Timed iterations, after one warm-up.
        #[arg(long, default_value_t = 5)]
        iters: usize,
    },
}

fn bench(
    encoder_dir: &std::path::Path,
    input: Option<&std::path::Path>,
    batch: usize,
    size: Size,
    iters: usize,
    compute: Compute,
) -> Result<()> {
    let device = Device::Cpu;
    let encoder = StaticEncoder::load(encoder_dir, &device, compute)?;
    let pixels = match input {
        Some(path) => {
            let mut tensors = candle_core::safetensors::load(path, &device)
                .map_err(|e| Error::config(path, format!("not a safetensors file ({e})")))?;
            tensors
                .remove("pixel_values")
                .ok_or_else(|| Error::config(path, "no `pixel_values` tensor"))?
        }
        None => Tensor::randn(0f32, 1.0, (batch, 3, size.height, size.width), &device)?,
    };
    let encoded = timed(iters, || -> Result<Tensor> {
        Ok(encoder.encode_pixels(&pixels)?.features)
    })?;
    let features = encoded.output;
    let mut report = serde_json::json!({
        "median_s": encoded.median_s,
        "times_s": encoded.times_s,
        "input_shape": pixels.dims(),
        "threads": rayon::current_num_threads(),
        "precision": compute.precision_name(),
        "kernel": compute.kernel_name(),
        "unquantized_kernel": compute.unquantized().kernel_name(),
    });
    if encoder.can_decode() {
        let decoded = timed(iters, || encoder.decode(&features))?;
        report["decode_median_s"] = decoded.median_s.into();
        report["decode_times_s"] = decoded.times_s.into();
        report["latent_shape"] = features.dims().into();
    }
    println!("{report}");
    Ok(())
}

fn encode(
    encoder_dir: &std::path::Path,
    size: Size,
    out: &std::path::Path,
    images: &[PathBuf],
    batch_size: usize,
    decode: bool,
    compute: Compute,
) -> Result<()> {
    let device = Device::Cpu;
    let encoder = StaticEncoder::load(encoder_dir, &device, compute)?;
    if decode && !encoder.can_decode() {
        return Err(Error::invalid(format!(
            "--decode: {} is not a DC-AE (AutoencoderDC) folder; only DC-AE has a decoder",
            encoder_dir.display()
        )));
    }
    encoder
        .check_input_size(size.height, size.width)
        .map_err(|e| Error::invalid(format!("--size: {e}")))?;
    let decoded = images
        .iter()
        .map(|p| read_image(p))
        .collect::<Result<Vec<_>>>()?;
    let mut features = Vec::new();
    let mut reconstructions = Vec::new();
    for chunk in decoded.chunks(batch_size.max(1)) {
        let encoded = encoder.encode_images(chunk, size.height, size.width, &device)?;
        if decode {
            reconstructions.push(encoder.decode(&encoded.features)?);
        }
        features.push(encoded.features);
    }
    let features = Tensor::cat(&features, 0)?;
    let mut tensors = HashMap::from([(encoder.output_name().to_string(), features)]);
    if decode {
        tensors.insert(
            "reconstruction".to_string(),
            Tensor::cat(&reconstructions, 0)?,
        );
    }
    candle_core::safetensors::save(&tensors, out)
        .map_err(|e| Error::io(out, std::io::Error::other(e.to_string())))?;
    tracing::info!(out = %out.display(), images = images.len(), "wrote features");
    Ok(())
}

fn run(cli: Cli) -> Result<()> {
    // encode is the parity tool and training keeps f32 master weights: both default to f32.
    let default = match cli.command {
        Command::Encode { .. } | Command::Train(_) | Command::TunePlanner(_) | Command::Sim(_) => {
            Precision::F32
        }
        _ => Precision::Auto,
    };
    let precision = cli.precision.unwrap_or(default);
    let shapes = match (&cli.command, precision) {
        (_, Precision::F32 | Precision::Bf16 | Precision::Int8 | Precision::Int8Bf16) => Vec::new(),
        (Command::Serve(args), _) => cli::kernels::shapes_of(args.model.as_deref(), None),
        (Command::World(c), _) => cli::kernels::shapes_of(c.model_dir(), c.preset()),
        (Command::Eval(args), _) => cli::kernels::shapes_of(args.model_dir(), None),
        (Command::Drive(args), _) => cli::kernels::shapes_of(args.model_dir(), None),
        // The encoder's own linear layers at the benchmarked batch and size (the embedded
        // default's small GEMMs made int8's gain there a near tie with its margin).
        (
            Command::Bench {
                encoder,
                batch,
                size,
                ..
            },
            _,
        ) => unidwm::static_encoder::gemm_shapes(encoder, *batch, (size.height, size.width))
            .unwrap_or_else(|| cli::kernels::shapes_of(None, None)),
        _ => cli::kernels::shapes_of(None, None),
    };
    let cache = cli::kernel_cache::KernelCache::from_flag(cli.kernel_cache.as_deref());
    let kernels = cli::kernels::choose_logged(precision, &shapes, &cache)?;
    let compute = kernels.compute;
    match cli.command {
        Command::World(c) => cli::world::run(c, &kernels),
        Command::Serve(args) => unidwm::server::serve(args, kernels),
        Command::Eval(args) => cli::eval::run(args, compute),
        Command::EvalAutoencoder(args) => cli::eval::run_autoencoder(args, compute),
        Command::Drive(args) => cli::drive::run(args, compute),
        Command::Sim(args) => cli::sim::run(args),
        Command::Train(args) => cli::train::run(args),
        Command::TunePlanner(args) => cli::tune_planner::run(args),
        Command::Encode {
            encoder,
            size,
            out,
            images,
            batch_size,
            decode,
        } => encode(&encoder, size, &out, &images, batch_size, decode, compute),
        Command::Bench {
            encoder,
            input,
            batch,
            size,
            iters,
        } => bench(&encoder, input.as_deref(), batch, size, iters, compute),
    }
}

fn main() -> ExitCode {
    unidwm_core::memory::keep_freed_memory();
    let cli = Cli::parse();
    if matches!(cli.command, Command::Serve(_)) {
        // A long-running server holds every arena's peak: one arena per core, and arena tops
        // given back past 8 MiB, bound its resident memory (docs/reliability.md, "Memory").
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        unidwm_core::memory::bound_resident_memory(cores);
    }
    // `serve` installs its own logger (text or JSON, by its flag).
    if !matches!(cli.command, Command::Serve(_)) {
        tracing_subscriber::fmt()
            .with_env_filter(
                tracing_subscriber::EnvFilter::try_from_default_env()
                    .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
            )
            .with_writer(std::io::stderr)
            .init();
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
