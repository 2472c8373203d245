use super::*;
use crate::precision::features;
use crate::testing::each_compute;

/// Deterministic values in [-1, 1).
fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

fn round(x: f32) -> f64 {
    from_bf16(to_bf16(x)) as f64
}

/// Strided matrix: element (i, j) at `i * rs + j * cs` of `data`.
struct Mat {
    data: Vec<f32>,
    rs: isize,
    cs: isize,
}

/// How a test matrix is laid out in memory.
#[derive(Clone, Copy, Debug)]
enum Layout {
    /// Row-major (with padding at each row's end).
    Rows,
    /// Column-major: a transposed matrix.
    Cols,
    /// Neither stride is 1 (every other element of a wider buffer).
    Strided,
}
use Layout::*;

impl Mat {
    fn with_layout(rows: usize, cols: usize, layout: Layout, seed: u64) -> Self {
        match layout {
            Rows => Self::new(rows, cols, false, 3, seed),
            Cols => Self::new(rows, cols, true, 5, seed),
            Strided => {
                let rs = 2 * cols + 3;
                Mat {
                    data: values(rows * rs, seed),
                    rs: rs as isize,
                    cs: 2,
                }
            }
        }
    }

    /// Row-major or column-major, with `pad` extra elements per line (a strided view).
    fn new(rows: usize, cols: usize, transposed: bool, pad: usize, seed: u64) -> Self {
        let (lines, len) = if transposed {
            (cols, rows)
        } else {
            (rows, cols)
        };
        let data = values(lines * (len + pad), seed);
        let ld = (len + pad) as isize;
        let (rs, cs) = if transposed { (1, ld) } else { (ld, 1) };
        Mat { data, rs, cs }
    }
    fn at(&self, i: usize, j: usize) -> f32 {
        self.data[(i as isize * self.rs + j as isize * self.cs) as usize]
    }

    /// The matrix as a GEMM operand.
    fn operand(&self) -> StridedMatrix<*const f32> {
        StridedMatrix::new(self.data.as_ptr(), self.cs, self.rs)
    }
}

/// Checks `matmul` against an f64 product of the bf16-rounded inputs, so the only
/// difference allowed is f32 accumulation order.
#[allow(clippy::too_many_arguments)]
fn check(
    compute: Compute,
    m: usize,
    n: usize,
    k: usize,
    a_t: Layout,
    b_t: Layout,
    read_dst: bool,
    parallel: bool,
) {
    let a = Mat::with_layout(m, k, a_t, (m * 31 + k) as u64);
    let b = Mat::with_layout(k, n, b_t, (n * 17 + k) as u64 + 7);
    // Output with a row stride wider than n, to check nothing outside is touched.
    let ld = n + 2;
    let init = values(m * ld, 99);
    let mut dst = init.clone();
    let (alpha, beta) = (0.5f32, 1.25f32);
    let par = if parallel {
        gemm::Parallelism::Rayon(2)
    } else {
        gemm::Parallelism::None
    };
    // The kernels themselves (bf16 packs rhs per call in `matmul`, into `matmul_packed`).
    let dst_operand = StridedMatrix::new(dst.as_mut_ptr(), 1, ld as isize);
    unsafe {
        matmul(
            compute,
            m,
            n,
            k,
            dst_operand,
            read_dst,
            a.operand(),
            b.operand(),
            alpha,
            beta,
            par,
        )
    };
    // int8 quantises linear layers only: its `matmul` is the f32 one.
    let quant = matches!(compute, Compute::Bf16(_));
    for i in 0..m {
        for j in 0..ld {
            let got = dst[i * ld + j];
            if j >= n {
                assert_eq!(got, init[i * ld + j], "wrote outside at ({i}, {j})");
                continue;
            }
            let (mut exact, mut mag) = (0f64, 0f64);
            // Without a prior dst the bf16 path rounds `beta * lhs` (beta folded into the
            // packed lhs); with one it scales the f32 results.
            let folded = quant && !read_dst;
            for p in 0..k {
                let (x, y) = if folded {
                    (round(beta * a.at(i, p)), round(b.at(p, j)))
                } else if quant {
                    (round(a.at(i, p)), round(b.at(p, j)))
                } else {
                    (a.at(i, p) as f64, b.at(p, j) as f64)
                };
                exact += x * y;
                mag += (x * y).abs();
            }
            let prior = if read_dst {
                alpha as f64 * init[i * ld + j] as f64
            } else {
                0.0
            };
            let want = prior + if folded { exact } else { beta as f64 * exact };
            let tol = 1e-6 * (1.0 + beta as f64 * mag) * (k as f64).sqrt().max(1.0);
            assert!(
                (got as f64 - want).abs() <= tol,
                "{compute} m={m} n={n} k={k} a={a_t:?} b={b_t:?} at ({i},{j}): {got} vs {want}"
            );
        }
    }
}

/// Runs `check` on each bf16 kernel here, with a `SKIPPED` line for each one missing.
fn each_kernel(test: &str, mut check: impl FnMut(Kernel)) {
    each_compute(test, |compute| {
        if let Some(k) = compute.kernel() {
            check(k)
        }
    });
}

#[test]
fn ragged_strided_and_transposed_shapes_match_f64() {
    let shapes = [
        (1, 1, 1),
        (1, 17, 1),
        (5, 1, 40),
        (33, 47, 1),
        (32, 32, 32),
        (31, 33, 63),
        (67, 70, 100),
        (130, 290, 65),
        (16, 16, 768),
        // Whole blocks over several k chunks (8 blocks of 32 a chunk).
        (64, 64, 600),
    ];
    each_compute(
        "ragged_strided_and_transposed_shapes_match_f64",
        |compute| {
            for &(m, n, k) in &shapes {
                for a_t in [Rows, Cols, Strided] {
                    for b_t in [Rows, Cols, Strided] {
                        check(compute, m, n, k, a_t, b_t, true, m > 100);
                    }
                }
                check(compute, m, n, k, Rows, Cols, false, true);
            }
        },
    );
}

#[test]
fn bf16_rounding_is_nearest_even() {
    assert_eq!(to_bf16(1.0), 0x3f80);
    // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties to the even mantissa (1.0).
    assert_eq!(to_bf16(1.0 + 1.0 / 256.0), 0x3f80);
    // 1 + 3 * 2^-8 is halfway between 1 + 2^-7 and 1 + 2^-6: ties up to even.
    assert_eq!(to_bf16(1.0 + 3.0 / 256.0), 0x3f82);
    assert_eq!(to_bf16(-2.0), 0xc000);
    assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
    assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
    assert_eq!(from_bf16(to_bf16(f32::MAX)), f32::INFINITY);
}

#[test]
fn a_rows_result_does_not_depend_on_the_rows_beside_it() {
    // 29 rows alone (one edge block) against the same rows as the top of 58 (a whole block
    // and an edge): with a bias in dst, bit for bit, so batched requests equal serial ones.
    let (out_f, in_f) = (70, 90);
    let x = values(58 * in_f, 3);
    let w = values(out_f * in_f, 4);
    let bias = values(out_f, 5);
    let packed = PackedB::from_linear_weight(&w, out_f, in_f);
    each_kernel(
        "a_rows_result_does_not_depend_on_the_rows_beside_it",
        |kernel| {
            let run = |m: usize| {
                let mut y: Vec<f32> = (0..m).flat_map(|_| bias.iter().copied()).collect();
                matmul_packed_row_major(kernel, (m, out_f), &mut y, true, &x, &packed, true);
                y
            };
            let (alone, together) = (run(29), run(58));
            assert_eq!(alone[..], together[..29 * out_f], "{kernel:?}");
        },
    );
}

/// `matmul_packed_sum` is the plain product with its addends added after, bit for bit, in
/// whole blocks (written by the kernel) and edge ones (through the scratch block) alike, and a
/// row's result does not depend on the rows beside it.
#[test]
fn a_sum_is_the_product_plus_its_addends_added_after() {
    let (n, k) = (70, 300);
    let x = values(64 * k, 6);
    let w = values(n * k, 7);
    let bias = values(n, 8);
    let residual = values(64 * n, 9);
    let packed = PackedB::from_linear_weight(&w, n, k);
    each_kernel(
        "a_sum_is_the_product_plus_its_addends_added_after",
        |kernel| {
            let sum = |m: usize, bias: Option<&[f32]>, residual: Option<&[f32]>| {
                let mut y = vec![std::mem::MaybeUninit::new(f32::NAN); m * n];
                let addends = (bias, residual);
                matmul_packed_sum(
                    kernel,
                    (m, n),
                    &mut y,
                    addends,
                    None,
                    RowsIn::F32(&x),
                    &packed,
                    true,
                );
                y.iter()
                    .map(|v| unsafe { v.assume_init() })
                    .collect::<Vec<f32>>()
            };
            let mut product = vec![0f32; 64 * n];
            matmul_packed_row_major(kernel, (64, n), &mut product, false, &x, &packed, true);
            assert_eq!(sum(64, None, None), product, "{kernel:?}: no addend");
            let with_bias: Vec<f32> = (0..64 * n).map(|i| bias[i % n] + product[i]).collect();
            assert_eq!(sum(64, Some(&bias), None), with_bias, "{kernel:?}: bias");
            let with_residual: Vec<f32> = (0..64 * n).map(|i| residual[i] + product[i]).collect();
            assert_eq!(
                sum(64, None, Some(&residual)),
                with_residual,
                "{kernel:?}: residual"
            );
            let with_both: Vec<f32> = (0..64 * n)
                .map(|i| (residual[i] + bias[i % n]) + product[i])
                .collect();
            let both = sum(64, Some(&bias), Some(&residual));
            assert_eq!(both, with_both, "{kernel:?}: residual and bias");
            let alone = sum(29, Some(&bias), Some(&residual));
            assert_eq!(alone[..], both[..29 * n], "{kernel:?}: 29 rows alone");
        },
    );
}

/// An lhs already in bf16 rows (`RowsIn::Bf16`, padded to whole panels) gives the bits the
/// f32 rows it rounds give, and the post-op sees every output row once, with its position.
#[test]
fn bf16_rows_in_match_f32_rows_and_the_post_sees_positions() {
    let (m, n, k) = (45, 300, 320);
    let x = values(m * k, 10);
    let w = values(n * k, 11);
    let bias = values(n, 12);
    let packed = PackedB::from_linear_weight(&w, n, k);
    let mut rows = vec![0u16; m.next_multiple_of(32) * k];
    round_into(&x, &mut rows[..m * k]);
    each_kernel(
        "bf16_rows_in_match_f32_rows_and_the_post_sees_positions",
        |kernel| {
            let seen = std::sync::Mutex::new(vec![0u32; m * n]);
            let post = |i: usize, j0: usize, row: &mut [f32]| {
                let mut seen = seen.lock().unwrap();
                for (j, v) in row.iter_mut().enumerate() {
                    seen[i * n + j0 + j] += 1;
                    *v = -*v;
                }
            };
            let run = |lhs: RowsIn<'_>, post: Option<RowPost<'_>>| {
                let mut y = vec![std::mem::MaybeUninit::new(f32::NAN); m * n];
                matmul_packed_sum(
                    kernel,
                    (m, n),
                    &mut y,
                    (Some(&bias), None),
                    post,
                    lhs,
                    &packed,
                    true,
                );
                y.iter()
                    .map(|v| unsafe { v.assume_init() })
                    .collect::<Vec<f32>>()
            };
            let from_f32 = run(RowsIn::F32(&x), None);
            assert_eq!(run(RowsIn::Bf16(&rows), None), from_f32, "{kernel:?}");
            let negated: Vec<f32> = from_f32.iter().map(|v| -v).collect();
            assert_eq!(
                run(RowsIn::Bf16(&rows), Some(&post)),
                negated,
                "{kernel:?}: post"
            );
            assert!(
                seen.lock().unwrap().iter().all(|&c| c == 1),
                "{kernel:?}: rows seen once"
            );
        },
    );
}

#[test]
fn prepacked_weights_match_per_call_packing() {
    let (m, out_f, in_f) = (45, 70, 90);
    let x = values(m * in_f, 1);
    let w = values(out_f * in_f, 2);
    let packed = PackedB::from_linear_weight(&w, out_f, in_f);
    each_kernel("prepacked_weights_match_per_call_packing", |kernel| {
        let mut y1 = vec![0f32; m * out_f];
        let mut y2 = vec![0f32; m * out_f];
        matmul_packed_row_major(kernel, (m, out_f), &mut y1, false, &x, &packed, true);
        unsafe {
            matmul(
                Compute::Bf16(kernel),
                m,
                out_f,
                in_f,
                StridedMatrix::new(y2.as_mut_ptr(), 1, out_f as isize),
                false,
                StridedMatrix::new(x.as_ptr(), 1, in_f as isize),
                StridedMatrix::new(w.as_ptr(), in_f as isize, 1),
                0.0,
                1.0,
                gemm::Parallelism::None,
            );
        }
        assert_eq!(y1, y2, "{kernel:?}");
    });
}

#[test]
fn the_kernels_agree() {
    let kernels = features().kernels();
    if kernels.len() < 2 {
        println!("SKIPPED the_kernels_agree: it needs two bf16 kernels, this CPU has {kernels:?}");
        return;
    }
    let (m, n, k) = (77, 91, 300);
    let x = values(m * k, 3);
    let w = values(n * k, 4);
    let packed = PackedB::from_linear_weight(&w, n, k);
    let run = |kernel| {
        let mut y = vec![0f32; m * n];
        matmul_packed_row_major(kernel, (m, n), &mut y, false, &x, &packed, true);
        y
    };
    let (a, b) = (run(kernels[0]), run(kernels[1]));
    let worst = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(worst < 1e-4, "kernels differ by {worst}");
}

#[test]
fn two_threads_use_tiles_at_once() {
    if !features().amx {
        println!("SKIPPED two_threads_use_tiles_at_once: this CPU (or its OS) lacks amx");
        return;
    }
    // Different shapes per thread, each repeated, each checked: tile state is per thread,
    // so neither may see the other's configuration or data.
    let threads: Vec<_> = [(70usize, 50usize, 200usize), (33, 129, 65)]
        .into_iter()
        .map(|(m, n, k)| {
            std::thread::spawn(move || {
                for _ in 0..20 {
                    check(Compute::Bf16(Kernel::Amx), m, n, k, Rows, Cols, true, false);
                }
            })
        })
        .collect();
    for t in threads {
        t.join().expect("tile thread panicked");
    }
}
