//! The AMX tile configuration, shared by the bf16 (`tdpbf16ps`) and int8 (`tdpbusd`) kernels:
//! both use the same eight tiles of 16 rows x 64 bytes (tiles 0-3 the 2 x 2 accumulator
//! blocks, 4-5 the two A tiles, 6-7 the two B tiles of one k block).

/// Palette 1, all eight tiles 16 rows x 64 bytes.
#[repr(C, align(64))]
struct Config {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

const CONFIG: Config = Config {
    palette: 1,
    start_row: 0,
    reserved: [0; 14],
    colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
    rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
};

/// The tile configuration for this thread while alive; released on drop so that the OS
/// need not save 8 KiB of tile data on every context switch.
pub(crate) struct Tiles(());

impl Tiles {
    /// Only to be called with an AMX kernel (`Kernel::Amx`, `Int8Kernel::AmxInt8`), which
    /// `precision::features()` grants after the CPU, the OS and the tile-data permission were
    /// all checked.
    pub(crate) fn configure() -> Self {
        // SAFETY: as above (caller).
        #[cfg(target_arch = "x86_64")]
        unsafe {
            std::arch::asm!("ldtilecfg [{0}]", in(reg) &CONFIG, options(nostack, readonly));
        }
        Tiles(())
    }
}

impl Drop for Tiles {
    fn drop(&mut self) {
        // SAFETY: as in `configure`.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            std::arch::asm!("tilerelease", options(nostack, nomem))
        };
    }
}

/// Tiles 0-3 (the 2 x 2 accumulator blocks of 16 x 16 32-bit values, f32 or i32) loaded from
/// the 32 x 32 block at `top` (rows `stride` bytes apart), or zeroed.
///
/// # Safety
/// A live [`Tiles`] on this thread; with `accumulate`, `top` must point at 32 rows of 128
/// readable bytes, `stride` apart.
#[cfg(target_arch = "x86_64")]
#[inline]
pub(crate) unsafe fn start_accumulators(top: *const u8, stride: isize, accumulate: bool) {
    if accumulate {
        let lower = top.offset(16 * stride);
        std::arch::asm!(
            "tileloadd tmm0, [{t} + {s}*1]",
            "tileloadd tmm1, [{t} + {s}*1 + 64]",
            "tileloadd tmm2, [{l} + {s}*1]",
            "tileloadd tmm3, [{l} + {s}*1 + 64]",
            t = in(reg) top, l = in(reg) lower, s = in(reg) stride,
            options(nostack, readonly),
        );
    } else {
        std::arch::asm!(
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            options(nostack, nomem)
        );
    }
}
