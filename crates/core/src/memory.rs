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

/// The heap's usage over every arena, from glibc's `malloc_info` (which locks each arena in
/// turn: call it every few seconds, not per request); `None` where the allocator is not
/// glibc's. Not `mallinfo2`: that counts the main arena only, and the server's worker threads
/// allocate from arenas of their own.
pub fn heap_usage() -> Option<HeapUsage> {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        parse_malloc_info(&malloc_info_xml()?)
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
}
