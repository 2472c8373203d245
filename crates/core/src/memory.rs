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
