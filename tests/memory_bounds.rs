//! A request's memory is bounded by what it carries, counted by a global allocator (the tests
//! of this file take turns, so none counts another's allocations):
//! - its frames follow the model's input size, not the camera's pixels: they are decoded and
//!   resized one at a time as they are validated (on the server's blocking pool), so a request
//!   holds model-size frames and at most one full-size image at once, and the engine never
//!   sees a full-size frame;
//! - an OIP REST body's JSON tensor data is read into compact lists, less than its text.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use image::RgbImage;
use unidwm::embedded::embedded_model;
use unidwm::pipeline::Pipeline;
use unidwm::request::{validate, PlanRequest, RawFrame, RawRequest};

struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: forwarded as given.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let live = LIVE.fetch_add(layout.size(), Ordering::SeqCst) + layout.size();
            PEAK.fetch_max(live, Ordering::SeqCst);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded as given.
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::SeqCst);
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// Held by each test while it counts.
static TURN: Mutex<()> = Mutex::new(());

/// Bytes allocated at the peak of `f` beyond what was live before it.
fn peak_of<T>(f: impl FnOnce() -> T) -> (T, usize) {
    let base = LIVE.load(Ordering::SeqCst);
    PEAK.store(base, Ordering::SeqCst);
    let out = f();
    (out, PEAK.load(Ordering::SeqCst) - base)
}

fn png(width: u32, height: u32, shift: u32) -> Vec<u8> {
    // Smooth gradients with edges: compresses well, so the encoded file is small.
    let image = RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([(x / 16 + shift) as u8, (y / 16) as u8, ((x ^ y) / 64) as u8])
    });
    unidwm::export::png_bytes(&image).unwrap()
}

#[test]
fn a_requests_memory_follows_the_model_size_not_the_cameras_pixels() {
    let _turn = TURN.lock().unwrap_or_else(|e| e.into_inner());
    let pipeline = Pipeline::new(
        embedded_model(&candle_core::Device::Cpu, unidwm::precision::Compute::F32).unwrap(),
    );
    let limits = pipeline.limits();
    let (width, height) = (4096u32, 3072u32);
    let full_frame = (width * height * 3) as usize;
    let frames: Vec<Vec<u8>> = (0..limits.history_frames as u32)
        .map(|i| png(width, height, i))
        .collect();
    let encoded: usize = frames.iter().map(Vec::len).sum();
    let raw = RawRequest {
        frames: frames
            .into_iter()
            .enumerate()
            .map(|(i, bytes)| RawFrame::Encoded {
                name: format!("frame{i}.png"),
                bytes,
            })
            .collect(),
        ..Default::default()
    };

    // Validation (the blocking pool's part): one full-size image at a time, not all of them.
    let (request, validating) = peak_of(|| validate::<PlanRequest>(raw, &limits).unwrap());
    let (h, w) = limits.input_size;
    for f in request.history.frames() {
        assert_eq!((f.size(), f.source_size()), ((h, w), (width, height)));
        assert_eq!(f.pixels().len(), 3 * h * w);
    }
    // Counted from before the encoded files were handed over, so they are not in the peak.
    assert!(
        validating < full_frame + full_frame / 4,
        "validating {} frames of {width}x{height} peaked at {validating} bytes; one decoded \
         frame is {full_frame} bytes ({encoded} bytes encoded)",
        limits.history_frames
    );

    // The engine's part reads model-size frames only: a plan costs what it costs on frames
    // that arrive at the model's size (after a first plan has paid the first-call costs).
    let small = RawRequest {
        frames: (0..limits.history_frames as u32)
            .map(|i| RawFrame::Encoded {
                name: format!("small{i}.png"),
                bytes: png(w as u32, h as u32, i),
            })
            .collect(),
        ..Default::default()
    };
    let small: PlanRequest = validate(small, &limits).unwrap();
    // Planned on one kernel thread: with two, the peak depends on which pieces of work the
    // threads happen to hold at once (CI saw 9.2 MB and 10.1 MB for the same request), and
    // the kernels' per-thread scratch on whether a thread has run that work before. What
    // this test weighs is the frames the engine reads, which no thread count changes.
    let one_thread = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let (planning_small, planning) = one_thread.install(|| {
        for _ in 0..2 {
            pipeline.plan(&small).unwrap();
            assert!(!pipeline.plan(&request).unwrap().trajectory.poses.is_empty());
        }
        let peak = |request: &PlanRequest| peak_of(|| pipeline.plan(request).unwrap()).1;
        (peak(&small), peak(&request))
    });
    assert!(
        planning <= planning_small + planning_small / 20 + (64 << 10),
        "planning on {width}x{height} frames peaked at {planning} bytes, on {w}x{h} frames at \
         {planning_small} bytes"
    );
    eprintln!(
        "validate peak {validating} B, plan peak {planning} B ({planning_small} B on model-size \
         frames), one decoded frame {full_frame} B"
    );
}

#[test]
fn oip_json_tensor_data_costs_less_than_its_text() {
    let _turn = TURN.lock().unwrap_or_else(|e| e.into_inner());
    // A 1000 x 1000 frame as JSON numbers (about 11 MB of text, under the 16 MiB default).
    let (h, w) = (1000, 1000);
    let numbers: Vec<String> = (0..h * w * 3)
        .map(|i| ((i * 7) % 256).to_string())
        .collect();
    let body = format!(
        r#"{{"inputs": [{{"name": "FRAMES", "datatype": "UINT8", "shape": [1, 1, {h}, {w}, 3],
            "data": [{}]}}], "parameters": {{"task": "plan"}}}}"#,
        numbers.join(",")
    );
    drop(numbers);
    // The fuzz entry point parses the body as the handler does, then maps and validates its
    // items; a first byte of 0 sends no binary-extension header.
    let mut input = vec![0u8];
    input.extend_from_slice(body.as_bytes());
    drop(body);
    let (checked, parsing) = peak_of(|| unidwm::server::fuzzing::oip_rest_request(&input));
    checked.expect("a valid plan request");
    let text = input.len();
    assert!(
        parsing < text,
        "parsing and validating {text} bytes of JSON peaked at {parsing} bytes"
    );
    eprintln!("oip json: {text} bytes of text, peak {parsing} B");
}

/// Histogram samples that nobody scrapes are folded into their buckets by the server's upkeep
/// thread, so a server's metrics do not grow with the requests it answers; without it they
/// do (the control), since the recorder keeps every sample until it renders them.
#[test]
fn unscraped_histograms_do_not_grow_with_their_samples() {
    use metrics_exporter_prometheus::PrometheusBuilder;
    use std::time::Duration;
    let _turn = TURN.lock().unwrap_or_else(|e| e.into_inner());
    const CHUNKS: usize = 20;
    const SAMPLES: usize = 20_000;
    let growth = |upkeep: bool| {
        let recorder = PrometheusBuilder::new()
            .set_buckets(&[0.01, 0.1, 1.0])
            .unwrap()
            .build_recorder();
        let interval = Duration::from_millis(20);
        if upkeep {
            unidwm::server::telemetry::keep_up(recorder.handle(), interval);
        }
        let histogram = metrics::with_local_recorder(&recorder, || {
            metrics::histogram!(unidwm::server::telemetry::REQUEST_SECONDS)
        });
        // Warm up the buckets and the thread, then count what the samples leave behind.
        histogram.record(0.05);
        std::thread::sleep(interval * 3);
        let base = LIVE.load(Ordering::SeqCst);
        for _ in 0..CHUNKS {
            for i in 0..SAMPLES {
                histogram.record((i % 100) as f64 / 100.0);
            }
            std::thread::sleep(interval * 3);
        }
        let left = || LIVE.load(Ordering::SeqCst).saturating_sub(base);
        // On a busy machine the upkeep thread may run late: give it up to 2 s to catch up
        // (the control never does).
        for _ in 0..100 {
            if !upkeep || left() < 16 * SAMPLES {
                break;
            }
            std::thread::sleep(interval);
        }
        left()
    };
    let kept = growth(false);
    let folded = growth(true);
    let samples = CHUNKS * SAMPLES;
    // A kept sample is an f64 and an Instant: at least 16 bytes each.
    assert!(
        kept >= 16 * samples,
        "control: {kept} bytes for {samples} samples"
    );
    assert!(
        folded < kept / 20,
        "{folded} bytes left by {samples} samples with upkeep (without: {kept})"
    );
}
