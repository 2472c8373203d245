//! Var builders that create weights instead of reading them: seeded random weights (for
//! `unidwm init` and tests), and shape-only weights (for parameter counts without allocating a
//! model). Both record every tensor the model asks for, under its checkpoint name, so a model's
//! constructor is the single definition of its tensor names and shapes.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

use candle_core::Result as CResult;
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::Init;
use candle_nn::VarBuilder;

use unidwm_core::error::{Error, Result};
use unidwm_core::rng::Rng;

#[derive(Clone, Copy)]
enum Mode {
    Random { seed: u64 },
    ShapeOnly,
}

struct CreatingBackend {
    mode: Mode,
    created: Arc<Mutex<BTreeMap<String, Tensor>>>,
}

/// The initial value of a tensor, from its name and shape: norms and layer scales start at one,
/// biases at zero, everything else normal with std `1/sqrt(fan_in)` so that activations keep
/// unit scale through random layers.
fn random_tensor(
    seed: u64,
    name: &str,
    shape: &Shape,
    device: &Device,
) -> candle_core::Result<Tensor> {
    let dims = shape.dims();
    let last = name.rsplit('.').next().unwrap_or(name);
    if dims.len() == 1 && (last == "weight" || last == "lambda1") {
        return Tensor::ones(shape, DType::F32, device);
    }
    if last == "bias" || (dims.len() == 1 && last.ends_with("_mean")) {
        return Tensor::zeros(shape, DType::F32, device);
    }
    if dims.len() == 1 && last.ends_with("_var") {
        return Tensor::ones(shape, DType::F32, device);
    }
    let fan_in: usize = dims.iter().skip(1).product::<usize>().max(1);
    let std = 1.0 / (fan_in as f32).sqrt();
    let values: Vec<f32> = Rng::for_name(seed, name)
        .normals(shape.elem_count())
        .into_iter()
        .map(|v| v * std)
        .collect();
    Tensor::from_vec(values, shape, device)
}

impl SimpleBackend for CreatingBackend {
    fn get(&self, s: Shape, name: &str, _: Init, dtype: DType, dev: &Device) -> CResult<Tensor> {
        let mut created = self.created.lock().expect("weight recorder lock");
        if let Some(t) = created.get(name) {
            if t.dims() != s.dims() {
                candle_core::bail!("tensor `{name}` requested with two shapes");
            }
            return t.to_dtype(dtype);
        }
        let t = match self.mode {
            Mode::Random { seed } => random_tensor(seed, name, &s, dev)?,
            // A zero-stride view: no memory for the values.
            Mode::ShapeOnly => Tensor::zeros(1, DType::F32, dev)?
                .reshape(vec![1; s.rank().max(1)])?
                .broadcast_as(s.clone())?,
        };
        created.insert(name.to_string(), t.clone());
        t.to_dtype(dtype)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> CResult<Tensor> {
        candle_core::bail!("tensor `{name}` requested without a shape while creating weights")
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        false
    }
}

/// The tensors a model asked for while it was built with [`WeightRecorder::var_builder`].
#[derive(Clone)]
pub struct WeightRecorder {
    mode: Mode,
    created: Arc<Mutex<BTreeMap<String, Tensor>>>,
}

impl WeightRecorder {
    /// Seeded random weights: the same seed gives the same weights for every tensor name.
    pub fn random(seed: u64) -> Self {
        Self {
            mode: Mode::Random { seed },
            created: Default::default(),
        }
    }

    /// Shapes only (the values are a zero view): for parameter counts.
    pub fn shape_only() -> Self {
        Self {
            mode: Mode::ShapeOnly,
            created: Default::default(),
        }
    }

    pub fn var_builder(&self, device: &Device) -> VarBuilder<'static> {
        let backend: Box<dyn SimpleBackend> = Box::new(CreatingBackend {
            mode: self.mode,
            created: self.created.clone(),
        });
        VarBuilder::from_backend(backend, DType::F32, device.clone())
    }

    /// Adds a tensor the model does not read but its checkpoint layout has.
    pub fn insert(&self, name: &str, tensor: Tensor) {
        let mut created = self.created.lock().expect("weight recorder lock");
        created.insert(name.to_string(), tensor);
    }

    /// Number of scalar parameters created so far.
    pub fn parameter_count(&self) -> usize {
        let created = self.created.lock().expect("weight recorder lock");
        created.values().map(|t| t.elem_count()).sum()
    }

    /// Names and shapes of the tensors, sorted by name.
    pub fn shapes(&self) -> Vec<(String, Vec<usize>)> {
        let created = self.created.lock().expect("weight recorder lock");
        created
            .iter()
            .map(|(k, t)| (k.clone(), t.dims().to_vec()))
            .collect()
    }

    /// The recorded tensors by name.
    pub fn tensors(&self) -> BTreeMap<String, Tensor> {
        self.created.lock().expect("weight recorder lock").clone()
    }

    /// Writes the recorded tensors as one safetensors file.
    pub fn save(&self, path: &Path) -> Result<()> {
        if matches!(self.mode, Mode::ShapeOnly) {
            return Err(Error::internal("shape-only weights cannot be saved"));
        }
        let created = self.created.lock().expect("weight recorder lock");
        let tensors: Vec<(String, Tensor)> = created
            .iter()
            .map(|(k, t)| Ok((k.clone(), t.contiguous()?)))
            .collect::<candle_core::Result<_>>()?;
        candle_core::safetensors::save(
            &tensors
                .into_iter()
                .collect::<std::collections::HashMap<_, _>>(),
            path,
        )
        .map_err(|e| Error::io(path, std::io::Error::other(e.to_string())))
    }
}

/// The dtype `unidwm pack` stores a shipped model's tensors in.
pub const SHIPPED_DTYPE: DType = DType::F16;

/// Copies the model directory `src` to `dst` with every safetensors tensor stored as `dtype`
/// (for shipping: f16 halves the size; models load any float dtype as f32). Other files are
/// copied as they are; a `checkpoint` folder is left out. `dst` may not lie inside `src` (the
/// copy would copy itself, deeper each time).
pub fn pack_model_dir(src: &Path, dst: &Path, dtype: DType) -> Result<()> {
    let src_abs = std::fs::canonicalize(src).map_err(|e| Error::io(src, e))?;
    let existed = dst.exists();
    std::fs::create_dir_all(dst).map_err(|e| Error::io(dst, e))?;
    let dst_abs = std::fs::canonicalize(dst).map_err(|e| Error::io(dst, e))?;
    if dst_abs.starts_with(&src_abs) {
        if !existed {
            // Only the empty folder this call made; `remove_dir` leaves anything else.
            let _ = std::fs::remove_dir(dst);
        }
        return Err(Error::invalid(format!(
            "pack: --out {} lies inside the model directory {}; choose a folder outside it",
            dst.display(),
            src.display()
        )));
    }
    pack_tree(src, dst, dtype)
}

fn pack_tree(src: &Path, dst: &Path, dtype: DType) -> Result<()> {
    std::fs::create_dir_all(dst).map_err(|e| Error::io(dst, e))?;
    let entries = std::fs::read_dir(src).map_err(|e| Error::io(src, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(src, e))?;
        let path = entry.path();
        let out = dst.join(entry.file_name());
        if path.is_dir() {
            if entry.file_name() != "checkpoint" {
                pack_tree(&path, &out, dtype)?;
            }
        } else if path.extension().is_some_and(|e| e == "safetensors") {
            let tensors = candle_core::safetensors::load(&path, &Device::Cpu)
                .map_err(|e| Error::io(&path, std::io::Error::other(e.to_string())))?;
            let converted = tensors
                .into_iter()
                .map(|(k, t)| Ok((k, t.to_dtype(dtype)?)))
                .collect::<Result<std::collections::HashMap<_, _>>>()?;
            candle_core::safetensors::save(&converted, &out)
                .map_err(|e| Error::io(&out, std::io::Error::other(e.to_string())))?;
        } else {
            std::fs::copy(&path, &out).map_err(|e| Error::io(&path, e))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model_dir(root: &Path) -> std::path::PathBuf {
        let model = root.join("model");
        std::fs::create_dir_all(model.join("checkpoint")).unwrap();
        let t = Tensor::new(&[1.5f32, -2.25], &Device::Cpu).unwrap();
        candle_core::safetensors::save(
            &std::collections::HashMap::from([("w".to_string(), t)]),
            model.join("frame_dit.safetensors"),
        )
        .unwrap();
        std::fs::write(model.join("config.json"), "{}").unwrap();
        std::fs::write(model.join("checkpoint/state.json"), "{}").unwrap();
        model
    }

    #[test]
    fn pack_converts_tensors_copies_the_rest_and_leaves_the_checkpoint() {
        let root = tempfile::tempdir().unwrap();
        let model = model_dir(root.path());
        let out = root.path().join("packed");
        pack_model_dir(&model, &out, DType::F16).unwrap();
        let packed =
            candle_core::safetensors::load(out.join("frame_dit.safetensors"), &Device::Cpu)
                .unwrap();
        assert_eq!(packed["w"].dtype(), DType::F16);
        assert_eq!(std::fs::read(out.join("config.json")).unwrap(), b"{}");
        assert!(!out.join("checkpoint").exists());
    }

    #[test]
    fn pack_refuses_an_output_inside_the_model_directory() {
        let root = tempfile::tempdir().unwrap();
        let model = model_dir(root.path());
        for out in [model.join("packed"), model.clone()] {
            let err = pack_model_dir(&model, &out, DType::F16)
                .unwrap_err()
                .to_string();
            assert!(err.contains("lies inside the model directory"), "{err}");
        }
        // The refused call leaves no folder behind.
        assert!(!model.join("packed").exists());
    }
}
