//! The AVX512-BF16 kernel on the same packed panels: each B line is one `vdpbf16ps` operand
//! (16 columns x one k pair), each A pair is broadcast; 8 rows x 32 columns per pass.

use super::layout::Line;

pub fn block(a: *const Line, b: *const Line, kblocks: usize, c: &mut [f32; 1024]) {
    // SAFETY: `Kernel::Avx512Bf16` is only handed out when the CPU has AVX512F and
    // AVX512-BF16; the pointers cover the packed panels (see `amx::block`).
    unsafe { block_impl(a, b, kblocks, c) }
}

#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn block_impl(a: *const Line, b: *const Line, kblocks: usize, c: &mut [f32; 1024]) {
    use std::arch::x86_64::*;
    for g in 0..4 {
        let mut acc = [[_mm512_setzero_ps(); 2]; 8];
        for kb in 0..kblocks {
            let ap = a.add(kb * 32 + g * 8) as *const i32;
            let bp = b.add(kb * 32) as *const __m512i;
            for kp in 0..16 {
                let b0: __m512bh = std::mem::transmute(_mm512_load_si512(bp.add(kp)));
                let b1: __m512bh = std::mem::transmute(_mm512_load_si512(bp.add(16 + kp)));
                for (r, acc) in acc.iter_mut().enumerate() {
                    let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(*ap.add(r * 16 + kp)));
                    acc[0] = _mm512_dpbf16_ps(acc[0], av, b0);
                    acc[1] = _mm512_dpbf16_ps(acc[1], av, b1);
                }
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            let row = c.as_mut_ptr().add((g * 8 + r) * 32);
            _mm512_storeu_ps(row, acc[0]);
            _mm512_storeu_ps(row.add(16), acc[1]);
        }
    }
}
