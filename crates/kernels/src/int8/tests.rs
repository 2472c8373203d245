use super::quantize::NR;
use super::*;
use crate::precision::{features, Int8Kernel};
use crate::testing::uniform;

/// Every int8 kernel this build has, with a `SKIPPED` line for each the CPU lacks.
fn kernels_here(test: &str) -> Vec<Int8Kernel> {
    let here = features().int8_kernels();
    for k in Int8Kernel::ALL {
        if !here.contains(&k) {
            println!("SKIPPED {test} on {}: this CPU lacks it", k.name());
        }
    }
    here
}

fn values(shape: &[usize], seed: u64, half_width: f32) -> Vec<f32> {
    uniform(shape, seed, half_width)
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// One register block's operands: `a` rows (u8) `lda` apart, weight panels (each in
/// `quantize`'s layout) `stride` apart, `c` rows `ldc` apart.
struct BlockOperands<'a> {
    quads: usize,
    a: &'a [u8],
    lda: usize,
    b: &'a [i8],
    stride: usize,
    ldc: usize,
    accumulate: bool,
}

/// The block's sums in plain integer arithmetic, the oracle of every kernel's block: `rows`
/// rows of `a` by `panels` panels of `b`, onto or into `c`.
fn block_reference((rows, panels): (usize, usize), op: &BlockOperands, c: &mut [i32]) {
    for r in 0..rows {
        for col in 0..panels * NR {
            let (p, j) = (col / NR, col % NR);
            let lane = (j / 8) * 32 + (j % 8) * 4;
            let mut sum = if op.accumulate {
                c[r * op.ldc + col]
            } else {
                0
            };
            for q in 0..op.quads {
                for e in 0..4 {
                    let av = i32::from(op.a[r * op.lda + 4 * q + e]);
                    let bv = i32::from(op.b[p * op.stride + q * 4 * NR + lane + e]);
                    sum += av * bv;
                }
            }
            c[r * op.ldc + col] = sum;
        }
    }
}

/// One block of `kernel` with `panels` panels (1, or 2 for the AVX512-VNNI block).
fn run_block(kernel: Int8Kernel, panels: usize, op: &BlockOperands, c: &mut [i32]) {
    let (rows, most) = gemm::block_shape(kernel);
    let BlockOperands {
        quads,
        a,
        lda,
        b,
        stride,
        ldc,
        accumulate,
    } = *op;
    assert!(panels <= most);
    assert!(a.len() >= (rows - 1) * lda + 4 * quads);
    assert!(b.len() >= (panels - 1) * stride + 64 * quads);
    assert!(c.len() >= (rows - 1) * ldc + panels * NR);
    let (a, b, c) = (a.as_ptr(), b.as_ptr(), c.as_mut_ptr());
    // SAFETY: the buffers hold the block's rows and panels (asserted above), and `kernel`
    // came from this CPU's features.
    unsafe {
        match (kernel, panels) {
            (Int8Kernel::AmxInt8, _) => {
                let _tiles = crate::amx::Tiles::configure();
                amx::block(quads, a, lda, b, stride, panels, c, ldc, accumulate)
            }
            (Int8Kernel::Avx2, _) => avx2::block_4x16(quads, a, lda, b, c, ldc, accumulate),
            (Int8Kernel::AvxVnni, _) => vnni::block_avx(quads, a, lda, b, c, ldc, accumulate),
            (Int8Kernel::Avx512Vnni, 1) => {
                vnni::block_avx512::<1>(quads, a, lda, b, stride, c, ldc, accumulate)
            }
            (Int8Kernel::Avx512Vnni, _) => {
                vnni::block_avx512::<2>(quads, a, lda, b, stride, c, ldc, accumulate)
            }
        }
    }
}

#[test]
fn every_block_is_integer_arithmetic() {
    for kernel in kernels_here("every_block_is_integer_arithmetic") {
        let (rows, most) = gemm::block_shape(kernel);
        let quads = 37;
        let lda = 4 * quads + 6;
        let ldc = 2 * NR + 5;
        let stride = quads * 4 * NR + 64;
        // The extremes of both ranges: pairs of 127 x -127 and 127 x 127, the largest pair
        // sums that do not saturate AVX2's 16 bits.
        let a: Vec<u8> = (0..rows * lda)
            .map(|i| [127u8, 127, 7, 1, 0][i % 5].saturating_sub((i % 3 == 2) as u8))
            .collect();
        let b: Vec<i8> = (0..2 * stride)
            .map(|i| [127i8, 127, -127, -127, 3, 0][i % 6].saturating_add((i % 7 == 1) as i8 * 2))
            .collect();
        for panels in 1..=most {
            for accumulate in [false, true] {
                let op = BlockOperands {
                    quads,
                    a: &a,
                    lda,
                    b: &b,
                    stride,
                    ldc,
                    accumulate,
                };
                let start: Vec<i32> = (0..rows * ldc).map(|i| i as i32 * 1001 - 40_000).collect();
                let (mut got, mut want) = (start.clone(), start);
                run_block(kernel, panels, &op, &mut got);
                block_reference((rows, panels), &op, &mut want);
                assert_eq!(
                    got,
                    want,
                    "{} panels={panels} accumulate={accumulate}",
                    kernel.name()
                );
            }
        }
    }
}

#[test]
fn rounding_is_within_half_a_step_and_keeps_zero() {
    let (rows, k) = (5, 67);
    let mut x = values(&[rows, k], 3, 2.0);
    x[k..2 * k].iter_mut().for_each(|v| *v = v.abs() + 0.5); // a row without negatives
    x[2 * k..3 * k].fill(0.0); // a row of zeros
    x[3 * k + 4] = 0.0;
    let q = quantize_rows(&x, rows, k);
    let seen = dequantized_rows(&x, rows, k);
    for i in 0..rows {
        let step = q.scales[i];
        for p in 0..k {
            let (v, s) = (x[i * k + p], seen[i * k + p]);
            assert!(
                (v - s).abs() <= 0.5 * step * (1.0 + 1e-5),
                "row {i}: {v} as {s}"
            );
            if v == 0.0 {
                assert_eq!(s, 0.0, "zero is exact");
            }
        }
    }
    assert_eq!(q.scales[2], 0.0);
    let w = values(&[7, k], 4, 0.3);
    let seen = dequantized_weight(&w, 7, k);
    for (j, col) in w.chunks(k).enumerate() {
        let step = col.iter().fold(0f32, |m, v| m.max(v.abs())) / 127.0;
        for (v, s) in col.iter().zip(&seen[j * k..]) {
            assert!(
                (v - s).abs() <= 0.5 * step * (1.0 + 1e-5),
                "column {j}: {v} as {s}"
            );
        }
    }
}

/// The product, bit for bit, as the kernels define it: the exact integer sum of the rounded
/// inputs, scaled once, onto `residual + bias`.
fn expected(
    x: &[f32],
    w: &[f32],
    (m, k, n): (usize, usize, usize),
    bias: &[f32],
    residual: &[f32],
) -> Vec<f32> {
    let qa = quantize_rows(x, m, k);
    let (qw, sw) = super::quantize::quantize_columns(w, n, k);
    let mut out = vec![0f32; m * n];
    for i in 0..m {
        for j in 0..n {
            let sum: i64 = (0..k)
                .map(|p| {
                    let a = i64::from(qa.values[i * qa.kq + p]) - i64::from(qa.zeros[i]);
                    a * i64::from(qw[j * k + p])
                })
                .sum();
            out[i * n + j] =
                sum as i32 as f32 * (qa.scales[i] * sw[j]) + (residual[i * n + j] + bias[j]);
        }
    }
    out
}

#[test]
fn the_int8_product_is_exact_on_the_rounded_inputs() {
    let kernels = kernels_here("the_int8_product_is_exact_on_the_rounded_inputs");
    // Ragged in every dimension; the second spans two k chunks and two tasks each way.
    for (m, k, n) in [(37, 301, 53), (131, 1031, 161)] {
        let x = values(&[m, k], 5, 3.0);
        let w = values(&[n, k], 6, 0.2);
        let bias = values(&[n], 7, 1.0);
        let residual = values(&[m, n], 8, 1.0);
        let want = expected(&x, &w, (m, k, n), &bias, &residual);
        let packed = PackedI8::from_linear_weight(&w, n, k);
        for &kernel in &kernels {
            for parallel in [true, false] {
                let mut got = vec![std::mem::MaybeUninit::new(f32::NAN); m * n];
                let seen = std::sync::Mutex::new(Vec::new());
                let post = |i: usize, j0: usize, row: &mut [f32]| {
                    seen.lock().unwrap().push((i, j0, row.len()));
                };
                matmul_quantized(
                    kernel,
                    (m, n),
                    &mut got,
                    (Some(&bias), Some(&residual)),
                    Some(&post),
                    &x,
                    &packed,
                    parallel,
                );
                // SAFETY: f32 is initialised (NaN to start with, overwritten by the product).
                let got: Vec<f32> = got.iter().map(|v| unsafe { v.assume_init() }).collect();
                assert_eq!(got, want, "{} {m}x{k}x{n}", kernel.name());
                let mut seen = seen.into_inner().unwrap();
                seen.sort();
                let covered: usize = seen.iter().map(|s| s.2).sum();
                assert_eq!(covered, m * n, "the post-op sees every element once");
                assert!(seen.iter().all(|&(i, j0, len)| i < m && j0 + len <= n));
            }
        }
    }
}
