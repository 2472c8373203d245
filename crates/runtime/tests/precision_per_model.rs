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

#[test]
fn models_at_two_precisions_run_side_by_side_in_one_process() {
    let f32_model = tiny(Compute::F32);
    let reference = f32_model.plan(&request(&f32_model)).unwrap();
    assert_eq!(f32_model.model().compute, Compute::F32);
    let bf16 = match Precision::Bf16.resolve() {
        Ok(compute) => compute,
        Err(why) => {
            // The f32 half still runs: a second f32 model must not disturb the first.
            let again = tiny(Compute::F32).plan(&request(&f32_model)).unwrap();
            assert_eq!(again, reference);
            eprintln!("skipped the bf16 half: this CPU has no bf16 GEMM ({why})");
            return;
        }
    };
    let bf16_model = tiny(bf16);
    assert_eq!(bf16_model.model().compute, bf16);
    let low = bf16_model.plan(&request(&bf16_model)).unwrap();
    // The f32 model, run again after the bf16 one was built and ran, is bit for bit as before.
    assert_eq!(f32_model.plan(&request(&f32_model)).unwrap(), reference);
    // The bf16 model really ran its GEMMs in bf16 (the rounding shows), and stayed close.
    let (a, b) = (&reference.trajectory.poses, &low.trajectory.poses);
    assert_ne!(a, b, "the bf16 model computed exactly the f32 numbers");
    let worst = a
        .iter()
        .flatten()
        .zip(b.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(worst < 0.5, "bf16 and f32 plans differ by {worst} m");
}
