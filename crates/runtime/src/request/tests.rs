//! The request contract's unit tests: every check, its field and its message.
use super::*;

const LIMITS: ModelLimits = ModelLimits {
    history_frames: 4,
    input_size: (4, 8),
    max_image_pixels: 64,
    max_answer_pixels: 64,
};

fn frame(w: u32, h: u32) -> RawFrame {
    RawFrame::Decoded(RgbImage::new(w, h))
}

fn raw(frames: Vec<RawFrame>) -> RawRequest {
    RawRequest {
        frames,
        ..Default::default()
    }
}

#[test]
fn maps_are_answered_at_the_frames_size_up_to_the_pixel_budget() {
    let limits = ModelLimits {
        max_image_pixels: 1 << 20,
        max_answer_pixels: 32 * 16,
        ..LIMITS
    };
    // 32 x 16 is the budget: answered at it, four times the 8 x 4 working size a side.
    let r: ReconstructRequest = validate(raw(vec![frame(32, 16)]), &limits).unwrap();
    assert_eq!(r.history.answer_size().unwrap(), (16, 32));
    // One column more is refused for maps, with the budget said; a plan takes it.
    for kind in ["reconstruct", "predict"] {
        let request = raw(vec![frame(33, 16)]);
        let e = match kind {
            "reconstruct" => validate::<ReconstructRequest>(request, &limits).unwrap_err(),
            _ => validate::<PredictRequest>(request, &limits).unwrap_err(),
        };
        assert_eq!(
            (e.refusal, e.field.as_str()),
            (Refusal::Unacceptable, "frames"),
            "{kind}"
        );
        assert!(
            e.message.contains("33x16") && e.message.contains("512 pixels"),
            "{}",
            e.message
        );
    }
    let plan: PlanRequest = validate(raw(vec![frame(33, 16)]), &limits).unwrap();
    assert!(plan.history.answer_size().is_err());
    // The budget is the answer's: two frames of half the pixels, or a horizon of two; frames
    // of the working size are answered whatever the budget.
    let tiny = ModelLimits {
        max_answer_pixels: 1,
        ..limits
    };
    let mut r = raw(vec![frame(8, 4), frame(8, 4)]);
    r.options.horizon = Some(RawNumber::Int(16));
    let p: PredictRequest = validate(r, &tiny).unwrap();
    assert_eq!(p.history.answer_size_for(16).unwrap(), (4, 8));
    let r: ReconstructRequest = validate(raw(vec![frame(16, 16), frame(16, 16)]), &limits).unwrap();
    assert_eq!(r.history.answer_size().unwrap(), (16, 16));
    let e = validate::<ReconstructRequest>(raw(vec![frame(17, 16), frame(17, 16)]), &limits)
        .unwrap_err();
    assert!(e.message.contains("2 frame(s) of 17x16"), "{}", e.message);
    let mut r = raw(vec![frame(32, 16)]);
    r.options.horizon = Some(RawNumber::Int(2));
    let e = validate::<PredictRequest>(r, &limits).unwrap_err();
    assert!(e.message.contains("2 frame(s) of 32x16"), "{}", e.message);
}

#[test]
fn a_plan_takes_steps_and_seed_and_predict_a_horizon() {
    let mut r = raw(vec![frame(8, 4), frame(8, 4)]);
    r.options.steps = Some(RawNumber::Text("3".into()));
    r.options.seed = Some(RawNumber::Unsigned(7));
    let plan: PlanRequest = validate(r, &LIMITS).unwrap();
    assert_eq!((plan.sampling.steps(), plan.sampling.seed()), (Some(3), 7));
    assert_eq!(plan.history.ego().len(), 2);
    let mut r = raw(vec![frame(8, 4)]);
    r.options.horizon = Some(RawNumber::Int(2));
    let p: PredictRequest = validate(r, &LIMITS).unwrap();
    assert_eq!(p.horizon(), 2);
}

/// A predict draws its frames from its newest frame unless it asks for `decoded`; only then
/// does the request keep that frame at its full size, and no other task keeps one.
#[test]
fn a_predict_keeps_its_newest_frame_to_draw_from_unless_it_renders_decoded() {
    let newest = RgbImage::from_pixel(8, 4, image::Rgb([9, 8, 7]));
    let two = || raw(vec![frame(8, 4), RawFrame::Decoded(newest.clone())]);
    let p: PredictRequest = validate(two(), &LIMITS).unwrap();
    assert_eq!(p.render, FrameRender::Reprojected);
    assert_eq!(p.history.last_image().map(|i| &**i), Some(&newest));
    for name in ["decoded", " Decoded "] {
        let mut r = two();
        r.options.render = Some(name.into());
        let p: PredictRequest = validate(r, &LIMITS).unwrap();
        assert_eq!(p.render, FrameRender::Decoded, "{name}");
        assert!(p.history.last_image().is_none(), "{name}");
    }
    let plan: PlanRequest = validate(two(), &LIMITS).unwrap();
    assert!(plan.history.last_image().is_none());
    let mut r = two();
    r.options.render = Some("sharp".into());
    let e = validate::<PredictRequest>(r, &LIMITS).unwrap_err();
    assert_eq!(
        (e.field.as_str(), e.refusal),
        ("render", Refusal::Malformed)
    );
    assert!(
        e.message.contains("`sharp` is not reprojected or decoded"),
        "{e}"
    );
    let mut r = two();
    r.options.render = Some("decoded".into());
    let e = validate::<PlanRequest>(r, &LIMITS).unwrap_err();
    assert_eq!(e.field, "render");
    assert!(e.message.contains("plan takes no `render` option"), "{e}");
}

#[test]
fn each_problem_names_its_field_and_refusal() {
    let check = |task, r: RawRequest, field: &str, refusal| {
        let e = match task {
            TaskKind::Plan => validate::<PlanRequest>(r, &LIMITS).err(),
            TaskKind::Reconstruct => validate::<ReconstructRequest>(r, &LIMITS).err(),
            TaskKind::Predict => validate::<PredictRequest>(r, &LIMITS).err(),
            TaskKind::SessionFrame => validate::<SessionFrameRequest>(r, &LIMITS).err(),
        }
        .expect("refused");
        assert_eq!((e.field.as_str(), e.refusal), (field, refusal), "{e}");
    };
    use Refusal::*;
    check(TaskKind::Plan, raw(vec![]), "frames", Unacceptable);
    check(
        TaskKind::Plan,
        raw((0..5).map(|_| frame(2, 2)).collect()),
        "frames",
        Unacceptable,
    );
    check(
        TaskKind::Plan,
        raw(vec![frame(2, 2), frame(3, 2)]),
        "frames",
        Unacceptable,
    );
    let mut r = raw(vec![frame(2, 2)]);
    r.options.horizon = Some(RawNumber::Int(2));
    check(TaskKind::Plan, r, "horizon", Malformed);
    let mut r = raw(vec![frame(2, 2)]);
    r.options.steps = Some(RawNumber::Int(0));
    check(TaskKind::Plan, r, "steps", Unacceptable);
    let mut r = raw(vec![frame(2, 2)]);
    r.options.seed = Some(RawNumber::Int(-1));
    check(TaskKind::Plan, r, "seed", Malformed);
    let mut r = raw(vec![frame(2, 2)]);
    r.options.horizon = Some(RawNumber::Unsigned(MAX_HORIZON as u64 + 1));
    check(TaskKind::Predict, r, "horizon", Unacceptable);
    let mut r = raw(vec![frame(2, 2)]);
    r.command = Some("sideways".into());
    check(TaskKind::Plan, r, "command", Malformed);
    let mut r = raw(vec![frame(2, 2), frame(2, 2)]);
    r.ego = RawEgo::Json(r#"[{"velocity":[1,0]}]"#.into());
    check(TaskKind::Plan, r, "ego", Unacceptable);
    let mut r = raw(vec![frame(2, 2)]);
    r.ego = RawEgo::Json("{not json".into());
    check(TaskKind::Plan, r, "ego", Malformed);
    let mut r = raw(vec![frame(2, 2)]);
    r.ego = RawEgo::Given(EgoInput::One(EgoStatus::from_values([
        f32::NAN,
        0.0,
        0.0,
        0.0,
    ])));
    check(TaskKind::Plan, r, "ego", Unacceptable);
    let r = raw(vec![RawFrame::Encoded {
        name: "frame 0".into(),
        bytes: b"not an image".to_vec(),
    }]);
    check(TaskKind::Plan, r, "frame", Malformed);
}

#[test]
fn a_frame_over_the_pixel_limit_is_refused_before_decoding() {
    // A PNG header that declares 60000 x 60000 pixels and holds no image data.
    let mut ihdr = b"IHDR".to_vec();
    ihdr.extend_from_slice(&60_000u32.to_be_bytes());
    ihdr.extend_from_slice(&60_000u32.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    let mut png = b"\x89PNG\r\n\x1a\n\0\0\0\r".to_vec();
    png.extend_from_slice(&ihdr);
    png.extend_from_slice(&crate::export::crc32(&ihdr).to_be_bytes());
    // The decoder reads up to the first image data chunk: an empty one, then the end.
    for chunk in [b"IDAT", b"IEND"] {
        png.extend_from_slice(&[0, 0, 0, 0]);
        png.extend_from_slice(chunk);
        png.extend_from_slice(&crate::export::crc32(chunk).to_be_bytes());
    }
    let r = raw(vec![RawFrame::Encoded {
        name: "bomb.png".into(),
        bytes: png,
    }]);
    let e = validate::<PlanRequest>(r, &LIMITS).unwrap_err();
    assert_eq!(
        (e.field.as_str(), e.refusal),
        ("frame", Refusal::Unacceptable),
        "{}",
        e.message
    );
    assert!(e.message.contains("60000x60000"), "{}", e.message);
    let e = validate::<PlanRequest>(raw(vec![frame(9, 8)]), &LIMITS).unwrap_err();
    assert_eq!(e.field, "frame");
    assert!(validate::<PlanRequest>(raw(vec![frame(8, 8)]), &LIMITS).is_ok());
}

#[test]
fn null_or_empty_ego_means_absent_and_long_input_is_quoted_short() {
    let mut r = raw(vec![frame(2, 2)]);
    r.ego = RawEgo::Json("null".into());
    let req: ReconstructRequest = validate(r, &LIMITS).unwrap();
    assert_eq!(req.history.ego(), &[EgoStatus::default()]);
    let mut r = raw(vec![frame(2, 2)]);
    r.command = Some("x".repeat(1 << 20));
    let e = validate::<PlanRequest>(r, &LIMITS).unwrap_err();
    assert!(e.message.len() < 200, "{}", e.message.len());
}
