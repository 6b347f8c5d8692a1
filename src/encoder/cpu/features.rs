//! What this CPU and its OS let the encoder's kernels use.

/// The bf16 units of this CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bf16Hardware {
    /// AMX tiles with bf16 that this process may use: the CPU has them (CPUID.7.0:EDX bits 22 and 24),
    /// the OS saves their state (XCR0 bits 17 and 18) and, on Linux, granted this process the tile data.
    pub amx: bool,
    /// AVX512-BF16 dot products (CPUID.7.1:EAX bit 5), with the OS saving AVX-512 state.
    pub avx512_bf16: bool,
}

impl Bf16Hardware {
    /// This CPU's. Where it and the OS have AMX, this asks Linux for the process's use of the tile data
    /// (a one-time, process-wide grant; Documentation/arch/x86/xstate.rst): without the grant an AMX
    /// instruction faults, and MKL would take its slower AVX-512 path.
    pub fn detect() -> Bf16Hardware {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{__cpuid, __cpuid_count, _xgetbv};
            // CPUID leaf 7 is read only where the CPU reports it.
            let edx = if __cpuid(0).eax >= 7 {
                __cpuid_count(7, 0).edx
            } else {
                0
            };
            let cpu = edx & (1 << 22) != 0 && edx & (1 << 24) != 0;
            // XGETBV exists where the OS enabled XSAVE (CPUID.1:ECX bit 27).
            let os = cpu && __cpuid(1).ecx & (1 << 27) != 0 && {
                // SAFETY: OSXSAVE is set, so XGETBV(0) reads XCR0.
                let xcr0 = unsafe { _xgetbv(0) };
                xcr0 & (0b11 << 17) == 0b11 << 17
            };
            Bf16Hardware {
                amx: os && tile_data_granted(),
                avx512_bf16: std::arch::is_x86_feature_detected!("avx512bf16"),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        Bf16Hardware {
            amx: false,
            avx512_bf16: false,
        }
    }

    /// Whether bf16 products run natively (faster than f32) here.
    pub fn native(self) -> bool {
        self.amx || self.avx512_bf16
    }
}

/// Asks Linux for this process's use of AMX tile data (`arch_prctl(ARCH_REQ_XCOMP_PERM,
/// XFEATURE_XTILEDATA)`); granted once, later requests succeed at once.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn tile_data_granted() -> bool {
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: this arch_prctl only widens the set of register states the kernel saves for the process.
    unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) == 0 }
}

/// Other systems need no grant.
#[cfg(all(target_arch = "x86_64", not(target_os = "linux")))]
fn tile_data_granted() -> bool {
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn amx_is_reported_as_linux_reports_it() {
        let hw = Bf16Hardware::detect();
        assert_eq!(hw, Bf16Hardware::detect(), "asking again changes nothing");
        // Linux lists amx_bf16 and amx_tile only where the CPU has them and the kernel enabled them.
        if let Ok(info) = std::fs::read_to_string("/proc/cpuinfo") {
            let flags: Vec<&str> = info
                .lines()
                .find(|l| l.starts_with("flags"))
                .map(|l| l.split_whitespace().collect())
                .unwrap_or_default();
            let listed = flags.contains(&"amx_bf16") && flags.contains(&"amx_tile");
            // Where Linux lists AMX, the grant may still be refused (a sandbox's filter), hence no
            // equality.
            assert!(!hw.amx || listed, "detected {hw:?}, /proc/cpuinfo lists no AMX");
            assert!(!hw.avx512_bf16 || flags.contains(&"avx512_bf16"), "{hw:?}");
        }
    }
}
