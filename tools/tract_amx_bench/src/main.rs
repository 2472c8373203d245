//! tract-linalg 0.23's AMX bf16 kernel (avx512amx_mmm_f32_16x16, f32 in / f32 out, bf16 at
//! pack time) on unidwm's GEMM shapes, one thread, pre-packed A and B as in tract's own
//! `benches/amx_f32.rs`, plus the store of C.
use std::time::Instant;
use tract_data::internal::*;
use tract_linalg::mmm::{AsInputValue, FusedSpec};

fn main() {
    use tract_linalg::x86_64::amx_bf16::has_amx_bf16;
    use tract_linalg::x86_64::mmm::*;
    assert!(has_amx_bf16(), "no AMX bf16");
    for &(m, k, n) in &[(1344usize, 768usize, 3072usize), (1344, 3072, 768), (2048, 2048, 2048)] {
        let mmm = avx512amx_mmm_f32_16x16.mmm();
        let a = Tensor::zero_dt(DatumType::F32, &[m, k]).unwrap();
        let b = Tensor::zero_dt(DatumType::F32, &[k, n]).unwrap();
        let (pack_a, pack_b) = &mmm.packings()[1];
        let pa = pack_a.prepare_one(&a, 1, 0).unwrap();
        let pb = pack_b.prepare_one(&b, 0, 1).unwrap();
        let mut c = Tensor::zero_dt(DatumType::F32, &[m, n]).unwrap();
        let store = unsafe { mmm.c_view(Some(0), Some(1)).wrap(&c.view_mut()) };
        let mut scratch = unsafe { mmm.allocate_scratch_space() };
        let mut times = vec![];
        for _ in 0..7 {
            let t = Instant::now();
            unsafe {
                mmm.run_with_scratch_space(
                    m,
                    n,
                    scratch.as_mut(),
                    &[
                        FusedSpec::AddMatMul {
                            a: AsInputValue::Borrowed(&*pa),
                            b: AsInputValue::Borrowed(&*pb),
                            packing: 1,
                        },
                        FusedSpec::Store(store),
                    ],
                )
                .unwrap()
            };
            times.push(t.elapsed().as_secs_f64());
        }
        times.sort_by(f64::total_cmp);
        let s = times[times.len() / 2];
        println!("{{\"m\":{m},\"k\":{k},\"n\":{n},\"kernel\":\"tract-amx-bf16\",\"threads\":1,\"median_s\":{s},\"gflops\":{}}}", 2.0 * (m * n * k) as f64 / s / 1e9);
    }
}
