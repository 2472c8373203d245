//! The synthetic world: rendered geometry against analytic intersections, ego motion against
//! the bicycle model, scenario semantics and determinism.

use unidwm::domain::DrivingCommand;
use unidwm::sim::{
    generate, generate_motion, generate_motion_with, mount_transform, transform_point, Camera,
    HitKind, LeadMode, Scenario, SceneBox, SimOptions, World, CAMERA_HEIGHT, FRONT_CAMERA,
    HISTORY_FRAMES, MAX_STEER, RAISE, WHEELBASE,
};

const H: usize = 32;
const W: usize = 56;

fn opts(command: Option<DrivingCommand>) -> SimOptions {
    SimOptions {
        height: H,
        width: W,
        supersample: 1,
        command,
    }
}

/// World-frame ray of a pixel centre.
fn world_ray(m: &[f32; 12], cam: &Camera, u: usize, v: usize) -> ([f32; 3], [f32; 3]) {
    let r = cam.ray(u, v);
    let d = [
        m[0] * r[0] + m[1] * r[1] + m[2] * r[2],
        m[4] * r[0] + m[5] * r[1] + m[6] * r[2],
        m[8] * r[0] + m[9] * r[1] + m[10] * r[2],
    ];
    ([m[3], m[7], m[11]], d)
}

/// An independent slab test against a yawed box.
fn ray_box(b: &SceneBox, o: [f32; 3], d: [f32; 3]) -> Option<f32> {
    let (c, s) = (b.yaw.cos(), b.yaw.sin());
    let q = [o[0] - b.center[0], o[1] - b.center[1], o[2] - b.center[2]];
    let lo = [c * q[0] + s * q[1], -s * q[0] + c * q[1], q[2]];
    let ld = [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]];
    let (mut t0, mut t1) = (f32::NEG_INFINITY, f32::INFINITY);
    for k in 0..3 {
        let a = (-b.half[k] - lo[k]) / ld[k];
        let z = (b.half[k] - lo[k]) / ld[k];
        t0 = t0.max(a.min(z));
        t1 = t1.min(a.max(z));
    }
    (t0 <= t1 && t0 > 0.0).then_some(t0)
}

fn close(a: f32, b: f32, rel: f32) -> bool {
    (a - b).abs() <= rel * a.abs().max(b.abs()).max(1.0)
}

#[test]
fn ground_and_box_depths_match_analytic_hits() {
    let cam = unidwm::sim::front_camera(H, W);
    let (mut ground, mut raised, mut boxes) = (0, 0, 0);
    for seed in [0u64, 2, 3] {
        let world = World::new(seed, None).unwrap();
        let frame = world.render(3, &opts(None)).unwrap();
        let scene = world.scene(3).unwrap();
        let m = world.cam_to_world(3).unwrap();
        for v in 0..H {
            for u in 0..W {
                let depth = frame.depth[v * W + u];
                let (o, d) = world_ray(&m, &cam, u, v);
                let hit = scene.trace(o, d);
                assert_eq!(
                    depth,
                    hit.map_or(0.0, |h| h.t),
                    "seed {seed} pixel ({u}, {v})"
                );
                let below = v as f32 + 0.5 - cam.cy;
                match hit.map(|h| h.kind) {
                    Some(HitKind::Ground(s)) if !s.raised() => {
                        let expected = CAMERA_HEIGHT * cam.fy / below;
                        assert!(close(depth, expected, 1e-5), "{depth} vs {expected}");
                        ground += 1;
                    }
                    Some(HitKind::Ground(_)) => {
                        let expected = (CAMERA_HEIGHT - RAISE as f32) * cam.fy / below;
                        assert!(close(depth, expected, 1e-5), "{depth} vs {expected}");
                        raised += 1;
                    }
                    Some(HitKind::Box(i)) => {
                        let expected = ray_box(&scene.boxes[i], o, d).expect("box hit");
                        assert!(close(depth, expected, 1e-4), "{depth} vs {expected}");
                        boxes += 1;
                    }
                    _ => {}
                }
            }
        }
    }
    assert!(
        ground > 500 && raised > 50 && boxes > 300,
        "{ground} {raised} {boxes}"
    );
}

#[test]
fn road_straight_ahead_is_at_ray_plane_depth() {
    // A lead-vehicle scenario whose lead is far: the bottom-centre pixels are road.
    let seed = (0..200)
        .find(|&s| {
            matches!(
                generate_motion(s).scenario,
                Scenario::LeadVehicle { initial_gap, mode: LeadMode::Cruise, .. } if initial_gap > 30.0
            )
        })
        .expect("a far-lead scenario");
    let seq = generate(seed, &opts(None)).unwrap();
    let cam = unidwm::sim::front_camera(H, W);
    let f = &seq.history[3];
    for v in (H / 2 + 8)..H {
        let expected = CAMERA_HEIGHT * cam.fy / (v as f32 + 0.5 - cam.cy);
        let got = f.depth[v * W + W / 2];
        assert!(close(got, expected, 1e-5), "row {v}: {got} vs {expected}");
    }
    // Above the horizon nothing is at ground depth: sky or objects.
    assert!(f.depth[W / 2] == 0.0 || f.depth[W / 2] > 5.0);
}

#[test]
fn point_map_is_depth_times_ray() {
    let seq = generate(1, &opts(None)).unwrap();
    let cam = unidwm::sim::front_camera(H, W);
    let mut sky = 0;
    for f in seq.history.iter().chain([&seq.next]) {
        assert_eq!(
            (f.rgb.len(), f.depth.len(), f.points.len()),
            (H * W * 3, H * W, H * W * 3)
        );
        for v in 0..H {
            for u in 0..W {
                let i = v * W + u;
                let r = cam.ray(u, v);
                let z = f.depth[i];
                sky += usize::from(z == 0.0);
                for (k, rk) in r.iter().enumerate() {
                    assert!(close(f.points[3 * i + k], z * rk, 1e-5));
                }
                assert!((f.points[3 * i + 2] - z).abs() <= 1e-6 * z.max(1.0));
            }
        }
    }
    assert!(sky > 100, "the sky is visible ({sky} pixels)");
}

/// The pipeline's point maps (depth unprojected through the model's camera, placed by the
/// frame's ego pose) follow the same convention as the training targets: the true depth and
/// poses of a sample reproduce its points in the last frame's camera frame.
#[test]
fn unprojected_true_depth_at_true_poses_is_the_training_point_map() {
    let s = unidwm::sim::sample(3, H, W).unwrap();
    let n = HISTORY_FRAMES;
    let mut moved = 0.0f32;
    for i in 0..n {
        let depth = &s.depth[i * H * W..][..H * W];
        let pose = [
            s.history_poses[3 * i],
            s.history_poses[3 * i + 1],
            s.history_poses[3 * i + 2],
        ];
        let points = FRONT_CAMERA.unproject(depth, H, W, pose);
        let truth = &s.points[3 * i * H * W..][..3 * H * W];
        for (j, (p, t)) in points.iter().zip(truth).enumerate() {
            assert!(
                (p - t).abs() <= 1e-3 * (1.0 + t.abs()),
                "frame {i}, value {j}: {p} against {t}"
            );
        }
        moved = moved.max(pose[0].abs());
    }
    assert!(moved > 1.0, "the history frames were taken at other poses");
}

#[test]
fn ego_poses_follow_the_bicycle_model() {
    for seed in 0..40 {
        let m = generate_motion(seed);
        assert_eq!(m.history_poses[3], [0.0, 0.0, 0.0]);
        let poses: Vec<[f32; 3]> = m
            .history_poses
            .iter()
            .copied()
            .chain(m.future_poses)
            .collect();
        for w in poses.windows(2) {
            let (dx, dy) = (w[1][0] - w[0][0], w[1][1] - w[0][1]);
            let dist = dx.hypot(dy);
            let dh = w[1][2] - w[0][2];
            assert!(
                dh.abs() <= dist * MAX_STEER.tan() as f32 / WHEELBASE as f32 + 1e-3,
                "seed {seed}: heading change {dh} over {dist} m"
            );
            assert!(dist < 8.0, "seed {seed}: {dist} m in 0.5 s");
            if dist > 0.5 {
                let dir = dy.atan2(dx);
                let mean = 0.5 * (w[0][2] + w[1][2]);
                assert!(
                    (dir - mean).abs() < 0.03,
                    "seed {seed}: slip {dir} vs {mean}"
                );
            }
        }
        // Displacement over a history interval matches the mean speed.
        for i in 0..3 {
            let (a, b) = (m.history_poses[i], m.history_poses[i + 1]);
            let dist = (b[0] - a[0]).hypot(b[1] - a[1]);
            let mean_v = 0.5 * (m.ego[i].velocity[0] + m.ego[i + 1].velocity[0]);
            assert!(
                (dist - 0.5 * mean_v).abs() < 0.3,
                "seed {seed}: {dist} vs {mean_v}"
            );
            assert_eq!(m.ego[i].velocity[1], 0.0);
        }
    }
}

#[test]
fn turn_commands_turn_the_future() {
    for seed in 0..6 {
        let left = generate_motion_with(seed, Some(DrivingCommand::Left)).unwrap();
        assert_eq!(left.command, DrivingCommand::Left, "seed {seed}");
        let end = left.future_poses[7];
        assert!(
            end[1] > 0.0 && end[2] > 0.5,
            "seed {seed}: left ends at {end:?}"
        );
        let right = generate_motion_with(seed, Some(DrivingCommand::Right)).unwrap();
        assert_eq!(right.command, DrivingCommand::Right, "seed {seed}");
        let end = right.future_poses[7];
        assert!(
            end[1] < 0.0 && end[2] < -0.5,
            "seed {seed}: right ends at {end:?}"
        );
        let straight = generate_motion_with(seed, Some(DrivingCommand::Straight)).unwrap();
        assert_eq!(straight.command, DrivingCommand::Straight);
        assert!(straight.future_poses[7][2].abs() < 0.1);
    }
    // Unforced: Left / Right only for turning intersections.
    for seed in 0..60 {
        let m = generate_motion(seed);
        match m.scenario {
            Scenario::Intersection { turn, .. } if turn != DrivingCommand::Straight => {
                assert!(m.command == turn || m.command == DrivingCommand::Straight)
            }
            _ => assert_eq!(m.command, DrivingCommand::Straight, "seed {seed}"),
        }
    }
}

#[test]
fn scenario_mix_covers_every_kind() {
    let mut counts = [0usize; 3];
    let mut turns = [0usize; 3];
    for seed in 0..90 {
        match generate_motion(seed).scenario {
            Scenario::Intersection { turn, .. } => {
                counts[0] += 1;
                turns[turn as usize] += 1;
            }
            Scenario::Curve { .. } => counts[1] += 1,
            Scenario::LeadVehicle { .. } => counts[2] += 1,
        }
    }
    assert!(counts.iter().all(|&c| c >= 15), "{counts:?}");
    assert!(turns.iter().all(|&c| c >= 4), "{turns:?}");
}

#[test]
fn stopped_lead_makes_the_ego_brake() {
    let mut found = 0;
    for seed in 0..300 {
        let m = generate_motion(seed);
        let stopped = matches!(
            m.scenario,
            Scenario::LeadVehicle {
                mode: LeadMode::Stopped,
                ..
            }
        );
        if !stopped || m.ego[3].velocity[0] < 2.0 {
            continue;
        }
        found += 1;
        let steps: Vec<f32> = std::iter::once([0.0f32; 3])
            .chain(m.future_poses)
            .collect::<Vec<_>>()
            .windows(2)
            .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
            .collect();
        for w in steps.windows(2) {
            assert!(w[1] <= w[0] + 0.05, "seed {seed}: steps {steps:?}");
        }
        assert!(steps[7] < steps[0] - 0.5, "seed {seed}: steps {steps:?}");
        assert!(m.next_speed < m.ego[3].velocity[0], "seed {seed}");
        if found == 3 {
            break;
        }
    }
    assert!(found >= 1, "no stopped-lead scenario with a moving ego");
}

#[test]
fn same_seed_same_bytes() {
    let o = opts(None);
    let a = generate(7, &o).unwrap();
    assert_eq!(a, generate(7, &o).unwrap());
    let b = generate(8, &o).unwrap();
    assert_ne!(a.history[3].rgb, b.history[3].rgb);
    assert_ne!(a.future_poses, b.future_poses);
    // The motion does not depend on the image size.
    let small = generate(
        7,
        &SimOptions {
            height: 8,
            width: 14,
            supersample: 2,
            command: None,
        },
    )
    .unwrap();
    assert_eq!(small.future_poses, a.future_poses);
    assert_eq!(small.ego, a.ego);
    assert_eq!(small.history_poses, a.history_poses);
    assert_eq!(small.command, a.command);
    assert_eq!(small.history[2].cam_to_ref, a.history[2].cam_to_ref);
    let m = generate_motion(7);
    assert_eq!(
        (m.future_poses, m.ego, m.command),
        (a.future_poses, a.ego, a.command)
    );
}

#[test]
fn the_rgb_only_render_is_the_full_renders_image() {
    // Training renders its pictures without depth (`sample`); they must be the pictures that
    // `unidwm sim` serves, supersampled included, for every frame and any command.
    for (seed, command) in [(11, None), (12, Some(DrivingCommand::Left))] {
        let o = SimOptions {
            height: 24,
            width: 40,
            supersample: 2,
            command,
        };
        let full = generate(seed, &o).unwrap();
        let world = World::new(seed, command).unwrap();
        for (f, frame) in full.history.iter().chain([&full.next]).enumerate() {
            assert_eq!(
                world.render_rgb(f, &o).unwrap(),
                frame.to_image(),
                "seed {seed} frame {f}"
            );
        }
    }
}

#[test]
fn last_frame_camera_is_the_mount_and_road_points_lie_on_the_ground() {
    let world = World::new(4, None).unwrap();
    let f = world.render(3, &opts(None)).unwrap();
    assert_eq!(f.cam_to_ref, mount_transform());
    let scene = world.scene(3).unwrap();
    let m = world.cam_to_world(3).unwrap();
    let cam = unidwm::sim::front_camera(H, W);
    let mut n = 0;
    for v in 0..H {
        for u in 0..W {
            let (o, d) = world_ray(&m, &cam, u, v);
            if let Some(HitKind::Ground(s)) = scene.trace(o, d).map(|h| h.kind) {
                let i = v * W + u;
                let p = [f.points[3 * i], f.points[3 * i + 1], f.points[3 * i + 2]];
                let q = transform_point(&f.cam_to_ref, p);
                let z = if s.raised() { RAISE as f32 } else { 0.0 };
                assert!((q[2] - z).abs() < 1e-4 * f.depth[i].max(1.0), "{q:?}");
                assert!(q[0] > 1.5, "ground ahead of the camera");
                n += 1;
            }
        }
    }
    assert!(n > 200);
    // Earlier frames' cameras sit behind the reference ego, at camera height.
    let first = world.render(0, &opts(None)).unwrap();
    assert!(first.cam_to_ref[3] < 1.5 && first.cam_to_ref[11] == CAMERA_HEIGHT);
}

#[test]
fn invalid_options_are_errors() {
    let bad = [
        SimOptions {
            height: 0,
            ..SimOptions::default()
        },
        SimOptions {
            width: 0,
            ..SimOptions::default()
        },
        SimOptions {
            supersample: 0,
            ..SimOptions::default()
        },
        SimOptions {
            command: Some(DrivingCommand::Unknown),
            ..SimOptions::default()
        },
    ];
    for o in bad {
        assert!(generate(0, &o).is_err(), "{o:?}");
    }
    let d = SimOptions::default();
    assert_eq!(
        (d.height, d.width, d.supersample, d.command),
        (64, 112, 2, None)
    );
}

/// Timings (run with `--ignored --nocapture`; dev-profile numbers are far slower than release).
#[test]
#[ignore]
fn print_render_timings() {
    let t = std::time::Instant::now();
    for seed in 0..20 {
        generate_motion(seed);
    }
    println!(
        "generate_motion: {:.2} ms",
        t.elapsed().as_secs_f64() * 1e3 / 20.0
    );
    let t = std::time::Instant::now();
    let world = World::new(1, None).unwrap();
    println!("World::new: {:.2} ms", t.elapsed().as_secs_f64() * 1e3);
    for (h, w, ss) in [(64, 112, 2), (64, 112, 1), (128, 224, 2), (224, 384, 1)] {
        let o = SimOptions {
            height: h,
            width: w,
            supersample: ss,
            command: None,
        };
        world.render(3, &o).unwrap();
        let n = 5;
        let t = std::time::Instant::now();
        for _ in 0..n {
            world.render(3, &o).unwrap();
        }
        println!(
            "render {h}x{w} ss{ss}: {:.2} ms/frame",
            t.elapsed().as_secs_f64() * 1e3 / n as f64
        );
    }
}

#[test]
fn cli_writes_a_sequence_folder_the_server_accepts() {
    use unidwm::domain::EgoInput;
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("seq");
    let run = |args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_unidwm"))
            .arg("sim")
            .args(args)
            .output()
            .unwrap()
    };
    let o = run(&[
        "--seed",
        "3",
        "--command",
        "left",
        "--size",
        "16x28",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(String::from_utf8_lossy(&o.stdout).lines().count(), 1);
    for name in ["frame0.png", "frame3.png", "next.png"] {
        let img = image::open(out.join(name)).unwrap();
        assert_eq!((img.width(), img.height()), (28, 16));
    }
    for name in ["depth0.npy", "depth3.npy", "next_depth.npy"] {
        let bytes = std::fs::read(out.join(name)).unwrap();
        assert!(bytes.starts_with(b"\x93NUMPY\x01\x00"));
        let header = String::from_utf8_lossy(&bytes[10..128]).to_string();
        assert!(
            header.contains("'<f4'") && header.contains("(16, 28)"),
            "{header}"
        );
        assert_eq!(bytes.len() % 64, (16 * 28 * 4) % 64);
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("sequence.json")).unwrap()).unwrap();
    assert_eq!(json["seed"], 3);
    assert_eq!(json["command"], "left");
    let command: DrivingCommand = serde_json::from_value(json["command"].clone()).unwrap();
    assert_eq!(command, DrivingCommand::Left);
    match unidwm::request::parse_ego_json(&json["ego"].to_string()).unwrap() {
        EgoInput::PerFrame(v) => assert_eq!(v.len(), 4),
        other => panic!("{other:?}"),
    }
    assert_eq!(json["future_poses"].as_array().unwrap().len(), 8);
    assert_eq!(json["frames"][3], "frame3.png");
    let seq = generate(
        3,
        &SimOptions {
            height: 16,
            width: 28,
            supersample: 2,
            command: Some(DrivingCommand::Left),
        },
    )
    .unwrap();
    assert_eq!(
        json["future_poses"][7][0].as_f64().unwrap() as f32,
        seq.future_poses[7][0]
    );

    // Errors are one line, no panic.
    for args in [
        vec!["--size", "0x28", "--out", out.to_str().unwrap()],
        vec!["--size", "big", "--out", out.to_str().unwrap()],
        vec!["--command", "up", "--out", out.to_str().unwrap()],
        vec!["--out", out.join("frame0.png").to_str().unwrap()],
    ] {
        let o = run(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?}");
        assert!(
            err.starts_with("error: ") && err.trim().lines().count() == 1,
            "{args:?}: {err}"
        );
    }
}
