//! How good each history frame's served point map is, as `reconstruct` gives it: per frame, the
//! mean Chamfer overall (metres) against the true points in the last frame's camera frame, for
//! the depth unprojected through the model's camera and placed by the decoded poses (what a
//! model with a `camera` section serves) and for the point head (what it served before), on the
//! first 200 validation sequences.
//!
//! `cargo run --release --example points_probe [MODEL_DIR]` (default: the embedded model)
use candle_core::Device;
use unidwm::embedded::load_model;
use unidwm::eval::metrics::{chamfer, depth_valid, points_at, ChamferAccumulator};
use unidwm::eval::served_history;
use unidwm::pipeline::Pipeline;
use unidwm::sim::{MAX_DEPTH_M, VALIDATION_SEEDS};

fn main() -> unidwm::Result<()> {
    let model_dir = std::env::args().nth(1).map(std::path::PathBuf::from);
    let load = || {
        load_model(
            model_dir.as_deref(),
            &Device::Cpu,
            unidwm::precision::Compute::F32,
        )
    };
    let with_camera = Pipeline::new(load()?);
    if with_camera.config().camera.is_none() {
        return Err(unidwm::Error::invalid("the model has no `camera` section"));
    }
    let mut headless_model = load()?;
    headless_model.config.camera = None;
    let point_head = Pipeline::new(headless_model);
    let (h, w) = (
        with_camera.config().input.height,
        with_camera.config().input.width,
    );
    let n = with_camera.config().history_frames;
    let mut depth_points = vec![ChamferAccumulator::default(); n];
    let mut head_points = vec![ChamferAccumulator::default(); n];
    for seed in VALIDATION_SEEDS.start..VALIDATION_SEEDS.start + 200 {
        let s = unidwm::sim::sample(seed, h, w)?;
        let history = served_history(&s, &with_camera)?;
        let enc = with_camera.encode(&history)?;
        let served = with_camera.reconstruct_encoded(&enc)?;
        let head = point_head.reconstruct_encoded(&enc)?;
        for i in 0..n {
            let depth = &s.depth[i * h * w..][..h * w];
            let valid: Vec<bool> = depth.iter().map(|&d| depth_valid(d, MAX_DEPTH_M)).collect();
            let truth = points_at(&s.points[3 * i * h * w..][..3 * h * w], &valid);
            depth_points[i].add(chamfer(
                &points_at(&served.frames[i].points, &valid),
                &truth,
            ));
            head_points[i].add(chamfer(&points_at(&head.frames[i].points, &valid), &truth));
        }
    }
    println!("frame | depth through the camera | point head  (Chamfer overall, m)");
    for i in 0..n {
        println!(
            "{i} | {:.3} | {:.3}",
            depth_points[i].mean().overall,
            head_points[i].mean().overall
        );
    }
    Ok(())
}
