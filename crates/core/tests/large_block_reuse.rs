//! `KeepLargeBlocks` as the process's allocator (in a process of its own): a freed block above
//! glibc's mmap ceiling serves the next tensor of its size without faulting its pages in again,
//! and `return_kept_memory` gives it back.

use unidwm_core::large_blocks::{KeepLargeBlocks, LARGE_BLOCKS};
use unidwm_core::memory::return_kept_memory;

#[global_allocator]
static ALLOCATOR: KeepLargeBlocks = KeepLargeBlocks;

/// Minor page faults of this process so far; `None` where `getrusage` does not count them.
fn minor_faults() -> Option<i64> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: getrusage fills the zeroed struct it is given.
        let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
        (unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) } == 0).then_some(usage.ru_minflt)
    }
    #[cfg(not(target_os = "linux"))]
    None
}

/// Faults taken while allocating and writing a tensor of `bytes`, kept alive until after the
/// count (so its block is free again afterwards).
fn faults_of_a_tensor(bytes: usize) -> i64 {
    let before = minor_faults().expect("checked by the caller");
    let tensor = std::hint::black_box(vec![1u8; bytes]);
    let after = minor_faults().expect("checked by the caller");
    drop(tensor);
    after - before
}

#[test]
fn a_large_tensor_reuses_the_pages_of_the_last_one_of_its_size() {
    if minor_faults().is_none() {
        println!("SKIPPED large block reuse: no fault counts from getrusage here");
        return;
    }
    const BYTES: usize = 96 << 20;
    let pages = (BYTES / 4096) as i64;
    let first = faults_of_a_tensor(BYTES);
    assert!(
        first > pages / 2,
        "a new block faults its pages in: {first}"
    );
    assert!(
        LARGE_BLOCKS.kept_bytes() >= BYTES,
        "the freed block is kept"
    );
    let again = faults_of_a_tensor(BYTES - (1 << 20));
    assert!(
        again < pages / 50,
        "the kept block's pages are resident: {again} faults"
    );
    assert!(return_kept_memory(), "a kept block to give back");
    assert_eq!(LARGE_BLOCKS.kept_bytes(), 0);
    let after_return = faults_of_a_tensor(BYTES);
    assert!(
        after_return > pages / 2,
        "given back, so faulted in afresh: {after_return}"
    );
}
