//! What every CPU kernel of the crate shares: whether the fast path applies, its input as an
//! f32 slice, its output pointer handed to parallel tasks, and [`KernelOp`], which runs a
//! kernel on two or three such slices as a Candle custom op. Below `ops` and `conv`, which
//! both use it.

use candle_core::{CpuStorage, DType, Layout, Shape, Tensor};

/// A raw output pointer handed to parallel tasks, each of which writes a disjoint part of one
/// live buffer (of f32 values unless said otherwise: bf16 rows are `SendPtr<u16>`).
#[derive(Clone, Copy)]
pub(crate) struct SendPtr<T = f32>(pub(crate) *mut T);
// SAFETY: only used for tasks that write disjoint index sets of one live buffer.
unsafe impl<T> Send for SendPtr<T> {}
unsafe impl<T> Sync for SendPtr<T> {}

impl<T> SendPtr<T> {
    /// A method call, so that closures capture the whole (Send) wrapper, not its field.
    pub(crate) fn get(self) -> *mut T {
        self.0
    }
}

/// A function over finished output values, run by each task of a GEMM (bf16 or int8) on each
/// of its rows (up to 256 values, hot in L2) once its blocks are written: an activation fused
/// into its linear layer, or the rounding of its output to bf16 for the next product. It gets
/// the row, the first column and the values `(i, j0..j0 + len)`. Per block row (32 values)
/// the call itself cost more than the pass it saved.
pub type RowPost<'p> = &'p (dyn Fn(usize, usize, &mut [f32]) + Sync);

pub(crate) type CResult<T> = candle_core::Result<T>;

/// Whether the fast CPU kernels apply: every tensor on the CPU, f32, and not tracked for
/// gradients (the kernels have no backward pass).
pub(crate) fn fast_path(tensors: &[&Tensor]) -> bool {
    tensors
        .iter()
        .all(|t| t.device().is_cpu() && t.dtype() == DType::F32 && !t.track_op())
}

/// The f32 elements of a contiguous CPU storage, or an error naming `what`.
pub(crate) fn f32_slice<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    what: &str,
) -> CResult<&'a [f32]> {
    let data = storage.as_slice::<f32>()?;
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("{what} must be contiguous"),
    }
}

/// Runs `f` on the elements of `t` (made contiguous), an f32 CPU tensor.
pub(crate) fn with_f32<R>(
    t: &Tensor,
    what: &str,
    f: impl FnOnce(&[f32]) -> CResult<R>,
) -> CResult<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        candle_core::Storage::Cpu(cpu) => f(f32_slice(cpu, layout, what)?),
        _ => candle_core::bail!("{what} must be on the CPU"),
    }
}

/// Elements per parallel work item for elementwise kernels.
pub(crate) const CHUNK: usize = 16 * 1024;

/// The inputs of an [`F32Kernel`]: each a contiguous f32 slice with its layout.
pub(crate) type F32Inputs<'a, const N: usize> = [(&'a [f32], &'a Layout); N];

/// A CPU kernel on `N` contiguous f32 inputs, run as Candle's custom op of that arity by
/// [`KernelOp`] (so that Candle's `cpu_fwd` signatures are spelled out once, here).
pub(crate) trait F32Kernel<const N: usize> {
    /// The op's name in Candle's graph.
    const NAME: &'static str;
    /// What each input is, for the error when one is not contiguous.
    const INPUTS: [&'static str; N];

    /// The output for `inputs`.
    fn forward(&self, inputs: F32Inputs<N>) -> CResult<(CpuStorage, Shape)>;

    /// The inputs' gradients from `grad`, the output's; by default there is no backward pass.
    fn backward(&self, _args: [&Tensor; N], _grad: &Tensor) -> CResult<[Option<Tensor>; N]> {
        Err(candle_core::Error::BackwardNotSupported { op: Self::NAME })
    }
}

/// An [`F32Kernel`] as a Candle custom op: `CustomOp2` for two inputs, `CustomOp3` for three.
pub(crate) struct KernelOp<K>(pub(crate) K);

/// Implements Candle's custom-op trait `$op` for [`KernelOp`] over [`F32Kernel<$n>`], one
/// `[storage layout name argument gradient]` group of identifiers per input.
macro_rules! impl_custom_op {
    ($op:ident, $n:literal, $grads:ty, $([$s:ident $l:ident $name:ident $arg:ident $grad:ident]),+) => {
        impl<K: F32Kernel<$n>> candle_core::$op for KernelOp<K> {
            fn name(&self) -> &'static str {
                K::NAME
            }

            fn cpu_fwd(&self, $($s: &CpuStorage, $l: &Layout),+) -> CResult<(CpuStorage, Shape)> {
                let [$($name),+] = K::INPUTS;
                self.0.forward([$((f32_slice($s, $l, $name)?, $l)),+])
            }

            fn bwd(&self, $($arg: &Tensor,)+ _res: &Tensor, grad: &Tensor) -> CResult<$grads> {
                let [$($grad),+] = self.0.backward([$($arg),+], grad)?;
                Ok(($($grad),+))
            }
        }
    };
}

impl_custom_op!(
    CustomOp2,
    2,
    (Option<Tensor>, Option<Tensor>),
    [s1 l1 n1 a1 g1],
    [s2 l2 n2 a2 g2]
);
impl_custom_op!(
    CustomOp3,
    3,
    (Option<Tensor>, Option<Tensor>, Option<Tensor>),
    [s1 l1 n1 a1 g1],
    [s2 l2 n2 a2 g2],
    [s3 l3 n3 a3 g3]
);
