//! Process-wide allocator settings.
//!
//! A training step or a request allocates and frees hundreds of tensors of a few MiB each.
//! glibc serves blocks that large with fresh `mmap`s and returns them on `free`, so every tensor
//! page-faults its memory in again (zeroed by the kernel, with TLB shootdowns on both cores):
//! a `perf` profile of a frame-DiT training step spent about a fifth of its time in page faults
//! and the kernel's page clearing. Keeping freed blocks in the heap lets the next tensor reuse
//! them; blocks above the heap's ceiling are kept by [`crate::large_blocks`].

use crate::large_blocks::LARGE_BLOCKS;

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

/// The freed memory at the top of an arena kept for reuse by a long-running server; above it,
/// `free` gives the top back ([`bound_resident_memory`]).
pub const SERVER_TRIM_THRESHOLD: usize = 8 << 20;

/// Bounds what a long-running server keeps resident beyond what it holds: at most `arenas`
/// arenas (glibc's default is 8 per core), and an arena's free top above
/// [`SERVER_TRIM_THRESHOLD`] given back on `free`. Each arena keeps its own freed memory, and
/// the top of a worker thread's arena is given back only by `free` past the trim threshold
/// (which [`keep_freed_memory`] raises to 1 GiB; no `malloc_trim` reaches it). A server whose
/// short-lived threads land on ever more arenas then holds the sum of every arena's peak,
/// growing for as long as it runs (a 20-minute soak: +20 % RSS with the heap in use flat).
/// Blocks up to 32 MiB still come from the heap. Takes effect only before a second thread
/// allocates: call it first thing.
pub fn bound_resident_memory(arenas: usize) {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; any positive count and threshold are
    // valid.
    unsafe {
        libc::mallopt(libc::M_ARENA_MAX, arenas.clamp(1, 1 << 10) as libc::c_int);
        libc::mallopt(libc::M_TRIM_THRESHOLD, SERVER_TRIM_THRESHOLD as libc::c_int);
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    let _ = arenas;
}

/// Gives the freed memory the allocator keeps (see [`keep_freed_memory`]) back to the kernel:
/// the top of every arena, and every whole free page inside them (glibc's `malloc_trim`).
/// Blocks in use are untouched; the next allocations fault their pages in again. A server calls
/// it every few seconds, so that its resident memory follows the work in flight rather than the
/// highest peak of concurrent work it ever had. Returns whether any memory went back.
/// The large blocks [`KeepLargeBlocks`](crate::large_blocks::KeepLargeBlocks) keeps go back too.
pub fn return_kept_memory() -> bool {
    let large = LARGE_BLOCKS.release_all() > 0;
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim takes each arena's lock in turn and only releases free pages.
    let trimmed = unsafe { libc::malloc_trim(0) == 1 };
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    let trimmed = false;
    large || trimmed
}

/// The process's resident memory in bytes (`/proc/self/statm`); `None` off Linux.
pub fn resident_bytes() -> Option<u64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    #[cfg(unix)]
    // SAFETY: sysconf only reads a system constant.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    #[cfg(not(unix))]
    let page = 4096;
    Some(pages * u64::try_from(page).ok()?)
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

/// The heap's usage over every arena, from glibc's `malloc_info` (which locks each arena in
/// turn: call it every few seconds, not per request); `None` where the allocator is not
/// glibc's. Not `mallinfo2`: that counts the main arena only, and the server's worker threads
/// allocate from arenas of their own.
pub fn heap_usage() -> Option<HeapUsage> {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // glibc counts the large blocks kept for reuse as mmapped, in use.
        let kept_large = LARGE_BLOCKS.kept_bytes() as u64;
        let usage = parse_malloc_info(&malloc_info_xml()?)?;
        Some(HeapUsage {
            in_use: usage.in_use.saturating_sub(kept_large),
            kept_free: usage.kept_free + kept_large,
        })
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    None
}

/// `malloc_info(0, ...)`'s XML, written into memory.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn malloc_info_xml() -> Option<String> {
    let mut buf: *mut libc::c_char = std::ptr::null_mut();
    let mut len: libc::size_t = 0;
    // SAFETY: open_memstream allocates `buf` and keeps `len` up to date until fclose; the
    // buffer is NUL-terminated, read once and freed here.
    unsafe {
        let stream = libc::open_memstream(&mut buf, &mut len);
        if stream.is_null() {
            return None;
        }
        let ok = libc::malloc_info(0, stream) == 0;
        libc::fclose(stream);
        if buf.is_null() {
            return None;
        }
        let text = std::ffi::CStr::from_ptr(buf).to_string_lossy().into_owned();
        libc::free(buf.cast());
        ok.then_some(text)
    }
}

/// The totals after the last arena of `malloc_info`'s XML: free bytes (`fast` and `rest`),
/// mmapped blocks (`mmap`) and what the arenas took from the system (`current`).
fn parse_malloc_info(xml: &str) -> Option<HeapUsage> {
    let totals = &xml[xml.rfind("</heap>").map_or(0, |i| i + "</heap>".len())..];
    let size = |tag: &str| -> Option<u64> {
        let at = totals.find(tag)? + tag.len();
        let rest = &totals[at..];
        let value = &rest[rest.find("size=\"")? + "size=\"".len()..];
        value[..value.find('"')?].parse().ok()
    };
    let free = size("<total type=\"fast\"")? + size("<total type=\"rest\"")?;
    let mmapped = size("<total type=\"mmap\"")?;
    let system = size("<system type=\"current\"")?;
    Some(HeapUsage {
        in_use: system.saturating_sub(free) + mmapped,
        kept_free: free,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Held by each test that measures the process's heap or resident memory: the test harness
    /// runs tests on parallel threads, and one test's 96 MiB of blocks and `mallopt` settings
    /// moved the other's heap figures (a CI run saw an 8 MiB block's release as 3 MiB).
    static PROCESS_MEMORY: std::sync::Mutex<()> = std::sync::Mutex::new(());

    fn measuring_process_memory() -> std::sync::MutexGuard<'static, ()> {
        PROCESS_MEMORY.lock().unwrap_or_else(|e| e.into_inner())
    }

    #[test]
    fn malloc_info_totals_are_read_after_the_last_arena() {
        let xml = r#"<malloc version="1">
<heap nr="0"><total type="fast" count="1" size="7"/><total type="rest" count="1" size="9"/>
<system type="current" size="100"/></heap>
<heap nr="1"><system type="current" size="50"/></heap>
<total type="fast" count="2" size="10"/>
<total type="rest" count="3" size="30"/>
<total type="mmap" count="1" size="1000"/>
<system type="current" size="150"/>
<system type="max" size="999"/>
</malloc>"#;
        let usage = parse_malloc_info(xml).unwrap();
        assert_eq!(
            usage,
            HeapUsage {
                in_use: 150 - 40 + 1000,
                kept_free: 40
            }
        );
        assert_eq!(parse_malloc_info("<malloc></malloc>"), None);
    }

    #[test]
    fn holding_a_block_shows_in_the_heap_in_use() {
        let _alone = measuring_process_memory();
        let Some(before) = heap_usage() else {
            println!("SKIPPED heap_usage: this allocator is not glibc's");
            return;
        };
        let block = std::hint::black_box(vec![1u8; 8 << 20]);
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

    #[test]
    fn returning_kept_memory_lowers_the_resident_memory() {
        let _alone = measuring_process_memory();
        let Some(start) = resident_bytes().filter(|_| heap_usage().is_some()) else {
            println!("SKIPPED return_kept_memory: this allocator is not glibc's on Linux");
            return;
        };
        keep_freed_memory();
        // 96 blocks of 1 MiB, under the mmap threshold; every other one stays held, so the
        // freed ones are holes inside the heap (as a server's are) that only a trim returns.
        let mut blocks: Vec<Vec<u8>> = (0..96).map(|i| vec![i as u8 | 1; 1 << 20]).collect();
        let held = resident_bytes().expect("read above");
        let holes: Vec<Vec<u8>> = (0..48)
            .map(|i| std::mem::take(&mut blocks[2 * i]))
            .collect();
        drop(std::hint::black_box(holes));
        let kept = resident_bytes().expect("read above");
        assert!(held >= start + (64 << 20), "{start} -> {held}");
        assert!(
            kept + (8 << 20) > held,
            "freed blocks are kept: {held} -> {kept}"
        );
        assert!(
            return_kept_memory(),
            "48 MiB of holes, and nothing returned"
        );
        let trimmed = resident_bytes().expect("read above");
        assert!(
            trimmed + (40 << 20) < kept,
            "{kept} -> {trimmed} after the trim"
        );
        drop(std::hint::black_box(blocks));
    }
}
