//! `bound_resident_memory` in a process of its own (allocator settings are process-wide): a
//! worker thread's peak goes back to the kernel when it frees it, where `keep_freed_memory`
//! alone keeps up to 1 GiB of it resident.

use unidwm_core::memory::{
    bound_resident_memory, heap_usage, keep_freed_memory, resident_bytes, SERVER_TRIM_THRESHOLD,
};

#[test]
fn a_worker_threads_freed_peak_leaves_the_resident_memory() {
    let Some(start) = resident_bytes().filter(|_| heap_usage().is_some()) else {
        println!("SKIPPED bound_resident_memory: this allocator is not glibc's on Linux");
        return;
    };
    keep_freed_memory();
    bound_resident_memory(2);
    // 96 MiB in 1 MiB blocks (under the 32 MiB mmap threshold: heap, not mmap), touched, then
    // freed newest first, so that they merge into the arena's top.
    let peak = std::thread::spawn(|| {
        let blocks: Vec<Vec<u8>> = (0..96).map(|i| vec![i as u8 | 1; 1 << 20]).collect();
        let peak = resident_bytes().expect("read above");
        for block in blocks.into_iter().rev() {
            drop(std::hint::black_box(block));
        }
        peak
    })
    .join()
    .unwrap();
    let after = resident_bytes().expect("read above");
    assert!(peak >= start + (80 << 20), "{start} -> {peak}");
    let kept = after.saturating_sub(start);
    assert!(
        kept <= (SERVER_TRIM_THRESHOLD as u64) + (8 << 20),
        "{} MiB of the 96 MiB peak still resident",
        kept >> 20
    );
}
