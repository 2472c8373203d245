//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{Device, Tensor};

/// The `tests/fixtures` folder.
pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests")
        .join("fixtures")
}

/// Every tensor of the safetensors file at `path`, on the CPU.
pub fn load_tensors(path: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

pub use unidwm_kernels::testing::max_abs_diff;

/// The largest absolute value of `a` (its largest difference from zero).
pub fn max_abs(a: &Tensor) -> f32 {
    max_abs_diff(a, &a.zeros_like().unwrap())
}

/// Output of one run of the `unidwm` binary.
pub struct Run {
    pub code: Option<i32>,
    pub stdout: String,
    pub stderr: String,
}

/// Runs the `unidwm` binary with `args` to completion.
pub fn unidwm(args: &[&str]) -> Run {
    run(Command::new(env!("CARGO_BIN_EXE_unidwm")).args(args))
}

/// Runs a prepared command (the `unidwm` binary with its arguments and environment) to
/// completion.
pub fn run(command: &mut Command) -> Run {
    let out = command.output().expect("run unidwm");
    Run {
        code: out.status.code(),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

/// Asserts a failed run printed one error line containing every one of `needles`.
pub fn assert_clean_failure(run: &Run, needles: &[&str]) {
    assert_ne!(
        run.code,
        Some(0),
        "expected failure, stderr: {}",
        run.stderr
    );
    assert!(run.code.is_some(), "killed by a signal: {}", run.stderr);
    assert!(!run.stderr.contains("panicked"), "panic: {}", run.stderr);
    assert!(
        !run.stderr.contains("backtrace"),
        "backtrace: {}",
        run.stderr
    );
    let lines: Vec<&str> = run
        .stderr
        .lines()
        .filter(|l| !l.trim().is_empty())
        .collect();
    assert_eq!(lines.len(), 1, "expected one line, got: {}", run.stderr);
    for n in needles {
        assert!(lines[0].contains(n), "`{n}` not in: {}", lines[0]);
    }
}
pub mod accuracy;
