//! [`with_best_simd!`]: the crate's one macro shared across modules, below every module that
//! uses it (the f32 kernels of `ops` and `conv`, and the bf16 GEMM's packing), imported by
//! path as `use crate::simd::with_best_simd;`.

/// Runs `body` compiled for AVX-512 when the CPU has it (Candle's own build targets baseline
/// x86-64), so that plain loops over f32 slices vectorise 16 wide.
macro_rules! with_best_simd {
    ($body:expr) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f,avx512dq,avx512vl,avx2,fma")]
            unsafe fn avx512<R>(f: impl FnOnce() -> R) -> R {
                f()
            }
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
                f()
            }
            if std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU supports the enabled features (checked just above).
                unsafe { avx512(|| $body) }
            } else if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
            {
                // SAFETY: as above.
                unsafe { avx2(|| $body) }
            } else {
                $body
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            $body
        }
    }};
}

pub(crate) use with_best_simd;
