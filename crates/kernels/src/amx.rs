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
