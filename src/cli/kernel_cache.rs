//! `auto`'s measurements, kept per machine. The first process on a machine times the candidate
//! kernels on the model's GEMM shapes ([`measure_in_turns`], about a second) and writes what it
//! measured to a cache file; later processes read it. So every process on the machine makes the
//! same choice (a served model, an eval and a benchmark run the same kernels: timed anew in each,
//! near-ties went either way and closed-loop episodes followed them) and starts sooner.
//!
//! An entry holds for one CPU (brand, signature, the features the kernels use), thread count,
//! binary (its size and modification time: a rebuild times afresh), set of paths and set of
//! shapes; anything else is timed and added. Only the timings are kept: the self-check runs in
//! every process. Delete the file to time again; `--kernel-cache off` never reads or writes one.

use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use serde_json::{json, Value};

use unidwm::embedded::cache_root;

use unidwm_kernels::precision::Compute;
use unidwm_kernels::selection::{cpu_info, measure_in_turns, Candidate, GemmShape};

/// Entries kept in the file, newest first: enough for every model and command on a machine
/// across a few rebuilds.
const MAX_ENTRIES: usize = 32;

/// Where `auto`'s timings are kept, if anywhere.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum KernelCache {
    Off,
    File(PathBuf),
}

impl KernelCache {
    /// From `--kernel-cache`: `off`, a file, or (absent) `kernels.json` in unidwm's cache
    /// directory ([`cache_root`]: `$UNIDWM_CACHE_DIR`, else `$XDG_CACHE_HOME/unidwm`, else
    /// `~/.cache/unidwm`).
    pub fn from_flag(flag: Option<&str>) -> Self {
        match flag {
            Some("off") => Self::Off,
            Some(path) => Self::File(PathBuf::from(path)),
            None => Self::File(cache_root().join("kernels.json")),
        }
    }

    /// The candidates for `paths` on `shapes`: read from the cache when it holds this
    /// machine's, else timed and written to it. Returns the file they were read from, if they
    /// were.
    pub fn candidates(
        &self,
        paths: &[Compute],
        shapes: &[GemmShape],
    ) -> (Vec<Candidate>, Option<PathBuf>) {
        self.candidates_with(paths, shapes, measure_in_turns)
    }

    fn candidates_with(
        &self,
        paths: &[Compute],
        shapes: &[GemmShape],
        measure: impl FnOnce(&[Compute], &[GemmShape]) -> Vec<Candidate>,
    ) -> (Vec<Candidate>, Option<PathBuf>) {
        let Self::File(file) = self else {
            return (measure(paths, shapes), None);
        };
        let key = entry_key(paths, shapes);
        let mut entries = read_entries(file);
        if let Some(found) = entries
            .iter()
            .find(|e| e["key"] == key)
            .and_then(|e| cached_candidates(e, paths))
        {
            return (found, Some(file.clone()));
        }
        let measured = measure(paths, shapes);
        entries.retain(|e| e["key"] != key);
        entries.insert(0, entry(key, &measured));
        entries.truncate(MAX_ENTRIES);
        if let Err(why) = write_entries(file, &entries) {
            tracing::warn!(
                file = %file.display(),
                "the kernel timings could not be cached ({why}): the next process times them again"
            );
        }
        (measured, None)
    }
}

/// What an entry must match: the machine, the binary and the question asked of it.
fn entry_key(paths: &[Compute], shapes: &[GemmShape]) -> Value {
    let cpu = cpu_info();
    let binary = std::env::current_exe()
        .and_then(std::fs::metadata)
        .map(|m| {
            let modified = m
                .modified()
                .ok()
                .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_nanos());
            format!("{} bytes, modified {modified}", m.len())
        })
        .unwrap_or_default();
    json!({
        "cpu": cpu.model,
        "signature": cpu.signature,
        "features": cpu.features,
        "threads": rayon::current_num_threads(),
        "binary": binary,
        "paths": paths.iter().map(|p| p.kernel_name()).collect::<Vec<_>>(),
        "shapes": shapes.iter().map(|s| [s.m, s.k, s.n]).collect::<Vec<_>>(),
    })
}

fn entry(key: Value, candidates: &[Candidate]) -> Value {
    let measured = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    json!({
        "key": key,
        "measured_unix_s": measured,
        "candidates": candidates
            .iter()
            .map(|c| json!({"kernel": c.compute.kernel_name(), "gflops": c.gflops}))
            .collect::<Vec<_>>(),
    })
}

/// An entry's candidates, in `paths`' order; `None` unless it holds a finite speed for
/// every path.
fn cached_candidates(entry: &Value, paths: &[Compute]) -> Option<Vec<Candidate>> {
    let listed = entry["candidates"].as_array()?;
    paths
        .iter()
        .map(|&compute| {
            let gflops = listed
                .iter()
                .find(|c| c["kernel"] == compute.kernel_name())?["gflops"]
                .as_f64()
                .filter(|g| g.is_finite() && *g >= 0.0)?;
            Some(Candidate { compute, gflops })
        })
        .collect()
}

/// The file's entries; none when it is absent or unreadable (then it is rewritten whole).
fn read_entries(file: &Path) -> Vec<Value> {
    std::fs::read(file)
        .ok()
        .and_then(|bytes| serde_json::from_slice::<Value>(&bytes).ok())
        .and_then(|v| v["entries"].as_array().cloned())
        .unwrap_or_default()
}

/// Writes the entries through a file beside `file`, renamed over it, so a process that reads
/// while another writes sees one whole file or the other.
fn write_entries(file: &Path, entries: &[Value]) -> std::io::Result<()> {
    if let Some(dir) = file.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    let mut partial = file.as_os_str().to_owned();
    partial.push(format!(".{}.partial", std::process::id()));
    let partial = PathBuf::from(partial);
    let text = serde_json::to_vec_pretty(&json!({ "entries": entries }))?;
    std::fs::write(&partial, text)?;
    std::fs::rename(&partial, file)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::Cell;

    const SHAPES: [GemmShape; 2] = [
        GemmShape { m: 8, k: 16, n: 32 },
        GemmShape { m: 4, k: 64, n: 8 },
    ];

    fn fake(speed: f64) -> impl Fn(&[Compute], &[GemmShape]) -> Vec<Candidate> {
        move |paths, _| {
            paths
                .iter()
                .enumerate()
                .map(|(i, &compute)| Candidate {
                    compute,
                    gflops: speed + i as f64,
                })
                .collect()
        }
    }

    /// The first call times and writes; the next reads the same numbers without timing; other
    /// shapes are timed and kept beside them; `off` always times and writes nothing.
    #[test]
    fn timings_are_measured_once_per_question_and_then_read() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("sub").join("kernels.json");
        let cache = KernelCache::File(file.clone());
        let paths = [Compute::F32];
        let timed = Cell::new(0);
        let counted = |speed: f64| {
            let timed = &timed;
            move |p: &[Compute], s: &[GemmShape]| {
                timed.set(timed.get() + 1);
                fake(speed)(p, s)
            }
        };
        let (first, from) = cache.candidates_with(&paths, &SHAPES, counted(10.0));
        assert_eq!((timed.get(), from), (1, None));
        let (again, from) = cache.candidates_with(&paths, &SHAPES, counted(99.0));
        assert_eq!(timed.get(), 1, "read, not timed");
        assert_eq!(from.as_deref(), Some(file.as_path()));
        assert_eq!(again, first);

        let (other, _) = cache.candidates_with(&paths, &SHAPES[..1], counted(50.0));
        assert_eq!((timed.get(), other[0].gflops), (2, 50.0));
        assert_eq!(read_entries(&file).len(), 2);
        let (same, _) = cache.candidates_with(&paths, &SHAPES, counted(99.0));
        assert_eq!((timed.get(), same), (2, first));

        let (_, from) = KernelCache::Off.candidates_with(&paths, &SHAPES, counted(1.0));
        assert_eq!((timed.get(), from), (3, None));
    }

    /// A file that is not the cache's (or an entry missing a path) is timed over and
    /// rewritten, never an error.
    #[test]
    fn a_damaged_cache_is_timed_over() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("kernels.json");
        std::fs::write(&file, b"{ not json").unwrap();
        let cache = KernelCache::File(file.clone());
        let (got, from) = cache.candidates_with(&[Compute::F32], &SHAPES, fake(7.0));
        assert_eq!((got[0].gflops, from), (7.0, None));
        assert_eq!(read_entries(&file).len(), 1);

        let mut entries = read_entries(&file);
        entries[0]["candidates"] = json!([{"kernel": "f32", "gflops": "fast"}]);
        write_entries(&file, &entries).unwrap();
        let (got, from) = cache.candidates_with(&[Compute::F32], &SHAPES, fake(8.0));
        assert_eq!((got[0].gflops, from), (8.0, None));
    }

    #[test]
    fn the_flag_names_a_file_or_turns_the_cache_off() {
        assert_eq!(KernelCache::from_flag(Some("off")), KernelCache::Off);
        assert_eq!(
            KernelCache::from_flag(Some("/x/k.json")),
            KernelCache::File(PathBuf::from("/x/k.json"))
        );
    }
}
