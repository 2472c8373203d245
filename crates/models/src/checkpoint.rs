//! Strict safetensors loading.
//!
//! Models are built from a [`VarBuilder`] as in candle-transformers. The backend here records
//! every tensor the model asks for; a missing or mis-shaped tensor does not abort the build but
//! is noted (a zero tensor of the expected shape stands in), so that [`Checkpoint::finish`] can
//! report every problem, unused tensors included, in one error.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use candle_core::safetensors::MmapedSafetensors;
use candle_core::Result as CResult;
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::Init;
use candle_nn::VarBuilder;

use unidwm_core::error::{Error, Result};

#[derive(Default)]
struct Audit {
    requested: Vec<String>,
    problems: Vec<String>,
}

struct StrictBackend {
    tensors: MmapedSafetensors,
    shapes: BTreeMap<String, Vec<usize>>,
    audit: Arc<Mutex<Audit>>,
}

impl StrictBackend {
    fn note(&self, name: &str, problem: Option<String>) {
        let mut audit = self.audit.lock().expect("checkpoint audit lock");
        audit.requested.push(name.to_string());
        if let Some(p) = problem {
            audit.problems.push(p);
        }
    }
}

impl SimpleBackend for StrictBackend {
    fn get(&self, s: Shape, name: &str, _: Init, dtype: DType, dev: &Device) -> CResult<Tensor> {
        match self.shapes.get(name) {
            None => {
                self.note(
                    name,
                    Some(format!("missing tensor `{name}` {:?}", s.dims())),
                );
                Tensor::zeros(s, dtype, dev)
            }
            Some(found) if found.as_slice() != s.dims() => {
                self.note(
                    name,
                    Some(format!(
                        "tensor `{name}` has shape {found:?}, expected {:?}",
                        s.dims()
                    )),
                );
                Tensor::zeros(s, dtype, dev)
            }
            Some(_) => {
                self.note(name, None);
                self.tensors.load(name, dev)?.to_dtype(dtype)
            }
        }
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> CResult<Tensor> {
        self.note(name, None);
        self.tensors.load(name, dev)?.to_dtype(dtype)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.shapes.contains_key(name)
    }
}

/// An opened safetensors checkpoint (one or several files) and the audit of what was read.
pub struct Checkpoint {
    label: PathBuf,
    shapes: BTreeMap<String, Vec<usize>>,
    audit: Arc<Mutex<Audit>>,
    backend: Option<StrictBackend>,
}

impl Checkpoint {
    /// Memory-maps the given safetensors files. `label` names the checkpoint in errors.
    pub fn open(files: &[PathBuf], label: impl AsRef<Path>) -> Result<Self> {
        let label = label.as_ref().to_path_buf();
        for f in files {
            if !f.is_file() {
                return Err(Error::config(f, "checkpoint file not found"));
            }
        }
        // SAFETY: the files are mapped read-only; like every safetensors loader we rely on
        // them not being truncated while the model is loading.
        let tensors = unsafe { MmapedSafetensors::multi(files) }
            .map_err(|e| Error::config(&label, format!("not a valid safetensors file ({e})")))?;
        let shapes: BTreeMap<String, Vec<usize>> = tensors
            .tensors()
            .into_iter()
            .map(|(name, view)| (name, view.shape().to_vec()))
            .collect();
        let audit = Arc::new(Mutex::new(Audit::default()));
        let backend = StrictBackend {
            tensors,
            shapes: shapes.clone(),
            audit: audit.clone(),
        };
        Ok(Self {
            label,
            shapes,
            audit,
            backend: Some(backend),
        })
    }

    pub fn contains(&self, name: &str) -> bool {
        self.shapes.contains_key(name)
    }

    /// The var builder over this checkpoint. Can be taken once.
    pub fn var_builder(&mut self, dtype: DType, device: &Device) -> VarBuilder<'static> {
        let backend = self
            .backend
            .take()
            .expect("Checkpoint::var_builder called twice");
        let boxed: Box<dyn SimpleBackend> = Box::new(backend);
        VarBuilder::from_backend(boxed, dtype, device.clone())
    }

    /// Fails with every problem noted while building: missing and mis-shaped tensors, and
    /// tensors the model never read, except those named in `unused_ok` (for example training-only
    /// parameters).
    pub fn finish(self, unused_ok: &[&str]) -> Result<()> {
        let audit = self.audit.lock().expect("checkpoint audit lock");
        let mut problems = audit.problems.clone();
        let requested: std::collections::HashSet<&str> =
            audit.requested.iter().map(String::as_str).collect();
        let unexpected: Vec<&str> = self
            .shapes
            .keys()
            .map(String::as_str)
            .filter(|k| !requested.contains(k) && !unused_ok.contains(k))
            .collect();
        if !unexpected.is_empty() {
            problems.push(format!("unexpected tensors {unexpected:?}"));
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(Error::Checkpoint {
                path: self.label.clone(),
                problems,
            })
        }
    }
}
