//! A global allocator that keeps freed blocks too large for glibc's heap, for the next tensor
//! of the same size.
//!
//! glibc serves every block above its mmap ceiling (32 MiB, the most
//! [`keep_freed_memory`](crate::memory::keep_freed_memory) can raise the threshold to) with a
//! fresh `mmap` and unmaps it on `free`. DC-AE at 4 x 224 x 384 holds activations of 176 MiB at
//! full resolution, one per layer, so each layer faulted its output in page by page, zeroed by
//! the kernel: `unidwm bench` on DC-AE spent a fifth of its CPU time in the kernel's page
//! handling (6.7 million minor faults for three encodes and three decodes). A layer's output
//! has the size of the layer before it, so a freed block of the same size class serves it.
//!
//! Installed by the binary (`#[global_allocator] static A: KeepLargeBlocks = KeepLargeBlocks;`);
//! everything below [`LARGE_BLOCK`] goes to the system allocator untouched.
//! [`return_kept_memory`](crate::memory::return_kept_memory) gives the kept blocks back.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// Blocks from this size up are kept: glibc's mmap ceiling, below which its heap keeps them.
pub const LARGE_BLOCK: usize = 32 << 20;

/// At most this many bytes of freed large blocks are kept (the heap's trim threshold, too).
pub const KEPT_LARGE_BYTES: usize = 1 << 30;

/// Kept blocks are page-aligned; a layout asking for more goes to the system allocator.
const BLOCK_ALIGN: usize = 4096;

/// How many freed blocks can wait at once.
const SLOTS: usize = 32;

/// The size a large request is served with: rounded up to an eighth of its power of two, so
/// tensors whose sizes differ by a few rows share blocks. The rounding costs address space, not
/// memory: pages past the request are touched only by a later, larger request of the class.
pub fn block_capacity(size: usize) -> usize {
    let step = (size.next_power_of_two() / 8).max(BLOCK_ALIGN);
    size.div_ceil(step) * step
}

/// One freed block waiting for reuse; `capacity == 0` marks an empty slot.
#[derive(Clone, Copy)]
struct Slot {
    address: usize,
    capacity: usize,
    /// When it was freed, in the cache's own count: the oldest goes first.
    freed_at: u64,
}

const EMPTY: Slot = Slot {
    address: 0,
    capacity: 0,
    freed_at: 0,
};

struct Slots {
    slots: [Slot; SLOTS],
    clock: u64,
}

/// The freed large blocks, at most `limit` bytes of them.
pub struct LargeBlockCache {
    slots: Mutex<Slots>,
    kept: AtomicUsize,
    limit: usize,
}

/// The cache the global allocator [`KeepLargeBlocks`] keeps its blocks in.
pub static LARGE_BLOCKS: LargeBlockCache = LargeBlockCache::new(KEPT_LARGE_BYTES);

impl LargeBlockCache {
    pub const fn new(limit: usize) -> Self {
        Self {
            slots: Mutex::new(Slots {
                slots: [EMPTY; SLOTS],
                clock: 0,
            }),
            kept: AtomicUsize::new(0),
            limit,
        }
    }

    /// Bytes of freed blocks kept now.
    pub fn kept_bytes(&self) -> usize {
        self.kept.load(Ordering::Relaxed)
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Slots> {
        // The slots are plain numbers, consistent between statements: a panic elsewhere while
        // the lock was held leaves nothing half-written.
        self.slots.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A kept block of `capacity` bytes, taken out of the cache; null when there is none.
    fn take(&self, capacity: usize) -> *mut u8 {
        let mut slots = self.lock();
        let Some(slot) = slots.slots.iter_mut().find(|s| s.capacity == capacity) else {
            return std::ptr::null_mut();
        };
        let address = slot.address;
        *slot = EMPTY;
        self.kept.fetch_sub(capacity, Ordering::Relaxed);
        address as *mut u8
    }

    /// Keeps a freed block, giving back the oldest kept ones (or this one) to stay within the
    /// limit; what is given back is unmapped after the lock is released.
    fn keep(&self, address: usize, capacity: usize) {
        let mut release = [EMPTY; SLOTS + 1];
        let mut released = 0;
        {
            let mut slots = self.lock();
            if capacity > self.limit {
                release[0] = Slot {
                    address,
                    capacity,
                    freed_at: 0,
                };
                released = 1;
            } else {
                while self.kept.load(Ordering::Relaxed) + capacity > self.limit
                    || !slots.slots.iter().any(|s| s.capacity == 0)
                {
                    let oldest = oldest_slot(&slots.slots);
                    release[released] = std::mem::replace(&mut slots.slots[oldest], EMPTY);
                    self.kept
                        .fetch_sub(release[released].capacity, Ordering::Relaxed);
                    released += 1;
                }
                slots.clock += 1;
                let freed_at = slots.clock;
                let empty = slots.slots.iter().position(|s| s.capacity == 0);
                slots.slots[empty.expect("made room above")] = Slot {
                    address,
                    capacity,
                    freed_at,
                };
                self.kept.fetch_add(capacity, Ordering::Relaxed);
            }
        }
        for slot in &release[..released] {
            // SAFETY: every kept block came from `System.alloc` with this layout (see `alloc`).
            unsafe { System.dealloc(slot.address as *mut u8, block_layout(slot.capacity)) };
        }
    }

    /// Gives every kept block back to the system; returns the bytes given back.
    pub fn release_all(&self) -> usize {
        let taken = std::mem::replace(&mut self.lock().slots, [EMPTY; SLOTS]);
        let mut bytes = 0;
        for slot in taken.iter().filter(|s| s.capacity != 0) {
            self.kept.fetch_sub(slot.capacity, Ordering::Relaxed);
            bytes += slot.capacity;
            // SAFETY: as in `keep`.
            unsafe { System.dealloc(slot.address as *mut u8, block_layout(slot.capacity)) };
        }
        bytes
    }

    /// [`GlobalAlloc::alloc`] through the cache.
    ///
    /// # Safety
    /// As `GlobalAlloc::alloc`.
    pub unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if !is_kept(layout) {
            // SAFETY: forwarded as given.
            return unsafe { System.alloc(layout) };
        }
        let capacity = block_capacity(layout.size());
        let kept = self.take(capacity);
        if !kept.is_null() {
            return kept;
        }
        // SAFETY: the layout is non-zero in size (at least LARGE_BLOCK) with a valid alignment.
        unsafe { System.alloc(block_layout(capacity)) }
    }

    /// [`GlobalAlloc::alloc_zeroed`] through the cache: a kept block is cleared here, a new
    /// one comes zeroed from the system (fresh pages, not written twice).
    ///
    /// # Safety
    /// As `GlobalAlloc::alloc_zeroed`.
    pub unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if !is_kept(layout) {
            // SAFETY: forwarded as given.
            return unsafe { System.alloc_zeroed(layout) };
        }
        let capacity = block_capacity(layout.size());
        let kept = self.take(capacity);
        if kept.is_null() {
            // SAFETY: as in `alloc`.
            return unsafe { System.alloc_zeroed(block_layout(capacity)) };
        }
        // SAFETY: the kept block holds `capacity >= layout.size()` bytes, now owned by the
        // caller.
        unsafe { kept.write_bytes(0, layout.size()) };
        kept
    }

    /// [`GlobalAlloc::dealloc`] through the cache.
    ///
    /// # Safety
    /// As `GlobalAlloc::dealloc`: `ptr` came from this cache's `alloc` with `layout`.
    pub unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if is_kept(layout) {
            self.keep(ptr as usize, block_capacity(layout.size()));
        } else {
            // SAFETY: forwarded as given; `alloc` sent this layout to the system too.
            unsafe { System.dealloc(ptr, layout) }
        }
    }

    /// [`GlobalAlloc::realloc`] through the cache: a block that stays in its size class stays
    /// where it is.
    ///
    /// # Safety
    /// As `GlobalAlloc::realloc`.
    pub unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY (for every unsafe call below): the caller's guarantees for `ptr` and `layout`,
        // and `new_size` rounded to `layout.align()` does not overflow (realloc's contract).
        let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        match (is_kept(layout), is_kept(new_layout)) {
            (false, false) => unsafe { System.realloc(ptr, layout, new_size) },
            (true, true) if block_capacity(layout.size()) == block_capacity(new_size) => ptr,
            _ => {
                let moved = unsafe { self.alloc(new_layout) };
                if !moved.is_null() {
                    let common = layout.size().min(new_size);
                    unsafe { std::ptr::copy_nonoverlapping(ptr, moved, common) };
                    unsafe { self.dealloc(ptr, layout) };
                }
                moved
            }
        }
    }
}

fn is_kept(layout: Layout) -> bool {
    layout.size() >= LARGE_BLOCK && layout.align() <= BLOCK_ALIGN
}

fn block_layout(capacity: usize) -> Layout {
    Layout::from_size_align(capacity, BLOCK_ALIGN).expect("a page-aligned block below isize::MAX")
}

fn oldest_slot(slots: &[Slot]) -> usize {
    (0..slots.len())
        .filter(|&i| slots[i].capacity != 0)
        .min_by_key(|&i| slots[i].freed_at)
        .expect("only called while a slot is taken")
}

/// The global allocator: the system's, with freed blocks of [`LARGE_BLOCK`] and up kept in
/// [`LARGE_BLOCKS`].
pub struct KeepLargeBlocks;

// SAFETY: every method forwards to the cache, which hands out each block to one owner at a
// time (a block is either held by its caller or in exactly one slot).
unsafe impl GlobalAlloc for KeepLargeBlocks {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: forwarded under the same contract.
        unsafe { LARGE_BLOCKS.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        // SAFETY: forwarded under the same contract.
        unsafe { LARGE_BLOCKS.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded under the same contract.
        unsafe { LARGE_BLOCKS.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: forwarded under the same contract.
        unsafe { LARGE_BLOCKS.realloc(ptr, layout, new_size) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MIB: usize = 1 << 20;

    #[test]
    fn sizes_round_up_to_an_eighth_of_their_power_of_two() {
        assert_eq!(block_capacity(32 * MIB), 32 * MIB);
        assert_eq!(block_capacity(32 * MIB + 1), 40 * MIB);
        assert_eq!(block_capacity(176 * MIB), 192 * MIB);
        assert_eq!(block_capacity(100 * MIB), 112 * MIB);
        for size in [33 * MIB, 47 * MIB + 5, 200 * MIB, 999 * MIB] {
            let capacity = block_capacity(size);
            assert!(capacity >= size && capacity - size <= size / 4, "{size}");
            assert_eq!(capacity % BLOCK_ALIGN, 0);
        }
    }
}
