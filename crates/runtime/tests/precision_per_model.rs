//! The precision is a property of a model, not of the process: models built at two precisions
//! live side by side, each runs at its own, and building one changes nothing for the other.

use candle_core::Device;
use image::RgbImage;

use unidwm_core::domain::{DrivingCommand, EgoInput};
use unidwm_kernels::precision::{Compute, Precision};
use unidwm_models::world_model::{preset_static_encoder, WorldModel, WorldModelConfig};
use unidwm_runtime::pipeline::Pipeline;
use unidwm_runtime::request::{History, PlanRequest, Sampling};

fn tiny(compute: Compute) -> Pipeline {
    let arch = preset_static_encoder("tiny").unwrap();
    let cfg = WorldModelConfig::preset("tiny", &arch, "static_encoder", None).unwrap();
    let model = WorldModel::random(cfg, &arch, None, 7, &Device::Cpu, compute).unwrap();
    Pipeline::new(model.model)
}

/// Two frames of a fixed gradient at the model's input size.
fn request(pipeline: &Pipeline) -> PlanRequest {
    let cfg = pipeline.config();
    let (h, w) = (cfg.input.height as u32, cfg.input.width as u32);
    let frame = RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x % 256) as u8, (y % 256) as u8, 90])
    });
    let history = History::from_images(
        &[frame.clone(), frame],
        EgoInput::default(),
        DrivingCommand::Left,
        &pipeline.limits(),
    )
    .unwrap();
    PlanRequest {
        history,
        sampling: Sampling::default(),
    }
}

/// An f32 model and one at `precision` (bf16 or int8) in one process: each runs at its own,
/// the reduced one visibly rounds and stays close. Says so when the CPU lacks `precision`.
fn side_by_side(precision: Precision) {
    let f32_model = tiny(Compute::F32);
    let reference = f32_model.plan(&request(&f32_model)).unwrap();
    assert_eq!(f32_model.model().compute, Compute::F32);
    let reduced = match precision.resolve() {
        Ok(compute) => compute,
        Err(why) => {
            // The f32 half still runs: a second f32 model must not disturb the first.
            let again = tiny(Compute::F32).plan(&request(&f32_model)).unwrap();
            assert_eq!(again, reference);
            println!("SKIPPED the {} half: {why}", precision.name());
            return;
        }
    };
    let name = precision.name();
    let reduced_model = tiny(reduced);
    assert_eq!(reduced_model.model().compute, reduced);
    let low = reduced_model.plan(&request(&reduced_model)).unwrap();
    // The f32 model, run again after the other one was built and ran, is bit for bit as before.
    assert_eq!(f32_model.plan(&request(&f32_model)).unwrap(), reference);
    // The other model really ran its GEMMs at its precision (the rounding shows), and stayed
    // close.
    let (a, b) = (&reference.trajectory.poses, &low.trajectory.poses);
    assert_ne!(a, b, "the {name} model computed exactly the f32 numbers");
    let worst = a
        .iter()
        .flatten()
        .zip(b.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    let extent = a.iter().flatten().fold(0f32, |m, v| m.max(v.abs()));
    assert!(
        worst < bound(precision, extent),
        "{name} and f32 plans differ by {worst} m (plan extent {extent} m)"
    );
}

/// How far a plan of this random model (poses out to `extent` metres) may move from f32's.
/// bf16 rounds each GEMM input to 8 significant bits: 0.5 m. int8 rounds each row of
/// activations to 128 levels of its range, which for most values is coarser, and the sampler
/// carries that through every layer: 3 % of the plan's extent (1.5 % measured on this model,
/// 0.53 m of 36.5).
fn bound(precision: Precision, extent: f32) -> f32 {
    match precision {
        Precision::Int8 => 0.03 * extent,
        _ => 0.5,
    }
}

#[test]
fn models_at_two_precisions_run_side_by_side_in_one_process() {
    side_by_side(Precision::Bf16);
}

#[test]
fn an_int8_model_runs_beside_an_f32_one() {
    side_by_side(Precision::Int8);
}
