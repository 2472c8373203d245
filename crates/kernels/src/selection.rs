//! Choosing what runs, by measurement: `--precision auto` times every compute path this CPU
//! has (f32, each bf16 kernel and each int8 kernel) on the model's own GEMM shapes, through the layers' own entry
//! point ([`linear_cached`]), and takes the fastest whose self-check passes; never one slower
//! than f32. Every choice, `auto` or not, is checked first on a fixed problem against an f64
//! product of the inputs as the kernel sees them, so a kernel that computes wrong numbers on
//! this CPU is caught before it serves.

use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};

use crate::bf16::gemm::{from_bf16, to_bf16};
use crate::int8::{dequantized_rows, dequantized_weight};
use crate::ops::linear_cached;
use crate::packed::PackedCache;
use crate::precision::{features, Compute, Int8Kernel, Kernel, Precision};

/// How much faster than f32 a bf16 path must measure to be chosen: bf16 rounds the GEMM
/// inputs, so a tie goes to the exact path.
const BF16_MARGIN: f64 = 1.10;
/// The same for int8, which rounds its inputs coarser (to 128 levels per row, 255 per column)
/// than bf16 does (to 8 significant bits per value): it must be clearly faster.
const INT8_MARGIN: f64 = 1.25;
/// Time spent per candidate and shape in each round (after one warm-up call that also packs
/// the weight), and the rounds: the candidates take turns, round by round, so that a burst of
/// other work on the host slows every path alike rather than the one timed at that moment
/// (one 20 ms window each flipped the choice on a busy machine).
const TIME_PER_SHAPE: Duration = Duration::from_millis(5);
const ROUNDS: usize = 4;
const MAX_REPS: usize = 20;

/// One GEMM of a layer: `[m, k] x [k, n]` (m rows of activations, a `[n, k]` weight).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GemmShape {
    pub m: usize,
    pub k: usize,
    pub n: usize,
}

impl GemmShape {
    pub fn flops(self) -> f64 {
        2.0 * (self.m * self.k * self.n) as f64
    }
}

/// The processor, as a report names it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CpuInfo {
    /// The CPUID brand string (`lscpu`'s "Model name").
    pub model: String,
    /// `family F model M stepping S` (CPUID leaf 1, as `lscpu` shows them): what tells the
    /// generations apart where the brand string does not (a VM's "AMD EPYC").
    pub signature: String,
    /// The instruction sets the kernels use that this CPU has.
    pub features: Vec<&'static str>,
}

/// One compute path's measured speed on the shapes.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    pub compute: Compute,
    /// All the shapes' flops over their fastest times.
    pub gflops: f64,
}

/// The chosen path run on a fixed problem against an f64 product of the same inputs (rounded
/// to bf16 first for a bf16 kernel): the largest error as a fraction of the f32 accumulation
/// bound `k * eps * sum |a b|` of its element.
#[derive(Debug, Clone, PartialEq)]
pub struct SelfCheck {
    pub compute: Compute,
    pub worst_fraction_of_bound: f64,
    pub passed: bool,
}

/// What runs, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct KernelChoice {
    pub requested: Precision,
    pub compute: Compute,
    pub cpu: CpuInfo,
    /// Empty unless `auto` timed them.
    pub candidates: Vec<Candidate>,
    pub self_check: SelfCheck,
    /// Why `compute` is not what was measured fastest or asked for, if it is not.
    pub fallback: Option<String>,
    /// Where `candidates` were read from when an earlier process on this machine timed them
    /// (a cache file); `None` when they were timed here, or not at all.
    pub timings_from: Option<String>,
}

/// Resolves `precision` on this CPU: `auto` by timing `shapes` (the model's own), an explicit
/// precision as asked; then self-checks the choice. `auto` falls back to f32 (with a warning in
/// `fallback`) when the chosen bf16 kernel fails its check; `bf16` is an error then.
pub fn choose(precision: Precision, shapes: &[GemmShape]) -> Result<KernelChoice, String> {
    choose_timed(precision, |paths| measure_in_turns(paths, shapes))
}

/// [`choose`] with `auto`'s candidates from `time`, given the paths to time (f32 first): a
/// caller may answer from an earlier process's measurements on this machine instead of timing
/// anew. The self-check always runs.
pub fn choose_timed(
    precision: Precision,
    time: impl FnOnce(&[Compute]) -> Vec<Candidate>,
) -> Result<KernelChoice, String> {
    let asked = precision.resolve()?;
    let candidates = match precision {
        Precision::Auto => time(&paths(asked)),
        _ => Vec::new(),
    };
    let fastest = match precision {
        Precision::Auto => with_unquantized_path(fastest(asked, &candidates), &candidates),
        _ => asked,
    };
    let check = self_check(fastest);
    let (compute, self_check, fallback) = match (check.passed, precision, fastest) {
        (true, ..) => (fastest, check, None),
        (false, Precision::Auto, reduced) if reduced != Compute::F32 => (
            Compute::F32,
            self_check(Compute::F32),
            Some(format!(
                "{} failed its self-check ({:.1}x the error bound): f32 instead",
                reduced.kernel_name(),
                check.worst_fraction_of_bound
            )),
        ),
        (false, ..) => {
            return Err(format!(
                "the {fastest} GEMM computes wrong numbers on this CPU ({:.1}x the error \
                 bound on the self-check)",
                check.worst_fraction_of_bound
            ))
        }
    };
    Ok(KernelChoice {
        requested: precision,
        compute,
        cpu: cpu_info(),
        candidates,
        self_check,
        fallback,
        timings_from: None,
    })
}

/// The paths `auto` times: f32, every bf16 kernel here (only the forced one when
/// `UNIDWM_BF16_KERNEL` names one, which `resolve` reported as `asked`), and every int8 kernel
/// here.
fn paths(asked: Compute) -> Vec<Compute> {
    let forced = std::env::var_os(crate::precision::KERNEL_ENV).is_some_and(|v| !v.is_empty());
    let mut paths = vec![Compute::F32];
    match (forced, asked) {
        (true, Compute::Bf16(k)) => paths.push(Compute::Bf16(k)),
        _ => paths.extend(features().kernels().into_iter().map(Compute::Bf16)),
    }
    paths.extend(features().int8_kernels().into_iter().map(Compute::int8));
    paths
}

/// How much faster than f32 `compute` must measure to be chosen.
fn margin(compute: Compute) -> f64 {
    match compute {
        Compute::F32 => 1.0,
        Compute::Bf16(_) => BF16_MARGIN,
        Compute::Int8 { .. } => INT8_MARGIN,
    }
}

/// The measured fastest path among f32 and those that beat it by their [`margin`], each
/// speed discounted by its margin: a coarser path must also beat a more exact one by the
/// ratio of their margins (int8 a bf16 kernel by 1.25 / 1.10). On the embedded default's small
/// GEMMs avx512-vnni and avx512-bf16 measure within a few per cent of each other, and without
/// the discount the choice, and the numbers every later process computed, flipped between
/// them from one build to the next. `asked` when nothing was measured.
fn fastest(asked: Compute, candidates: &[Candidate]) -> Compute {
    let Some(f32_speed) = candidates
        .iter()
        .find(|c| c.compute == Compute::F32)
        .map(|c| c.gflops)
    else {
        return asked;
    };
    let discounted = |c: &Candidate| c.gflops / margin(c.compute);
    candidates
        .iter()
        .filter(|c| c.gflops >= margin(c.compute) * f32_speed)
        .max_by(|a, b| discounted(a).total_cmp(&discounted(b)))
        .map_or(Compute::F32, |c| c.compute)
}

/// An int8 choice with what it leaves unquantised (convolutions, attention's products, the
/// planner's head) on the fastest of the other measured paths: bf16 where a bf16 kernel beat
/// f32 by its margin, f32 otherwise (and without measurements).
fn with_unquantized_path(chosen: Compute, candidates: &[Candidate]) -> Compute {
    let Compute::Int8 { kernel, .. } = chosen else {
        return chosen;
    };
    let others: Vec<Candidate> = candidates
        .iter()
        .filter(|c| !matches!(c.compute, Compute::Int8 { .. }))
        .cloned()
        .collect();
    Compute::Int8 {
        kernel,
        unquantized_bf16: fastest(Compute::F32, &others).kernel(),
    }
}

/// Deterministic values in [-1, 1) (a 64-bit LCG), the same on every machine.
fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

fn matrix(rows: usize, cols: usize, seed: u64) -> Tensor {
    Tensor::from_vec(values(rows * cols, seed), (rows, cols), &Device::Cpu)
        .expect("a fresh buffer of the right length")
}

/// Each path's speed over `shapes`, through the layers' entry point with a packed weight:
/// every shape's fastest call over [`ROUNDS`] rounds in which the paths take turns (about a
/// second for a model's shapes).
pub fn measure_in_turns(paths: &[Compute], shapes: &[GemmShape]) -> Vec<Candidate> {
    let problems: Vec<(GemmShape, Tensor, Tensor)> = shapes
        .iter()
        .enumerate()
        .map(|(i, &s)| {
            (
                s,
                matrix(s.m, s.k, 2 * i as u64 + 1),
                matrix(s.n, s.k, 2 * i as u64 + 2),
            )
        })
        .collect();
    // One cache per (path, shape): `vec![cache; n]` would clone one shared cache n times.
    let caches: Vec<Vec<PackedCache>> = paths
        .iter()
        .map(|_| problems.iter().map(|_| PackedCache::default()).collect())
        .collect();
    let mut best = vec![vec![f64::INFINITY; problems.len()]; paths.len()];
    for _ in 0..ROUNDS {
        for (p, &compute) in paths.iter().enumerate() {
            for (j, (_, x, w)) in problems.iter().enumerate() {
                let run = || linear_cached(x, w, None, compute, Some(&caches[p][j])).map(drop);
                best[p][j] = best[p][j].min(fastest_call(run));
            }
        }
    }
    paths
        .iter()
        .zip(&best)
        .map(|(&compute, times)| {
            let (flops, seconds) = problems
                .iter()
                .zip(times)
                .filter(|(_, t)| t.is_finite())
                .fold((0.0, 0.0), |(f, s), ((shape, ..), t)| {
                    (f + shape.flops(), s + t)
                });
            Candidate {
                compute,
                gflops: if seconds > 0.0 {
                    flops / seconds / 1e9
                } else {
                    0.0
                },
            }
        })
        .collect()
}

/// The fastest of repeated calls of `run` within [`TIME_PER_SHAPE`], after one warm-up call;
/// infinite when it fails.
fn fastest_call(run: impl Fn() -> candle_core::Result<()>) -> f64 {
    if run().is_err() {
        return f64::INFINITY;
    }
    let (start, mut best) = (Instant::now(), f64::INFINITY);
    for _ in 0..MAX_REPS {
        let t = Instant::now();
        if run().is_err() {
            return f64::INFINITY;
        }
        best = best.min(t.elapsed().as_secs_f64());
        if start.elapsed() >= TIME_PER_SHAPE {
            break;
        }
    }
    best
}

/// The self-check's problem: ragged in every dimension (edge blocks everywhere).
const CHECK_SHAPE: GemmShape = GemmShape {
    m: 37,
    k: 301,
    n: 53,
};

fn check_inputs() -> (Vec<f32>, Vec<f32>) {
    let GemmShape { m, k, n } = CHECK_SHAPE;
    (values(m * k, 11), values(n * k, 12))
}

/// Runs `compute` on the fixed problem and compares it with the f64 product of the inputs as
/// the kernel sees them; int8 with a bf16 companion checks both kernels, and reports the
/// worse.
pub fn self_check(compute: Compute) -> SelfCheck {
    if let Compute::Int8 {
        kernel,
        unquantized_bf16: Some(bf16),
    } = compute
    {
        let worst = self_check(Compute::int8(kernel))
            .worst_fraction_of_bound
            .max(self_check(Compute::Bf16(bf16)).worst_fraction_of_bound);
        return SelfCheck {
            compute,
            worst_fraction_of_bound: worst,
            passed: worst <= 1.0,
        };
    }
    let GemmShape { m, k, n } = CHECK_SHAPE;
    let (x, w) = check_inputs();
    let got = Tensor::from_vec(x, (m, k), &Device::Cpu)
        .and_then(|xt| {
            let wt = Tensor::from_vec(w, (n, k), &Device::Cpu)?;
            linear_cached(&xt, &wt, None, compute, Some(&PackedCache::default()))?
                .flatten_all()?
                .to_vec1::<f32>()
        })
        .unwrap_or_default();
    let worst = worst_fraction_of_bound(compute, &got);
    SelfCheck {
        compute,
        worst_fraction_of_bound: worst,
        passed: worst <= 1.0,
    }
}

/// `got`'s largest error against the exact product, as a fraction of its element's f32
/// accumulation bound; infinite for a result of the wrong size or with a NaN.
fn worst_fraction_of_bound(compute: Compute, got: &[f32]) -> f64 {
    let GemmShape { m, k, n } = CHECK_SHAPE;
    if got.len() != m * n {
        return f64::INFINITY;
    }
    let (x, w) = check_inputs();
    // The inputs as the kernel sees them: rounded to bf16, or to int8 per row and column.
    let (x, w) = match compute {
        Compute::F32 => (x, w),
        Compute::Bf16(_) => {
            let round = |v: Vec<f32>| v.into_iter().map(|v| from_bf16(to_bf16(v))).collect();
            (round(x), round(w))
        }
        Compute::Int8 { .. } => (dequantized_rows(&x, m, k), dequantized_weight(&w, n, k)),
    };
    let mut worst: f64 = 0.0;
    for (idx, g) in got.iter().enumerate() {
        let (i, j) = (idx / n, idx % n);
        let (mut exact, mut magnitude) = (0.0f64, 0.0f64);
        for p in 0..k {
            let product = f64::from(x[i * k + p]) * f64::from(w[j * k + p]);
            exact += product;
            magnitude += product.abs();
        }
        let bound = k as f64 * f64::from(f32::EPSILON) * magnitude + f64::from(f32::MIN_POSITIVE);
        let error = (f64::from(*g) - exact).abs();
        worst = worst.max(if error.is_nan() {
            f64::INFINITY
        } else {
            error / bound
        });
    }
    worst
}

/// The CPUID brand string and the kernels' instruction sets found here.
pub fn cpu_info() -> CpuInfo {
    CpuInfo {
        model: brand_string(),
        signature: signature(),
        features: used_features(),
    }
}

#[cfg(target_arch = "x86_64")]
fn signature() -> String {
    let eax = std::arch::x86_64::__cpuid(1).eax;
    let (base_family, ext_family) = ((eax >> 8) & 0xf, (eax >> 20) & 0xff);
    let (base_model, ext_model) = ((eax >> 4) & 0xf, (eax >> 16) & 0xf);
    // The extended fields count only from family 15 (and, for the model, Intel's family 6).
    let family = base_family + if base_family == 0xf { ext_family } else { 0 };
    let model = if base_family == 0xf || base_family == 0x6 {
        (ext_model << 4) | base_model
    } else {
        base_model
    };
    format!("family {family} model {model} stepping {}", eax & 0xf)
}

#[cfg(not(target_arch = "x86_64"))]
fn signature() -> String {
    String::new()
}

#[cfg(target_arch = "x86_64")]
fn brand_string() -> String {
    use std::arch::x86_64::__cpuid;
    // Leaf 0x8000_0000 says how far the extended leaves go; the brand string is leaves
    // 0x8000_0002..=4 when present.
    let top = __cpuid(0x8000_0000).eax;
    if top < 0x8000_0004 {
        return "unknown x86_64".to_string();
    }
    let bytes: Vec<u8> = (0x8000_0002u32..=0x8000_0004)
        .flat_map(|leaf| {
            let r = __cpuid(leaf);
            [r.eax, r.ebx, r.ecx, r.edx]
        })
        .flat_map(u32::to_le_bytes)
        .collect();
    String::from_utf8_lossy(&bytes)
        .trim_matches(|c: char| c == '\0' || c.is_whitespace())
        .to_string()
}

#[cfg(not(target_arch = "x86_64"))]
fn brand_string() -> String {
    std::env::consts::ARCH.to_string()
}

#[cfg(target_arch = "x86_64")]
fn used_features() -> Vec<&'static str> {
    let f = features();
    [
        ("avx2", f.avx2),
        ("fma", std::is_x86_feature_detected!("fma")),
        ("avx512f", std::is_x86_feature_detected!("avx512f")),
        ("avx512bf16", f.avx512_bf16),
        ("amx-bf16", f.amx),
        ("amx-int8", f.amx_int8),
        ("avxvnni", f.avx_vnni),
        ("avx512vnni", f.avx512_vnni),
    ]
    .into_iter()
    .filter_map(|(name, has)| has.then_some(name))
    .collect()
}

#[cfg(not(target_arch = "x86_64"))]
fn used_features() -> Vec<&'static str> {
    Vec::new()
}

/// A kernel this build knows, for test reports.
pub const ALL_COMPUTES: [Compute; 7] = [
    Compute::F32,
    Compute::Bf16(Kernel::Amx),
    Compute::Bf16(Kernel::Avx512Bf16),
    Compute::int8(Int8Kernel::ALL[0]),
    Compute::int8(Int8Kernel::ALL[1]),
    Compute::int8(Int8Kernel::ALL[2]),
    Compute::int8(Int8Kernel::ALL[3]),
];

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::each_compute;

    #[test]
    fn every_path_here_passes_its_self_check() {
        each_compute("self_check", |compute| {
            let check = self_check(compute);
            assert!(check.passed, "{compute}: {check:?}");
        });
        let (int8, bf16) = (features().int8_kernels(), features().kernels());
        match (int8.first(), bf16.first()) {
            (Some(&kernel), Some(&k)) => {
                let mixed = Compute::Int8 {
                    kernel,
                    unquantized_bf16: Some(k),
                };
                assert!(self_check(mixed).passed, "{mixed}");
            }
            _ => println!("SKIPPED self_check of int8 with bf16: this CPU lacks one of them"),
        }
    }

    #[test]
    fn wrong_numbers_fail_the_self_check() {
        let GemmShape { m, k, n } = CHECK_SHAPE;
        let (x, w) = check_inputs();
        let product = |round: bool| -> Vec<f32> {
            let r = |v: f32| if round { from_bf16(to_bf16(v)) } else { v };
            (0..m * n)
                .map(|idx| {
                    let (i, j) = (idx / n, idx % n);
                    (0..k).map(|p| r(x[i * k + p]) * r(w[j * k + p])).sum()
                })
                .collect()
        };
        let (exact, rounded) = (product(false), product(true));
        assert!(worst_fraction_of_bound(Compute::F32, &exact) <= 1.0);
        let bf16 = Compute::Bf16(Kernel::Avx512Bf16);
        assert!(worst_fraction_of_bound(bf16, &rounded) <= 1.0);
        // A kernel that rounds to bf16 where f32 was asked, or the reverse.
        assert!(worst_fraction_of_bound(Compute::F32, &rounded) > 1.0);
        assert!(worst_fraction_of_bound(bf16, &exact) > 1.0);
        // One element off by a hundredth (the bound there is about 0.003: k = 301 products of
        // values in [-1, 1)); a result cut short.
        let mut off = exact.clone();
        off[m * n / 2] += 0.01;
        assert!(worst_fraction_of_bound(Compute::F32, &off) > 1.0);
        assert_eq!(
            worst_fraction_of_bound(Compute::F32, &exact[1..]),
            f64::INFINITY
        );
    }

    #[test]
    fn an_explicit_precision_is_what_runs() {
        for precision in [Precision::F32, Precision::Int8, Precision::Int8Bf16] {
            match precision.resolve() {
                Ok(asked) => assert_eq!(choose(precision, &[]).unwrap().compute, asked),
                Err(why) => println!("SKIPPED choose({}): {why}", precision.name()),
            }
        }
    }

    #[test]
    fn auto_times_every_path_and_never_picks_a_slower_one() {
        // Two shapes, so that each keeps a packed weight of its own.
        let shapes = [
            GemmShape {
                m: 64,
                k: 128,
                n: 96,
            },
            GemmShape {
                m: 40,
                k: 96,
                n: 160,
            },
        ];
        let choice = choose(Precision::Auto, &shapes).unwrap();
        assert!(choice.candidates.iter().any(|c| c.compute == Compute::F32));
        assert_eq!(choice.candidates.len(), paths(choice.compute).len());
        let speed = |c: Compute| {
            choice
                .candidates
                .iter()
                .find(|x| x.compute == c)
                .map_or(0.0, |x| x.gflops)
        };
        // An int8 choice was timed on its linear layers alone.
        let timed = match choice.compute {
            Compute::Int8 { kernel, .. } => Compute::int8(kernel),
            other => other,
        };
        assert!(speed(timed) >= speed(Compute::F32), "{choice:?}");
        assert!(choice.self_check.passed, "{choice:?}");
        assert!(!choice.cpu.model.is_empty());
    }

    #[test]
    fn the_margin_keeps_f32_on_a_near_tie() {
        let c = |compute, gflops| Candidate { compute, gflops };
        let bf16 = Compute::Bf16(Kernel::Avx512Bf16);
        assert_eq!(
            fastest(bf16, &[c(Compute::F32, 100.0), c(bf16, 105.0)]),
            Compute::F32
        );
        assert_eq!(
            fastest(bf16, &[c(Compute::F32, 100.0), c(bf16, 200.0)]),
            bf16
        );
        assert_eq!(
            fastest(Compute::F32, &[c(Compute::F32, 100.0), c(bf16, 50.0)]),
            Compute::F32
        );
        assert_eq!(fastest(bf16, &[]), bf16);
    }

    /// int8 rounds coarser than bf16: it must beat the bf16 kernel by the ratio of their
    /// margins (1.25 / 1.10, about 14 %), not by a hair.
    #[test]
    fn a_near_tie_between_int8_and_bf16_goes_to_bf16() {
        let c = |compute, gflops| Candidate { compute, gflops };
        let bf16 = Compute::Bf16(Kernel::Avx512Bf16);
        let int8 = Compute::int8(Int8Kernel::Avx512Vnni);
        let pick = |b: f64, i: f64| {
            fastest(
                Compute::F32,
                &[c(Compute::F32, 80.0), c(bf16, b), c(int8, i)],
            )
        };
        assert_eq!(pick(153.0, 157.0), bf16);
        assert_eq!(pick(169.0, 190.0), bf16);
        assert_eq!(pick(169.0, 200.0), int8);
        assert_eq!(pick(50.0, 157.0), int8);
    }

    #[test]
    fn int8_leaves_the_rest_on_the_faster_of_f32_and_bf16() {
        let c = |compute, gflops| Candidate { compute, gflops };
        let (avx512, vnni) = (Kernel::Avx512Bf16, Int8Kernel::Avx512Vnni);
        let (bf16, int8) = (Compute::Bf16(avx512), Compute::int8(vnni));
        let pick = |measured: &[Candidate]| {
            with_unquantized_path(fastest(Compute::F32, measured), measured)
        };
        let mixed = Compute::Int8 {
            kernel: vnni,
            unquantized_bf16: Some(avx512),
        };
        let measured = [c(Compute::F32, 100.0), c(bf16, 200.0), c(int8, 400.0)];
        assert_eq!(pick(&measured), mixed);
        assert_eq!(mixed.unquantized(), bf16);
        // bf16 within its margin of f32: the rest stays f32.
        let measured = [c(Compute::F32, 100.0), c(bf16, 105.0), c(int8, 400.0)];
        assert_eq!(pick(&measured), int8);
        assert_eq!(int8.unquantized(), Compute::F32);
        // bf16 the fastest: no int8 at all; nothing measured: f32 rest.
        let measured = [c(Compute::F32, 100.0), c(bf16, 500.0), c(int8, 400.0)];
        assert_eq!(pick(&measured), bf16);
        assert_eq!(with_unquantized_path(int8, &[]), int8);
    }
}
