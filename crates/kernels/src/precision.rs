//! What the user asks for ([`Precision`]), what runs ([`Compute`], on one bf16 [`Kernel`] or
//! one [`Int8Kernel`]), and the CPU features that decide between them. Below the `bf16` and
//! `int8` kernels and the layers that hold a [`Compute`].

use std::sync::OnceLock;

/// The environment variable that forces one bf16 kernel (`amx` or `avx512-bf16`), so tests and
/// CI can run every path the machine has.
pub const KERNEL_ENV: &str = "UNIDWM_BF16_KERNEL";

/// What the user asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    /// f32 everywhere (bit-for-bit the reference path).
    F32,
    /// bf16 GEMMs with f32 accumulation; an error if the CPU has no bf16 instructions.
    Bf16,
    /// Dynamically quantised linear layers: int8 weights per output channel, 7-bit
    /// activations per row, exact integer products (see `crate::int8`); everything else f32.
    /// An error if the CPU has no int8 kernel.
    Int8,
    /// int8 linear layers, and what int8 leaves unquantised in bf16 (what `auto` picks where
    /// both win); an error if the CPU lacks either kernel.
    Int8Bf16,
    /// The fastest path measured on this CPU (`crate::selection`): f32, or a bf16 or int8
    /// kernel that beats it by a margin and passes its self-check.
    Auto,
}

/// A bf16 GEMM kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// AMX tiles: `tdpbf16ps` on 16 x 32 by 32 x 16 blocks.
    Amx,
    /// AVX-512 `vdpbf16ps`: 16 lanes of 2-element dot products.
    Avx512Bf16,
}

impl Kernel {
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Amx => "amx",
            Kernel::Avx512Bf16 => "avx512-bf16",
        }
    }

    fn from_name(name: &str) -> Option<Self> {
        match name {
            "amx" => Some(Kernel::Amx),
            "avx512-bf16" | "avx512bf16" | "avx512" => Some(Kernel::Avx512Bf16),
            _ => None,
        }
    }
}

/// An int8 GEMM kernel. Every int8 kernel computes the same exact integer products, so the
/// kernels agree bit for bit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Int8Kernel {
    /// AMX-INT8 `tdpbusd` on 16 x 64 by 64 x 16 byte tiles (a 32 x 32 block per four
    /// instructions), with the AVX512-VNNI block for a chunk's last k quads that do not fill
    /// a tile.
    AmxInt8,
    /// AVX512-VNNI `vpdpbusd` on zmm: 16 lanes of 4-element u8 x s8 dot products added in
    /// one instruction.
    Avx512Vnni,
    /// AVX-VNNI `vpdpbusd` on ymm (the VEX form, also on CPUs without AVX-512).
    AvxVnni,
    /// AVX2 `vpmaddubsw` (pairs of u8 x s8 products into 16 bits, which the 7-bit activations
    /// keep from saturating), `vpmaddwd` with ones (pairs of those into 32 bits), `vpaddd`.
    Avx2,
}

impl Int8Kernel {
    pub fn name(self) -> &'static str {
        match self {
            Int8Kernel::AmxInt8 => "amx-int8",
            Int8Kernel::Avx512Vnni => "avx512-vnni",
            Int8Kernel::AvxVnni => "avx-vnni",
            Int8Kernel::Avx2 => "avx2-int8",
        }
    }

    /// Every int8 kernel this build has, fastest first.
    pub const ALL: [Int8Kernel; 4] = [
        Int8Kernel::AmxInt8,
        Int8Kernel::Avx512Vnni,
        Int8Kernel::AvxVnni,
        Int8Kernel::Avx2,
    ];
}

/// What runs: f32, bf16 on one kernel, or int8 linear layers on one kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compute {
    F32,
    Bf16(Kernel),
    /// Linear layers in int8 on `kernel`; what int8 leaves unquantised (convolutions,
    /// attention's products, the planner's head) in bf16 on `unquantized_bf16`, or in f32
    /// without one. `--precision int8` leaves them f32, as PyTorch's dynamic quantisation
    /// does; `auto` runs them in bf16 where bf16 measured faster than f32 (see `selection`).
    Int8 {
        kernel: Int8Kernel,
        unquantized_bf16: Option<Kernel>,
    },
}

impl Compute {
    /// int8 linear layers on `kernel`, everything else in f32.
    pub const fn int8(kernel: Int8Kernel) -> Compute {
        Compute::Int8 {
            kernel,
            unquantized_bf16: None,
        }
    }

    /// `"f32"`, `"bf16"` or `"int8"`.
    pub fn precision_name(self) -> &'static str {
        match self {
            Compute::F32 => "f32",
            Compute::Bf16(_) => "bf16",
            Compute::Int8 { .. } => "int8",
        }
    }

    /// `"f32"`, a bf16 kernel's name or an int8 kernel's.
    pub fn kernel_name(self) -> &'static str {
        match self {
            Compute::F32 => "f32",
            Compute::Bf16(k) => k.name(),
            Compute::Int8 { kernel, .. } => kernel.name(),
        }
    }

    /// The bf16 kernel, if this is bf16.
    pub fn kernel(self) -> Option<Kernel> {
        match self {
            Compute::Bf16(k) => Some(k),
            _ => None,
        }
    }

    /// This path for a layer that int8 leaves unquantised: int8 quantises linear layers only,
    /// so a convolution computed as a linear layer (DINOv3's patch embedding) keeps f32 (or
    /// the companion bf16 kernel) under it, as PyTorch's dynamic quantisation keeps `Conv2d`.
    /// bf16 and f32 are unchanged.
    pub fn unquantized(self) -> Compute {
        match self {
            Compute::Int8 {
                unquantized_bf16: Some(k),
                ..
            } => Compute::Bf16(k),
            Compute::Int8 { .. } => Compute::F32,
            other => other,
        }
    }

    /// Whether this CPU (and its OS) can run this path.
    pub fn available(self, features: Features) -> bool {
        match self {
            Compute::F32 => true,
            Compute::Bf16(k) => features.kernels().contains(&k),
            Compute::Int8 {
                kernel,
                unquantized_bf16,
            } => {
                features.int8_kernels().contains(&kernel)
                    && unquantized_bf16.is_none_or(|k| features.kernels().contains(&k))
            }
        }
    }
}

impl std::fmt::Display for Compute {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Compute::F32 => write!(f, "f32"),
            Compute::Bf16(k) => write!(f, "bf16 ({})", k.name()),
            Compute::Int8 {
                kernel,
                unquantized_bf16: None,
            } => write!(f, "int8 ({})", kernel.name()),
            Compute::Int8 {
                kernel,
                unquantized_bf16: Some(k),
            } => write!(
                f,
                "int8 ({}; unquantised layers bf16 on {})",
                kernel.name(),
                k.name()
            ),
        }
    }
}

/// The bf16 instructions this CPU and kernel let us use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Features {
    /// CPUID reports AMX-TILE and AMX-BF16, the OS enables tile state in XCR0, and the kernel
    /// granted this process the tile-data permission (`arch_prctl(ARCH_REQ_XCOMP_PERM)`).
    pub amx: bool,
    /// All that `amx` needs, CPUID reports AMX-INT8 too, and AVX512-VNNI (for the k quads that
    /// do not fill a tile).
    pub amx_int8: bool,
    /// CPUID reports AVX512F and AVX512-BF16 (and the OS saves zmm state).
    pub avx512_bf16: bool,
    /// CPUID reports AVX2 (and the OS saves ymm state): the AVX2 int8 kernel's instructions.
    pub avx2: bool,
    /// CPUID reports AVX512F and AVX512-VNNI.
    pub avx512_vnni: bool,
    /// CPUID reports AVX2 and AVX-VNNI.
    pub avx_vnni: bool,
}

impl Features {
    /// The kernels usable here, fastest first.
    pub fn kernels(self) -> Vec<Kernel> {
        let mut k = Vec::new();
        if self.amx {
            k.push(Kernel::Amx);
        }
        if self.avx512_bf16 {
            k.push(Kernel::Avx512Bf16);
        }
        k
    }

    /// The int8 kernels usable here, fastest first.
    pub fn int8_kernels(self) -> Vec<Int8Kernel> {
        Int8Kernel::ALL
            .into_iter()
            .filter(|k| match k {
                Int8Kernel::AmxInt8 => self.amx_int8,
                Int8Kernel::Avx512Vnni => self.avx512_vnni,
                Int8Kernel::AvxVnni => self.avx_vnni,
                Int8Kernel::Avx2 => self.avx2,
            })
            .collect()
    }
}

/// Detects the features once per process (requesting AMX permission the first time).
pub fn features() -> Features {
    static FEATURES: OnceLock<Features> = OnceLock::new();
    *FEATURES.get_or_init(detect)
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect() -> Features {
    use std::arch::x86_64::__cpuid_count;
    let avx512_bf16 =
        std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512bf16");
    // `is_x86_feature_detected!("amx-*")` is unstable; read CPUID leaf 7 directly.
    let leaf7 = __cpuid_count(7, 0);
    let cpu_amx = (leaf7.edx >> 24) & 1 == 1 && (leaf7.edx >> 22) & 1 == 1;
    let xsave = std::is_x86_feature_detected!("xsave") && (__cpuid_count(1, 0).ecx >> 27) & 1 == 1;
    // XCR0 bits 17 (XTILECFG) and 18 (XTILEDATA): the OS manages tile state.
    let os_amx = xsave && {
        let (lo, _hi): (u32, u32);
        // SAFETY: xgetbv with ecx = 0 is valid whenever OSXSAVE is set (checked above).
        unsafe {
            std::arch::asm!("xgetbv", in("ecx") 0u32, out("eax") lo, out("edx") _hi,
                            options(nomem, nostack, preserves_flags));
        }
        lo & (0b11 << 17) == 0b11 << 17
    };
    let amx = cpu_amx && os_amx && request_tile_permission();
    let avx2 = std::is_x86_feature_detected!("avx2");
    let avx512_vnni =
        std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512vnni");
    Features {
        amx,
        amx_int8: amx && (leaf7.edx >> 25) & 1 == 1 && avx512_vnni,
        avx512_bf16,
        avx2,
        avx512_vnni,
        avx_vnni: avx2 && std::is_x86_feature_detected!("avxvnni"),
    }
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect() -> Features {
    Features {
        amx: false,
        amx_int8: false,
        avx512_bf16: false,
        avx2: false,
        avx512_vnni: false,
        avx_vnni: false,
    }
}

/// Linux keeps AMX tile data disabled until a process asks for it (the state is 8 KiB per
/// thread); without the permission the first tile instruction faults.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn request_tile_permission() -> bool {
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: arch_prctl with these arguments only changes this process's permission.
    unsafe {
        libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_REQ_XCOMP_PERM,
            XFEATURE_XTILEDATA,
        ) == 0
    }
}

impl std::str::FromStr for Precision {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            "int8" => Ok(Precision::Int8),
            "int8+bf16" => Ok(Precision::Int8Bf16),
            "auto" => Ok(Precision::Auto),
            _ => Err(format!(
                "`{s}`: expected f32, bf16, int8, int8+bf16 or auto"
            )),
        }
    }
}

impl Precision {
    /// `"f32"`, `"bf16"`, `"int8"`, `"int8+bf16"` or `"auto"`, as `--precision` takes it.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
            Precision::Int8 => "int8",
            Precision::Int8Bf16 => "int8+bf16",
            Precision::Auto => "auto",
        }
    }

    /// The compute path for this request on this CPU. [`KERNEL_ENV`] picks the bf16 kernel
    /// (an error if this CPU lacks it); otherwise the fastest available one.
    pub fn resolve(self) -> Result<Compute, String> {
        let forced = std::env::var(KERNEL_ENV).ok().filter(|v| !v.is_empty());
        resolve_with(self, features(), forced.as_deref())
    }
}

fn resolve_with(
    precision: Precision,
    features: Features,
    forced: Option<&str>,
) -> Result<Compute, String> {
    let int8_kernel = || {
        features.int8_kernels().first().copied().ok_or_else(|| {
            format!(
                "--precision {}: this CPU has none of AVX2, AVX-VNNI and AVX512-VNNI, one of \
                 which the int8 kernels need",
                precision.name()
            )
        })
    };
    let required_bf16 = || {
        bf16_kernel(features, forced)?.ok_or_else(|| {
            format!(
                "--precision {}: this CPU has neither AMX-BF16 (with the OS's tile \
                 permission) nor AVX512-BF16",
                precision.name()
            )
        })
    };
    match precision {
        Precision::F32 => Ok(Compute::F32),
        Precision::Int8 => Ok(Compute::int8(int8_kernel()?)),
        Precision::Int8Bf16 => Ok(Compute::Int8 {
            kernel: int8_kernel()?,
            unquantized_bf16: Some(required_bf16()?),
        }),
        Precision::Bf16 => Ok(Compute::Bf16(required_bf16()?)),
        Precision::Auto => Ok(bf16_kernel(features, forced)?.map_or(Compute::F32, Compute::Bf16)),
    }
}

/// The bf16 kernel [`KERNEL_ENV`] names (an error if this CPU lacks it), else the fastest
/// this CPU has, if any.
fn bf16_kernel(features: Features, forced: Option<&str>) -> Result<Option<Kernel>, String> {
    let available = features.kernels();
    let Some(name) = forced else {
        return Ok(available.first().copied());
    };
    let k = Kernel::from_name(name).ok_or_else(|| {
        format!("{KERNEL_ENV}=`{name}`: unknown kernel (expected amx or avx512-bf16)")
    })?;
    if !available.contains(&k) {
        return Err(format!(
            "{KERNEL_ENV}=`{name}`: this CPU (or the OS) does not provide {}",
            k.name()
        ));
    }
    Ok(Some(k))
}

#[cfg(test)]
mod tests {
    use super::*;

    const BOTH: Features = Features {
        amx: true,
        amx_int8: true,
        avx512_bf16: true,
        avx2: true,
        avx512_vnni: true,
        avx_vnni: true,
    };
    const AVX_ONLY: Features = Features {
        amx: false,
        amx_int8: false,
        avx512_bf16: true,
        avx2: true,
        avx512_vnni: false,
        avx_vnni: false,
    };
    const NONE: Features = Features {
        amx: false,
        amx_int8: false,
        avx512_bf16: false,
        avx2: false,
        avx512_vnni: false,
        avx_vnni: false,
    };

    #[test]
    fn resolution_follows_the_cpu_and_the_override() {
        use Precision::*;
        assert_eq!(resolve_with(F32, BOTH, None), Ok(Compute::F32));
        assert_eq!(
            resolve_with(Auto, BOTH, None),
            Ok(Compute::Bf16(Kernel::Amx))
        );
        assert_eq!(
            resolve_with(Auto, AVX_ONLY, None),
            Ok(Compute::Bf16(Kernel::Avx512Bf16))
        );
        assert_eq!(resolve_with(Auto, NONE, None), Ok(Compute::F32));
        assert!(resolve_with(Bf16, NONE, None).is_err());
        assert_eq!(
            resolve_with(Bf16, BOTH, Some("avx512-bf16")),
            Ok(Compute::Bf16(Kernel::Avx512Bf16))
        );
        let err = resolve_with(Auto, AVX_ONLY, Some("amx")).unwrap_err();
        assert!(err.contains("does not provide amx"), "{err}");
        assert!(resolve_with(Bf16, BOTH, Some("tpu")).is_err());
        // f32 ignores the kernel override.
        assert_eq!(resolve_with(F32, NONE, Some("amx")), Ok(Compute::F32));
        // int8 takes the fastest int8 kernel, needs at least AVX2, and ignores the bf16
        // override.
        let int8 = Ok(Compute::int8(Int8Kernel::AmxInt8));
        assert_eq!(resolve_with(Int8, BOTH, Some("amx")), int8);
        let no_amx_int8 = Features {
            amx_int8: false,
            ..BOTH
        };
        let int8 = Ok(Compute::int8(Int8Kernel::Avx512Vnni));
        assert_eq!(resolve_with(Int8, no_amx_int8, None), int8);
        let int8 = Ok(Compute::int8(Int8Kernel::Avx2));
        assert_eq!(resolve_with(Int8, AVX_ONLY, None), int8);
        let laptop = Features {
            avx_vnni: true,
            ..AVX_ONLY
        };
        let int8 = Ok(Compute::int8(Int8Kernel::AvxVnni));
        assert_eq!(resolve_with(Int8, laptop, None), int8);
        let err = resolve_with(Int8, NONE, None).unwrap_err();
        assert!(err.contains("AVX2"), "{err}");
        assert_eq!("int8".parse::<Precision>(), Ok(Int8));
        // int8+bf16 needs both kernels, and takes the bf16 override.
        let mixed = |kernel, bf16| {
            Ok(Compute::Int8 {
                kernel,
                unquantized_bf16: Some(bf16),
            })
        };
        assert_eq!(
            resolve_with(Int8Bf16, BOTH, None),
            mixed(Int8Kernel::AmxInt8, Kernel::Amx)
        );
        assert_eq!(
            resolve_with(Int8Bf16, BOTH, Some("avx512-bf16")),
            mixed(Int8Kernel::AmxInt8, Kernel::Avx512Bf16)
        );
        let no_bf16 = Features {
            avx2: true,
            avx_vnni: true,
            ..NONE
        };
        let err = resolve_with(Int8Bf16, no_bf16, None).unwrap_err();
        assert!(
            err.contains("--precision int8+bf16") && err.contains("AVX512-BF16"),
            "{err}"
        );
        let err = resolve_with(Int8Bf16, NONE, None).unwrap_err();
        assert!(err.contains("AVX2"), "{err}");
        assert_eq!("int8+bf16".parse::<Precision>(), Ok(Int8Bf16));
        assert_eq!(Int8Bf16.name(), "int8+bf16");
    }

    #[test]
    fn detection_agrees_with_cpuid_and_std() {
        let f = features();
        #[cfg(target_arch = "x86_64")]
        {
            assert_eq!(
                f.avx512_bf16,
                std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("avx512bf16")
            );
            assert_eq!(f.avx2, std::is_x86_feature_detected!("avx2"));
            assert_eq!(
                f.avx512_vnni,
                std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("avx512vnni")
            );
            assert_eq!(
                f.avx_vnni,
                f.avx2 && std::is_x86_feature_detected!("avxvnni")
            );
            let edx = std::arch::x86_64::__cpuid_count(7, 0).edx;
            if f.amx {
                assert_eq!((edx >> 22) & 1, 1, "AMX-BF16 bit");
                assert_eq!((edx >> 24) & 1, 1, "AMX-TILE bit");
            }
            if f.amx_int8 {
                assert!(f.amx && f.avx512_vnni, "AMX-INT8 without tiles or VNNI");
                assert_eq!((edx >> 25) & 1, 1, "AMX-INT8 bit");
            }
            // /proc/cpuinfo is what `lscpu` reads; on Linux it must agree with CPUID.
            if let Ok(info) = std::fs::read_to_string("/proc/cpuinfo") {
                let flags = info.lines().find(|l| l.starts_with("flags")).unwrap_or("");
                let has = |f: &str| flags.split_whitespace().any(|x| x == f);
                assert_eq!(f.avx512_bf16, has("avx512_bf16") && has("avx512f"));
                assert_eq!(f.avx512_vnni, has("avx512_vnni") && has("avx512f"));
                assert_eq!(f.avx_vnni, has("avx_vnni") && has("avx2"));
                if has("amx_bf16") && has("amx_tile") {
                    // The kernel lists AMX only when it manages tile state, so the permission
                    // request must succeed.
                    assert!(f.amx, "cpuinfo lists AMX but detection refused it");
                    if has("amx_int8") && f.avx512_vnni {
                        assert!(
                            f.amx_int8,
                            "cpuinfo lists AMX-INT8 but detection refused it"
                        );
                    }
                }
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        assert_eq!(f, NONE);
    }
}
