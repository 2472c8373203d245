//! The engine's batching under bf16 GEMMs (the default where the CPU has AMX or AVX512-BF16):
//! batched answers are still bit for bit the serial ones. Its own test binary, because the
//! GEMM precision is process-wide.

mod engine_support;

#[tokio::test]
async fn mixed_requests_share_every_stage_with_serial_results_under_bf16() {
    match unidwm::bf16::Precision::Bf16.resolve() {
        Ok(compute) => unidwm::bf16::set_global(compute),
        Err(why) => {
            eprintln!("skipped: this CPU has no bf16 GEMM ({why})");
            return;
        }
    }
    engine_support::mixed_requests_share_every_stage_with_serial_results().await;
}
