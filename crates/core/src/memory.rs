//! Process-wide allocator settings.
//!
//! A training step or a request allocates and frees hundreds of tensors of a few MiB each.
//! glibc serves blocks that large with fresh `mmap`s and returns them on `free`, so every tensor
//! page-faults its memory in again (zeroed by the kernel, with TLB shootdowns on both cores):
//! a `perf` profile of a frame-DiT training step spent about a fifth of its time in page faults
//! and the kernel's page clearing. Keeping freed blocks in the heap lets the next tensor reuse
//! them.

/// Serves blocks of up to 32 MiB (glibc's ceiling for this setting) from the heap and keeps
/// up to 1 GiB of freed memory at its top instead of returning it to the kernel. Calling it
/// again changes nothing; `unidwm` calls it first thing, and the trainer again for library
/// users.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters (under glibc's arena lock); both values
    // are within its range (the mmap threshold's maximum is 32 MiB on 64-bit).
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}

/// The allocator's view of the heap: what the program holds, and what is kept for reuse.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HeapUsage {
    /// Bytes in allocated blocks (heap and mmapped), summed over every arena.
    pub in_use: u64,
    /// Bytes freed and kept in the arenas for reuse (see [`keep_freed_memory`]): resident
    /// memory that is not a leak.
    pub kept_free: u64,
}

/// The heap's usage from glibc's `mallinfo2` (which locks each arena in turn: call it every
/// few seconds, not per request); `None` where the allocator is not glibc's.
pub fn heap_usage() -> Option<HeapUsage> {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallinfo2 only reads the allocator's statistics.
        let info = unsafe { libc::mallinfo2() };
        Some(HeapUsage {
            in_use: (info.uordblks + info.hblkhd) as u64,
            kept_free: info.fordblks as u64,
        })
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn holding_a_block_shows_in_the_heap_in_use() {
        let Some(before) = heap_usage() else {
            println!("SKIPPED heap_usage: this allocator is not glibc's");
            return;
        };
        let block = vec![1u8; 8 << 20];
        let held = heap_usage().expect("glibc, as above");
        assert!(
            held.in_use >= before.in_use + (8 << 20) - (1 << 20),
            "{before:?} -> {held:?}"
        );
        drop(block);
        let after = heap_usage().expect("glibc, as above");
        assert!(
            after.in_use + (4 << 20) < held.in_use,
            "{held:?} -> {after:?}"
        );
    }
}
