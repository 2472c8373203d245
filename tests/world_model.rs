//! The world model on the `tiny` preset: shapes, the causal mask, the sampler, determinism,
//! save/load, preset sizes and strict loading.

mod common;

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use common::{assert_clean_failure, max_abs, max_abs_diff, unidwm};
use image::RgbImage;
use unidwm::domain::{compose_poses, invert_pose, DrivingCommand, EgoInput, EgoStatus, ORIGIN};
use unidwm::models::flow::{euler_sample, euler_times, seeded_noise};
use unidwm::models::world_model::{
    model_static_arch, preset_static_encoder, WorldModel, WorldModelConfig,
};
use unidwm::pipeline::Pipeline;
use unidwm::request::{
    FrameRender, History, ModelLimits, PlanRequest, PredictRequest, ReconstructRequest, Sampling,
};

/// The tiny preset's config over the tiny static encoder, with the simulator's front camera.
fn tiny_config() -> WorldModelConfig {
    let arch = preset_static_encoder("tiny").unwrap();
    WorldModelConfig::preset(
        "tiny",
        &arch,
        "static_encoder",
        Some(unidwm::sim::FRONT_CAMERA),
    )
    .unwrap()
}

/// A pipeline over random tiny weights drawn from `seed`.
fn tiny(seed: u64) -> Pipeline {
    tiny_with(tiny_config(), seed)
}

/// A pipeline over random weights for `cfg` (on the tiny static encoder) drawn from `seed`, in
/// f32.
fn tiny_with(cfg: WorldModelConfig, seed: u64) -> Pipeline {
    let arch = preset_static_encoder("tiny").unwrap();
    Pipeline::new(
        WorldModel::random(
            cfg,
            &arch,
            None,
            seed,
            &Device::Cpu,
            unidwm::precision::Compute::F32,
        )
        .unwrap()
        .model,
    )
}

fn frames(n: usize) -> Vec<RgbImage> {
    (0..n)
        .map(|i| {
            RgbImage::from_fn(96, 160, |x, y| {
                image::Rgb([
                    (x * 3 + i as u32 * 40) as u8,
                    (y * 2) as u8,
                    ((x + y) % 255) as u8,
                ])
            })
        })
        .collect()
}

/// A history of `n` frames and the seed its tasks sample with (3 frame-DiT steps).
struct Req {
    history: History,
    seed: u64,
}

impl Req {
    fn plan(&self) -> PlanRequest {
        PlanRequest {
            history: self.history.clone(),
            sampling: Sampling::new(None, self.seed).unwrap(),
        }
    }

    fn reconstruct(&self) -> ReconstructRequest {
        ReconstructRequest {
            history: self.history.clone(),
        }
    }

    fn predict(&self, horizon: usize) -> PredictRequest {
        let sampling = Sampling::new(Some(3), self.seed).unwrap();
        PredictRequest::new(self.history.clone(), horizon, sampling).unwrap()
    }

    /// [`Req::predict`] answered with the RGB decoder's frames at their decoded poses.
    fn predict_decoded(&self, horizon: usize) -> PredictRequest {
        self.predict(horizon).rendered(FrameRender::Decoded)
    }
}

fn request(n: usize, seed: u64) -> Req {
    let ego = EgoInput::One(EgoStatus {
        velocity: [5.0, 0.1],
        acceleration: [0.2, 0.0],
        command: None,
    });
    let cfg = tiny_config();
    let limits = ModelLimits::new(cfg.history_frames, (cfg.input.height, cfg.input.width));
    let history = History::from_images(&frames(n), ego, DrivingCommand::Straight, &limits).unwrap();
    Req { history, seed }
}

#[test]
fn component_shapes() {
    let p = tiny(1);
    let cfg = p.config().clone();
    let (gh, gw) = cfg.grid();
    let (h, w) = (cfg.input.height, cfg.input.width);
    let c = cfg.static_encoder.channels;
    let req = request(3, 0);
    let tokens = p.static_tokens(req.history.frames()).unwrap();
    assert_eq!(tokens.dims(), &[1, 3, gh * gw, c]);
    let enc = p.encode(&req.history).unwrap();
    assert_eq!(enc.latent.dims(), &[1, 3, gh * gw + 1, c]);
    let geo = p.geometry(&enc.latent, &[ORIGIN; 3]).unwrap();
    assert_eq!(geo.len(), 3);
    for g in &geo {
        assert_eq!((g.height, g.width), (h, w));
        assert_eq!(g.depth.len(), h * w);
        assert_eq!(g.points.len(), h * w * 3);
        assert!(
            g.depth.iter().all(|d| d.is_finite() && *d > 0.0),
            "depth = exp(.) > 0"
        );
        assert!(
            g.depth_conf.iter().chain(&g.points_conf).all(|c| *c > 1.0),
            "conf = 1 + exp(.)"
        );
    }
    assert_eq!(p.rgb(&enc.latent).unwrap().dims(), &[1, 3, 3, h, w]);
    assert_eq!(p.ego_poses(&enc.latent).unwrap().len(), 3);
    let plan = p.plan(&req.plan()).unwrap();
    assert_eq!(plan.trajectory.poses.len(), 8);
    assert_eq!(plan.trajectory.interval_s, 0.5);
    assert!(plan
        .trajectory
        .poses
        .iter()
        .flatten()
        .all(|v| v.is_finite()));
    let pred = p.predict(&req.predict(2)).unwrap();
    assert_eq!(pred.frames.len(), 2);
    assert_eq!(pred.frames[0].latent_shape, [gh * gw + 1, c]);
    // At the frames' 96 x 160 (width x height), not the model's working size.
    let image = &pred.frames[0].image;
    assert_eq!((image.height, image.width), (160, 96));
    assert_eq!(image.data.len(), 160 * 96 * 3);
    assert_eq!(
        (
            pred.frames[0].geometry.height,
            pred.frames[0].geometry.width
        ),
        (160, 96)
    );
    assert_ne!(pred.frames[0].latent, pred.frames[1].latent);
}

/// A decoded frame's pose comes from a window of the 4 latest frames ending at it, as the
/// ego decoder was trained: its motion from the previous frame, chained from the current frame.
#[test]
fn generated_ego_poses_are_decoded_in_training_shaped_windows() {
    let p = tiny(1);
    let req = request(4, 0);
    let enc = p.encode(&req.history).unwrap();
    let pred = p.predict(&req.predict_decoded(2)).unwrap();
    let latent = |k: usize| {
        let [t, c] = pred.frames[k].latent_shape;
        Tensor::from_vec(pred.frames[k].latent.clone(), (1, 1, t, c), &Device::Cpu).unwrap()
    };
    let all = Tensor::cat(&[enc.latent.clone(), latent(0), latent(1)], 1).unwrap();
    let step = |end: usize| {
        let d = p.ego_poses(&all.narrow(1, end - 4, 4).unwrap()).unwrap();
        compose_poses(invert_pose(d[2]), d[3])
    };
    let close = |a: [f32; 3], b: [f32; 3]| a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5);
    let first = step(5);
    assert!(
        close(pred.frames[0].ego_pose, first),
        "{:?}",
        pred.frames[0].ego_pose
    );
    let second = compose_poses(first, step(6));
    assert!(
        close(pred.frames[1].ego_pose, second),
        "{:?}",
        pred.frames[1].ego_pose
    );
    // A frame's pose does not depend on the frames generated after it.
    let one = p.predict(&req.predict_decoded(1)).unwrap();
    assert_eq!(one.frames[0].ego_pose, pred.frames[0].ego_pose);
}

/// A reprojected frame is drawn at the plan's pose for its time, from the newest frame as it
/// arrived: the same latents and depth as the decoded answer, a different image, and the
/// decoded frames wherever there is nothing to draw from (no camera, no kept frame).
#[test]
fn reprojected_frames_are_drawn_at_the_plans_poses_from_the_newest_frame() {
    let p = tiny(1);
    let req = request(4, 0);
    let drawn = p.predict(&req.predict(2)).unwrap();
    let decoded = p.predict(&req.predict_decoded(2)).unwrap();
    assert_eq!(drawn.trajectory, decoded.trajectory);
    for (k, (a, b)) in drawn.frames.iter().zip(&decoded.frames).enumerate() {
        assert_eq!(a.ego_pose, drawn.trajectory.poses[k], "frame {k}");
        assert_eq!(a.latent, b.latent, "frame {k}: the same rollout");
        assert_eq!(a.geometry.depth, b.geometry.depth, "frame {k}");
        assert_eq!(
            (a.image.height, a.image.width),
            (b.image.height, b.image.width)
        );
        assert_ne!(a.image.data, b.image.data, "frame {k} was drawn");
    }
    // The pixels drawn come from the newest frame: a frame whose pixels all share one colour
    // paints every drawn pixel that colour.
    let flat: Vec<RgbImage> = (0..4)
        .map(|_| RgbImage::from_pixel(96, 160, image::Rgb([200, 30, 90])))
        .collect();
    let limits = p.limits();
    let ego = EgoInput::One(EgoStatus::default());
    let history = History::from_images(&flat, ego, DrivingCommand::Straight, &limits).unwrap();
    let sampling = Sampling::new(Some(3), 0).unwrap();
    let flat_pred = p
        .predict(&PredictRequest::new(history.clone(), 1, sampling).unwrap())
        .unwrap();
    let flat_decoded = p
        .predict(
            &PredictRequest::new(history, 1, sampling)
                .unwrap()
                .rendered(FrameRender::Decoded),
        )
        .unwrap();
    let pixels = |d: &[u8]| {
        d.chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect::<Vec<_>>()
    };
    let (ours, theirs) = (
        pixels(&flat_pred.frames[0].image.data),
        pixels(&flat_decoded.frames[0].image.data),
    );
    let drawn_pixels = ours.iter().zip(&theirs).filter(|(a, b)| a != b).count();
    assert!(drawn_pixels > 0, "no pixel was drawn from the newest frame");
    assert!(ours
        .iter()
        .zip(&theirs)
        .all(|(a, b)| a == b || *a == [200, 30, 90]));

    // Without a camera there is no pose to draw at: the decoded frames stand.
    let mut cfg = tiny_config();
    cfg.camera = None;
    let headless = tiny_with(cfg, 1);
    let a = headless.predict(&req.predict(1)).unwrap();
    let b = headless.predict(&req.predict_decoded(1)).unwrap();
    assert_eq!(a.frames[0].image, b.frames[0].image);
    assert_eq!(a.frames[0].ego_pose, b.frames[0].ego_pose);
}

/// With a camera, every point map is the frame's depth unprojected through it and placed in the
/// current camera frame: history frames by their decoded poses relative to the last one's,
/// generated frames by their ego poses. Without one, the point head's maps stand.
#[test]
fn point_maps_are_depth_unprojected_and_placed_in_the_current_frame() {
    let p = tiny(1);
    let camera = p
        .config()
        .camera
        .expect("the tiny preset has the sim's camera");
    let req = request(4, 0);
    // The maps come at the frames' size; each point is its pixel's depth unprojected at it.
    let (h, w) = req.history.answer_size().unwrap();
    assert_ne!((h, w), (p.config().input.height, p.config().input.width));
    let close = |a: &[f32], b: &[f32]| {
        a.len() == b.len()
            && a.iter()
                .zip(b)
                .all(|(x, y)| (x - y).abs() <= 1e-4 * (1.0 + y.abs()))
    };
    let rec = p.reconstruct(&req.reconstruct()).unwrap();
    let current = invert_pose(rec.ego_poses[3]);
    for (i, frame) in rec.frames.iter().enumerate() {
        let placed = compose_poses(current, rec.ego_poses[i]);
        let expected = camera.unproject(&frame.depth, h, w, placed);
        assert!(close(&frame.points, &expected), "history frame {i}");
        assert_eq!(frame.points_conf, frame.depth_conf, "history frame {i}");
    }
    // The last frame is the origin: its points are its depth along the rays.
    let last = &rec.frames[3];
    let cam = camera.intrinsics(h, w);
    let (u, v) = (w / 3, h / 2);
    let (d, ray) = (last.depth[v * w + u], cam.ray(u, v));
    let at = &last.points[3 * (v * w + u)..][..3];
    assert!(close(at, &[d * ray[0], d * ray[1], d * ray[2]]), "{at:?}");

    let pred = p.predict(&req.predict(2)).unwrap();
    for (k, frame) in pred.frames.iter().enumerate() {
        let g = &frame.geometry;
        let expected = camera.unproject(&g.depth, h, w, frame.ego_pose);
        assert!(close(&g.points, &expected), "generated frame {k}");
    }

    // The same weights without a camera: the point head's maps, not the unprojection.
    let mut cfg = tiny_config();
    cfg.camera = None;
    let headless = tiny_with(cfg, 1);
    let rec_head = headless.reconstruct(&req.reconstruct()).unwrap();
    assert_eq!(
        rec_head.frames[3].depth, last.depth,
        "same weights, same depth"
    );
    assert!(!close(&rec_head.frames[3].points, &last.points));
    assert_ne!(rec_head.frames[3].points_conf, last.points_conf);
}

#[test]
fn dynamic_encoder_is_causal_in_time() {
    let p = tiny(2);
    let req = request(4, 0);
    let tokens = p.static_tokens(req.history.frames()).unwrap();
    let (ego, _) = p.ego_tensors(&req.history).unwrap();
    let z = p.dynamic(&tokens, &ego).unwrap();
    // Change frame 2 (tokens and ego status): frames 0 and 1 must not move, 2 and 3 must.
    // (Noise, not a constant: LayerNorm would cancel a constant shift.)
    let bump = seeded_noise(tokens.narrow(1, 2, 1).unwrap().dims(), 5, &Device::Cpu).unwrap();
    let changed = Tensor::cat(
        &[
            &tokens.narrow(1, 0, 2).unwrap(),
            &(tokens.narrow(1, 2, 1).unwrap() + bump).unwrap(),
            &tokens.narrow(1, 3, 1).unwrap(),
        ],
        1,
    )
    .unwrap();
    let z2 = p.dynamic(&changed, &ego).unwrap();
    let frame = |z: &Tensor, i| z.narrow(1, i, 1).unwrap();
    for i in 0..2 {
        assert_eq!(
            max_abs_diff(&frame(&z, i), &frame(&z2, i)),
            0.0,
            "frame {i} moved"
        );
    }
    for i in 2..4 {
        assert!(
            max_abs_diff(&frame(&z, i), &frame(&z2, i)) > 1e-3,
            "frame {i} did not move"
        );
    }
}

#[test]
fn frame_dit_cache_matches_the_joint_sequence() {
    let p = tiny(3);
    let enc = p.encode(&request(3, 0).history).unwrap();
    let dit = &p.model().frame_dit;
    let (_, _, t, c) = enc.latent.dims4().unwrap();
    let x = seeded_noise((1, 1, t, c), 9, &Device::Cpu).unwrap();
    let ctx = dit.context(&enc.latent, &enc.command).unwrap();
    let cached = dit.velocity(&x, &[0.3], &enc.command, &ctx).unwrap();
    let joint = dit
        .velocity_joint(&enc.latent, &x, &[0.3], &enc.command)
        .unwrap();
    assert!(max_abs(&cached) > 1e-3);
    assert!(
        max_abs_diff(&cached, &joint) < 1e-4,
        "{}",
        max_abs_diff(&cached, &joint)
    );
    // The velocity depends on the history and on the command.
    let other = DrivingCommand::Left.one_hot().to_vec();
    let left = Tensor::from_vec(other, (1, 4), &Device::Cpu).unwrap();
    let v_left = dit.velocity_joint(&enc.latent, &x, &[0.3], &left).unwrap();
    assert!(max_abs_diff(&cached, &v_left) > 1e-4);
}

#[test]
fn dits_take_one_diffusion_time_per_sequence() {
    // Training draws a time per sequence; row i of a batched call must equal a call with
    // that row and time alone.
    let p = tiny(3);
    let enc = p.encode(&request(3, 0).history).unwrap();
    let model = p.model();
    let (_, n, t, c) = enc.latent.dims4().unwrap();
    let two = |x: &Tensor| Tensor::cat(&[x, x], 0).unwrap();
    let (history, command) = (two(&enc.latent), two(&enc.command));
    let x = seeded_noise((2, 1, t, c), 9, &Device::Cpu).unwrap();
    let taus = [0.2f32, 0.7];
    let frame = model
        .frame_dit
        .velocity_joint(&history, &x, &taus, &command)
        .unwrap();
    let poses = model.config.trajectory_dit.poses;
    let traj_x = seeded_noise((2, poses, 3), 5, &Device::Cpu).unwrap();
    let current = history.narrow(1, n - 1, 1).unwrap().squeeze(1).unwrap();
    let ego = two(&enc.ego_status);
    let ctx = model.trajectory_dit.context(&current, &ego).unwrap();
    let traj = model
        .trajectory_dit
        .velocity(&traj_x, &taus, &command, &ctx)
        .unwrap();
    for (i, tau) in taus.into_iter().enumerate() {
        let row = |x: &Tensor| x.narrow(0, i, 1).unwrap();
        let alone = model
            .frame_dit
            .velocity_joint(&enc.latent, &row(&x), &[tau], &enc.command)
            .unwrap();
        assert!(
            max_abs_diff(&row(&frame), &alone) < 1e-5,
            "frame DiT row {i}"
        );
        let ctx1 = model
            .trajectory_dit
            .context(&row(&current), &enc.ego_status)
            .unwrap();
        let alone = model
            .trajectory_dit
            .velocity(&row(&traj_x), &[tau], &enc.command, &ctx1)
            .unwrap();
        assert!(
            max_abs_diff(&row(&traj), &alone) < 1e-5,
            "trajectory DiT row {i}"
        );
    }
    // A time count that is neither 1 nor the batch is refused.
    let e = model
        .frame_dit
        .velocity_joint(&history, &x, &[0.1, 0.2, 0.3], &command)
        .unwrap_err();
    assert!(e.to_string().contains("3 diffusion times"), "{e}");
    // And the time matters: row 1 at 0.2 instead of 0.7 moves.
    let same = model
        .frame_dit
        .velocity_joint(&history, &x, &[0.2, 0.2], &command)
        .unwrap();
    let row1 = |x: &Tensor| x.narrow(0, 1, 1).unwrap();
    assert!(max_abs_diff(&row1(&frame), &row1(&same)) > 1e-4);
}

/// Ego status `[1, frames, 8]` with forward speed `speeds[i]` in frame `i` (command one-hot of
/// straight), as the pipeline builds it.
fn ego_status(speeds: &[f32]) -> Tensor {
    let mut data = Vec::new();
    for &v in speeds {
        data.extend_from_slice(&[v, 0.0, 0.3, -0.1]);
        data.extend_from_slice(&DrivingCommand::Straight.one_hot());
    }
    Tensor::from_vec(data, (1, speeds.len(), 8), &Device::Cpu).unwrap()
}

#[test]
fn trajectory_dit_reads_the_ego_status_of_the_last_frames() {
    let p = tiny(3);
    let enc = p.encode(&request(4, 0).history).unwrap();
    let model = p.model();
    let dit = &model.trajectory_dit;
    assert_eq!(dit.config().ego_history, 4);
    let n = enc.latent.dim(1).unwrap();
    let current = enc.latent.get(0).unwrap().narrow(0, n - 1, 1).unwrap();
    let x = seeded_noise((1, dit.config().poses, 3), 5, &Device::Cpu).unwrap();
    let velocity = |ego: &Tensor| {
        let ctx = dit.context(&current, ego).unwrap();
        dit.velocity(&x, &[0.4], &enc.command, &ctx).unwrap()
    };
    let base = velocity(&ego_status(&[4.0, 5.0, 6.0, 7.0]));
    // Each of the four frames matters, the current one included.
    for (i, speeds) in [[9.0, 5.0, 6.0, 7.0], [4.0, 5.0, 6.0, 9.0]]
        .iter()
        .enumerate()
    {
        let d = max_abs_diff(&base, &velocity(&ego_status(speeds)));
        assert!(d > 1e-4, "change {i} moved the velocity by only {d}");
    }
    // Older frames than the four are not read.
    let longer = velocity(&ego_status(&[20.0, 4.0, 5.0, 6.0, 7.0]));
    assert!(max_abs_diff(&base, &longer) < 1e-6);
    // A shorter history stands the oldest frame in for the missing ones.
    let short = velocity(&ego_status(&[6.0, 7.0]));
    let padded = velocity(&ego_status(&[6.0, 6.0, 6.0, 7.0]));
    assert!(max_abs_diff(&short, &padded) < 1e-6);
    // Malformed status is refused with its shape.
    let none = Tensor::zeros((1, 0, 8), DType::F32, &Device::Cpu).unwrap();
    let e = dit.context(&current, &none).err().expect("empty history");
    assert!(
        e.to_string().contains("ego status of shape [1, 0, 8]"),
        "{e}"
    );

    // A model written before the ego conditioning (no `ego_history` in its config) loads with
    // none, and its plan does not depend on the ego status.
    let mut json = serde_json::to_value(&model.config).unwrap();
    json["trajectory_dit"]
        .as_object_mut()
        .unwrap()
        .remove("ego_history");
    let old: WorldModelConfig = serde_json::from_value(json).unwrap();
    assert_eq!(old.trajectory_dit.ego_history, 0);
    let old = tiny_with(old, 3);
    let dit = &old.model().trajectory_dit;
    let plain = |ego: &Tensor| {
        let ctx = dit.context(&current, ego).unwrap();
        dit.velocity(&x, &[0.4], &enc.command, &ctx).unwrap()
    };
    let a = plain(&ego_status(&[4.0, 5.0, 6.0, 7.0]));
    let b = plain(&ego_status(&[9.0, 9.0, 9.0, 9.0]));
    assert_eq!(max_abs_diff(&a, &b), 0.0);
}

#[test]
fn euler_sampler_is_exact_on_analytic_fields() {
    let dev = Device::Cpu;
    let x0 = Tensor::new(&[[1.0f32, -2.0, 0.5]], &dev).unwrap();
    let target = Tensor::new(&[[3.0f32, 4.0, -1.0]], &dev).unwrap();
    // The rectified-flow velocity towards a single data point is constant along the straight
    // path, so Euler lands on the point for any number of steps.
    for steps in [1, 5, 100] {
        let x = euler_sample(x0.clone(), steps, 1.0, |x, tau| {
            Ok(((&target - x)? / (1.0 - tau as f64))?)
        })
        .unwrap();
        assert!(max_abs_diff(&x, &target) < 1e-5, "steps {steps}");
    }
    // v = tau: Euler sums tau_k / N over tau_k = k / N, that is (N - 1) / (2N).
    let steps = 4;
    let x = euler_sample(x0.zeros_like().unwrap(), steps, 1.0, |x, tau| {
        Ok((x.ones_like()? * tau as f64)?)
    })
    .unwrap();
    let expected = (steps as f32 - 1.0) / (2.0 * steps as f32);
    let got = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(got.iter().all(|v| (v - expected).abs() < 1e-6), "{got:?}");
    assert!(euler_sample(x0, 0, 1.0, |x, _| Ok(x.clone())).is_err());
}

#[test]
fn shifted_euler_steps_follow_the_warped_time_grid() {
    // Shift 1 is the equal grid; 0.5 moves two steps' midpoint from 1/2 to 2/3.
    assert_eq!(euler_times(4, 1.0), vec![0.0, 0.25, 0.5, 0.75, 1.0]);
    let warped = euler_times(2, 0.5);
    assert_eq!(warped.len(), 3);
    assert!(
        (warped[1] - 2.0 / 3.0).abs() < 1e-12 && warped[2] == 1.0,
        "{warped:?}"
    );
    assert!(euler_times(3, 4.0).windows(2).all(|w| w[0] < w[1]));

    let dev = Device::Cpu;
    let x0 = Tensor::new(&[[1.0f32, -2.0, 0.5]], &dev).unwrap();
    let target = Tensor::new(&[[3.0f32, 4.0, -1.0]], &dev).unwrap();
    // Towards a single point the path is straight, so any grid lands on it.
    for (steps, shift) in [(1, 0.5), (2, 0.5), (5, 3.0)] {
        let x = euler_sample(x0.clone(), steps, shift, |x, tau| {
            Ok(((&target - x)? / (1.0 - tau as f64))?)
        })
        .unwrap();
        assert!(
            max_abs_diff(&x, &target) < 1e-5,
            "{steps} steps, shift {shift}"
        );
    }
    // v = tau on the grid 0, 2/3, 1 sums 0 x 2/3 + 2/3 x 1/3 = 2/9: the step lengths are the
    // warped ones, not 1 / steps.
    let x = euler_sample(x0.zeros_like().unwrap(), 2, 0.5, |x, tau| {
        Ok((x.ones_like()? * tau as f64)?)
    })
    .unwrap();
    let got = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(got.iter().all(|v| (v - 2.0 / 9.0).abs() < 1e-6), "{got:?}");
    for shift in [0.0, -1.0, f32::NAN, f32::INFINITY] {
        let refused = euler_sample(x0.clone(), 2, shift, |x, _| Ok(x.clone()));
        assert!(refused.is_err(), "shift {shift}");
    }
}

#[test]
fn a_config_without_a_frame_time_shift_takes_equal_steps_and_a_bad_one_is_refused() {
    let mut json = serde_json::to_value(tiny_config()).unwrap();
    json["sampling"]
        .as_object_mut()
        .unwrap()
        .remove("frame_time_shift");
    let parse = |json: &serde_json::Value| -> WorldModelConfig {
        serde_json::from_value(json.clone()).unwrap()
    };
    let cfg = parse(&json);
    assert_eq!(cfg.sampling.frame_time_shift, 1.0);
    cfg.validate().unwrap();
    for bad in [0.0, -0.5] {
        json["sampling"]["frame_time_shift"] = bad.into();
        let err = parse(&json).validate().unwrap_err();
        assert!(err.contains("sampling.frame_time_shift"), "{bad}: {err}");
    }
}

#[test]
fn outputs_are_deterministic_for_a_seed() {
    let a = tiny(4);
    let b = tiny(4);
    let req = request(2, 11);
    assert_eq!(a.plan(&req.plan()).unwrap(), b.plan(&req.plan()).unwrap());
    let pa = a.predict(&req.predict(1)).unwrap();
    assert_eq!(pa, b.predict(&req.predict(1)).unwrap());
    let other = request(2, 12);
    assert_ne!(a.plan(&req.plan()).unwrap(), a.plan(&other.plan()).unwrap());
    assert_ne!(
        pa.frames[0].latent,
        a.predict(&other.predict(1)).unwrap().frames[0].latent
    );
    // Other weights, other outputs.
    assert_ne!(
        a.plan(&req.plan()).unwrap(),
        tiny(5).plan(&req.plan()).unwrap()
    );
}

fn init_tiny(dir: &Path, seed: u64) {
    let run = unidwm(&[
        "init",
        "--preset",
        "tiny",
        "--out",
        dir.to_str().unwrap(),
        "--seed",
        &seed.to_string(),
    ]);
    assert_eq!(run.code, Some(0), "{}", run.stderr);
}

#[test]
fn init_save_load_round_trip() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("m");
    init_tiny(&dir, 6);
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    assert_eq!(cfg["trained"], false);
    assert_eq!(cfg["sampling"]["frame_steps"], 100);
    assert_eq!(cfg["sampling"]["trajectory_steps"], 5);
    let loaded = Pipeline::new(
        WorldModel::load(&dir, &Device::Cpu, unidwm::precision::Compute::F32).unwrap(),
    );
    let req = request(2, 0);
    let fresh = tiny(6);
    assert_eq!(
        loaded.plan(&req.plan()).unwrap(),
        fresh.plan(&req.plan()).unwrap()
    );
    assert_eq!(
        loaded.reconstruct(&req.reconstruct()).unwrap(),
        fresh.reconstruct(&req.reconstruct()).unwrap()
    );
    // The same counts from the directory as from the preset. (The kernel report's measured
    // speeds differ from run to run, and with them what `auto` picks on a busy machine: both
    // run f32, and the report is compared apart.)
    let counts = |args: &[&str]| -> serde_json::Value {
        let mut v: serde_json::Value = serde_json::from_str(&unidwm(args).stdout).unwrap();
        let report = v.as_object_mut().unwrap().remove("kernels").unwrap();
        assert_eq!(report["self_check"]["passed"], true, "{report}");
        v
    };
    let from_dir = counts(&[
        "info",
        "--precision",
        "f32",
        "--model",
        dir.to_str().unwrap(),
    ]);
    assert_eq!(
        from_dir,
        counts(&["info", "--precision", "f32", "--preset", "tiny"])
    );
}

#[test]
fn paper_presets_have_the_paper_sizes() {
    for preset in ["unidwm-dinov3-b", "unidwm-dcae"] {
        let run = unidwm(&["info", "--preset", preset]);
        assert_eq!(run.code, Some(0), "{}", run.stderr);
        let v: serde_json::Value = serde_json::from_str(&run.stdout).unwrap();
        assert_eq!(v["preset"], preset);
        let c = &v["components"];
        for (name, paper) in [
            ("dynamic_encoder", 170e6),
            ("frame_dit", 459e6),
            ("trajectory_dit", 33e6),
        ] {
            let n = c[name].as_f64().unwrap();
            assert!((n / paper - 1.0).abs() < 0.1, "{preset} {name}: {n}");
        }
        for name in [
            "static_encoder",
            "geometry_decoder",
            "rgb_decoder",
            "ego_decoder",
        ] {
            assert!(c[name].as_u64().unwrap() > 1_000_000, "{preset} {name}");
        }
    }
    let b = unidwm(&["info", "--preset", "unidwm-dinov3-b"]);
    let v: serde_json::Value = serde_json::from_str(&b.stdout).unwrap();
    // DINOv3 ViT-B/16 without its unused mask token.
    assert_eq!(v["components"]["static_encoder"], 85_659_648);
}

#[test]
fn strict_loading_lists_every_problem() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("m");
    init_tiny(&dir, 7);
    let file = dir.join("ego_decoder.safetensors");
    let mut tensors = common::load_tensors(&file);
    tensors.remove("head.weight").unwrap();
    tensors.insert(
        "head.bias".into(),
        Tensor::zeros(5, DType::F32, &Device::Cpu).unwrap(),
    );
    tensors.insert(
        "extra.weight".into(),
        Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&tensors, &file).unwrap();
    let img = common::fixtures().join("images").join("coffee.png");
    let run = unidwm(&[
        "plan",
        "--model",
        dir.to_str().unwrap(),
        img.to_str().unwrap(),
    ]);
    assert_clean_failure(
        &run,
        &[
            "ego_decoder.safetensors",
            "missing tensor `head.weight`",
            "`head.bias` has shape [5]",
            "extra.weight",
        ],
    );
}

#[test]
fn cli_runs_every_request_end_to_end() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("m");
    init_tiny(&dir, 8);
    let m = dir.to_str().unwrap();
    let img = common::fixtures().join("images").join("coffee.png");
    // Frames of one request share a size, as the server requires.
    let img2 = common::fixtures().join("images").join("coffee.png");
    let (i1, i2) = (img.to_str().unwrap(), img2.to_str().unwrap());
    let ego = tmp.path().join("ego.json");
    std::fs::write(
        &ego,
        r#"[{"velocity":[3,0]},{"velocity":[4,0.1],"acceleration":[0.5,0],"command":"left"}]"#,
    )
    .unwrap();
    let ego = ego.to_str().unwrap();

    let plan = unidwm(&[
        "plan",
        "--model",
        m,
        "--command",
        "right",
        "--ego",
        ego,
        i1,
        i2,
    ]);
    assert_eq!(plan.code, Some(0), "{}", plan.stderr);
    let v: serde_json::Value = serde_json::from_str(&plan.stdout).unwrap();
    let poses = v["trajectory"]["poses"].as_array().unwrap();
    assert_eq!(poses.len(), 8);
    assert!(poses.iter().all(|p| p.as_array().unwrap().len() == 3));
    assert_eq!(v["trajectory"]["interval_s"], 0.5);

    let npz = tmp.path().join("r.npz");
    let rec = unidwm(&[
        "reconstruct",
        "--model",
        m,
        "--out",
        npz.to_str().unwrap(),
        i1,
        i2,
    ]);
    assert_eq!(rec.code, Some(0), "{}", rec.stderr);
    let bytes = std::fs::read(&npz).unwrap();
    assert_eq!(&bytes[..4], b"PK\x03\x04");
    // At coffee.png's 600 x 400, not the model's 384 x 224: depth 2x400x600, depth_conf,
    // points x3, points_conf: 6 planes of f32 plus headers.
    assert!(bytes.len() > 2 * 400 * 600 * 4 * 6);
    let ply = tmp.path().join("r.ply");
    let rec = unidwm(&[
        "reconstruct",
        "--model",
        m,
        "--out",
        ply.to_str().unwrap(),
        i1,
    ]);
    assert_eq!(rec.code, Some(0), "{}", rec.stderr);
    let bytes = std::fs::read(&ply).unwrap();
    assert!(bytes.starts_with(b"ply\nformat binary_little_endian 1.0\nelement vertex 240000\n"));

    let out = tmp.path().join("pred");
    let pred = unidwm(&[
        "predict",
        "--model",
        m,
        "--frame-steps",
        "2",
        "--frames",
        "2",
        "--out",
        out.to_str().unwrap(),
        i1,
        i2,
    ]);
    assert_eq!(pred.code, Some(0), "{}", pred.stderr);
    for k in 0..2 {
        let img = image::open(out.join(format!("frame_{k}.png"))).unwrap();
        assert_eq!((img.width(), img.height()), (600, 400), "the frames' size");
        assert!(out.join(format!("depth_{k}.png")).is_file());
    }
    let v: serde_json::Value = serde_json::from_str(&pred.stdout).unwrap();
    assert_eq!(v["trajectory"]["poses"].as_array().unwrap().len(), 8);

    // The embedded default model is the trained one: no untrained note.
    let plan = unidwm(&["plan", i1]);
    assert_eq!(plan.code, Some(0), "{}", plan.stderr);
    assert!(!plan.stderr.contains("untrained"), "{}", plan.stderr);
}

#[test]
fn bad_requests_fail_cleanly() {
    let tmp = tempfile::tempdir().unwrap();
    let img = common::fixtures().join("images").join("coffee.png");
    let i = img.to_str().unwrap();
    assert_clean_failure(
        &unidwm(&["plan", "--command", "north", i]),
        &["--command", "north"],
    );
    let ego = tmp.path().join("ego.json");
    std::fs::write(&ego, r#"{"velocity":[1,2],"speed":3}"#).unwrap();
    let e = ego.to_str().unwrap();
    assert_clean_failure(&unidwm(&["plan", "--ego", e, i]), &["--ego", "speed"]);
    std::fs::write(&ego, r#"[{"velocity":[1,2]},{},{}]"#).unwrap();
    assert_clean_failure(
        &unidwm(&["plan", "--ego", e, i, i]),
        &["3 statuses for 2 frames"],
    );
    std::fs::write(&ego, "{not json").unwrap();
    assert_clean_failure(
        &unidwm(&["plan", "--ego", e, i]),
        &["--ego", "not valid JSON"],
    );
    assert_clean_failure(&unidwm(&["plan", i, i, i, i, i]), &["5 frames", "1 to 4"]);
    assert_clean_failure(
        &unidwm(&["info", "--preset", "huge"]),
        &["unknown preset `huge`"],
    );
    let out = tmp.path().join("r.txt");
    assert_clean_failure(
        &unidwm(&["reconstruct", "--out", out.to_str().unwrap(), i]),
        &[".npz or .ply"],
    );
    let missing = tmp.path().join("nope");
    assert_clean_failure(
        &unidwm(&["plan", "--model", missing.to_str().unwrap(), i]),
        &["model directory not found"],
    );
}

/// `unidwm train --out DIR` writes the shipped default's configuration: the `sim` preset for
/// the preset's autoencoder, with the sim car's plan guard, is `weights/default/config.json`
/// field for field (architecture, 2x2 token patch, sampling, guard), bar the training seed.
#[test]
fn the_sim_preset_is_the_shipped_default() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/default");
    let (shipped, shipped_arch) = model_static_arch(&dir).unwrap();
    let arch = preset_static_encoder("sim").unwrap();
    let mut preset = WorldModelConfig::preset(
        "sim",
        &arch,
        "static_encoder",
        Some(unidwm::sim::FRONT_CAMERA),
    )
    .unwrap();
    (preset.trained, preset.seed) = (shipped.trained, shipped.seed);
    // Training adds the sim car's plan guard.
    preset.plan_guard = Some(unidwm::sim::SIM_PLAN_GUARD);
    assert_eq!(preset, shipped);
    // The shipped autoencoder is the preset's, its scaling factor calibrated by stage 0.
    let [mut folder, mut expected] = [shipped_arch.hf_config(), arch.hf_config()];
    for cfg in [&mut folder, &mut expected] {
        cfg.as_object_mut().unwrap().remove("scaling_factor");
    }
    assert_eq!(folder, expected);
}

/// With a `plan_guard` section the plan reports what the guard found, and it is the unguarded
/// plan when nothing was braked for, or the same path driven no further; a guard without a
/// camera is refused by name.
#[test]
fn the_plan_guard_keeps_the_path_and_only_ever_shortens_it() {
    let mut guarded_cfg = tiny_config();
    guarded_cfg.plan_guard = Some(unidwm::sim::SIM_PLAN_GUARD);
    guarded_cfg.validate().unwrap();
    for seed in [3, 4, 5] {
        let req = request(4, seed);
        let plain = tiny(seed).plan(&req.plan()).unwrap().trajectory;
        let guarded = tiny_with(guarded_cfg.clone(), seed)
            .plan(&req.plan())
            .unwrap()
            .trajectory;
        assert_eq!(plain.guard, None);
        let outcome = guarded.guard.expect("the guard reports");
        if !outcome.braked {
            assert_eq!(guarded.poses, plain.poses, "seed {seed}");
            continue;
        }
        assert!(outcome.obstacle_m.is_some());
        // Each guarded pose lies on the unguarded path, no further along it.
        let path: Vec<[f32; 3]> = std::iter::once([0.0; 3])
            .chain(plain.poses.clone())
            .collect();
        let arc = |p: &[f32; 3]| -> (f32, f32) {
            let (mut s, mut best) = (0.0f32, (f32::INFINITY, 0.0));
            for w in path.windows(2) {
                let (dx, dy) = (w[1][0] - w[0][0], w[1][1] - w[0][1]);
                let len = dx.hypot(dy).max(1e-6);
                let t = (((p[0] - w[0][0]) * dx + (p[1] - w[0][1]) * dy) / len).clamp(0.0, len);
                let (qx, qy) = (w[0][0] + dx * t / len, w[0][1] + dy * t / len);
                let off = (p[0] - qx).hypot(p[1] - qy);
                if off < best.0 {
                    best = (off, s + t);
                }
                s += len;
            }
            best
        };
        for (g, p) in guarded.poses.iter().zip(&plain.poses) {
            let (off, at) = arc(g);
            assert!(off < 1e-3, "seed {seed}: {g:?} is off the path");
            assert!(at <= arc(p).1 + 1e-3, "seed {seed}: {g:?} beyond {p:?}");
        }
    }
    let mut no_camera = guarded_cfg;
    no_camera.camera = None;
    let err = no_camera.validate().unwrap_err();
    assert!(err.contains("plan_guard"), "{err}");
}
