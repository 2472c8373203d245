//! The cache behind `KeepLargeBlocks`, on caches of its own (in a process of its own: the
//! blocks are large enough to move the resident-memory checks of `memory`'s tests).

use std::alloc::Layout;

use unidwm_core::large_blocks::LargeBlockCache;

const MIB: usize = 1 << 20;

fn layout(size: usize) -> Layout {
    Layout::from_size_align(size, 64).unwrap()
}

#[test]
fn a_freed_large_block_serves_the_next_request_of_its_class() {
    let cache = LargeBlockCache::new(256 * MIB);
    // SAFETY: each block is freed once, with the layout it was allocated with.
    unsafe {
        let a = cache.alloc(layout(40 * MIB));
        assert!(!a.is_null());
        a.write_bytes(7, 40 * MIB);
        cache.dealloc(a, layout(40 * MIB));
        assert_eq!(cache.kept_bytes(), 40 * MIB);
        // 39 MiB rounds to the same 40 MiB class: the same block.
        let b = cache.alloc(layout(39 * MIB));
        assert_eq!(b, a);
        assert_eq!(cache.kept_bytes(), 0);
        // Zeroed on request, though kept with its old bytes.
        cache.dealloc(b, layout(39 * MIB));
        let b = cache.alloc_zeroed(layout(39 * MIB));
        assert_eq!(b, a);
        assert!(std::slice::from_raw_parts(b, 39 * MIB)
            .iter()
            .all(|&x| x == 0));
        // Another class is a block of its own.
        let c = cache.alloc(layout(64 * MIB));
        assert_ne!(c, a);
        cache.dealloc(b, layout(39 * MIB));
        cache.dealloc(c, layout(64 * MIB));
        assert_eq!(cache.kept_bytes(), 104 * MIB);
        assert_eq!(cache.release_all(), 104 * MIB);
        assert_eq!(cache.kept_bytes(), 0);
    }
}

#[test]
fn the_oldest_blocks_go_back_to_stay_within_the_limit() {
    let cache = LargeBlockCache::new(100 * MIB);
    // SAFETY: as above.
    unsafe {
        let sizes = [40 * MIB, 48 * MIB, 56 * MIB];
        let blocks: Vec<*mut u8> = sizes.iter().map(|&s| cache.alloc(layout(s))).collect();
        for (&block, &size) in blocks.iter().zip(&sizes) {
            cache.dealloc(block, layout(size));
            assert!(cache.kept_bytes() <= 100 * MIB);
        }
        // Keeping 56 made 144 > 100: the 40 went first, then the 48 (104 > 100 still).
        assert_eq!(cache.kept_bytes(), 56 * MIB);
        assert_eq!(cache.alloc(layout(56 * MIB)), blocks[2]);
        cache.dealloc(blocks[2], layout(56 * MIB));
        // Larger than the limit: given back at once.
        let huge = cache.alloc(layout(128 * MIB));
        cache.dealloc(huge, layout(128 * MIB));
        assert_eq!(cache.kept_bytes(), 56 * MIB);
        cache.release_all();
    }
}

#[test]
fn small_and_over_aligned_blocks_go_to_the_system() {
    let cache = LargeBlockCache::new(256 * MIB);
    // SAFETY: as above.
    unsafe {
        let small = cache.alloc(layout(MIB));
        cache.dealloc(small, layout(MIB));
        let aligned = Layout::from_size_align(40 * MIB, 2 * MIB).unwrap();
        let big = cache.alloc(aligned);
        assert_eq!(big as usize % (2 * MIB), 0);
        cache.dealloc(big, aligned);
        assert_eq!(cache.kept_bytes(), 0);
    }
}

#[test]
fn realloc_keeps_the_contents_across_classes() {
    let cache = LargeBlockCache::new(256 * MIB);
    // SAFETY: as above; each pointer is used only while it is the live one.
    unsafe {
        let a = cache.alloc(layout(MIB));
        a.write_bytes(3, MIB);
        let b = cache.realloc(a, layout(MIB), 40 * MIB);
        assert_eq!(*b.add(MIB - 1), 3);
        b.add(MIB).write_bytes(5, 39 * MIB);
        let c = cache.realloc(b, layout(40 * MIB), 39 * MIB);
        assert_eq!(c, b, "same class, same block");
        let d = cache.realloc(c, layout(39 * MIB), 70 * MIB);
        assert_eq!((*d, *d.add(MIB), *d.add(39 * MIB - 1)), (3, 5, 5));
        assert_eq!(cache.kept_bytes(), 40 * MIB, "the old block is kept");
        let e = cache.realloc(d, layout(70 * MIB), 2 * MIB);
        assert_eq!(*e.add(2 * MIB - 1), 5);
        cache.dealloc(e, layout(2 * MIB));
        // 70 MiB was served from the 80 MiB class.
        assert_eq!(cache.release_all(), 40 * MIB + 80 * MIB);
    }
}
