//! Replays the committed fuzz corpora (`fuzz/corpus/TARGET/`, minimised by `cargo fuzz cmin`,
//! and the hand-made `fuzz/seeds/TARGET/`) through the entry points the `cargo fuzz` targets
//! wrap, on stable: none may panic (a panic fails the test) or abort (the test binary dies).

use std::path::Path;

use unidwm::server::fuzzing;

fn replay(target: &str, run: fn(&[u8])) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    let mut count = 0;
    for dir in ["corpus", "seeds"] {
        let dir = root.join(dir).join(target);
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for entry in entries {
            let path = entry.unwrap().path();
            let data = std::fs::read(&path).unwrap();
            let result = std::panic::catch_unwind(|| run(&data));
            assert!(result.is_ok(), "{target}: {} panicked", path.display());
            count += 1;
        }
    }
    assert!(count > 0, "{target}: no corpus under {}", root.display());
}

#[test]
fn oip_rest_corpus() {
    replay("oip_rest", fuzzing::oip_rest);
}

#[test]
fn oip_grpc_corpus() {
    replay("oip_grpc", fuzzing::oip_grpc);
}

#[test]
fn task_body_corpus() {
    replay("task_body", fuzzing::task_body);
}

#[test]
fn ego_corpus() {
    replay("ego", fuzzing::ego);
}

#[test]
fn image_corpus() {
    replay("image", fuzzing::image);
}
