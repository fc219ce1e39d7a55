//! The process-level CPU setup the core cannot do itself (it makes no system calls): asking
//! Linux for the AMX tile state, whose answer is handed to `ivggt_core::kernels::cpu::Cpu::detect`,
//! and, on aarch64, detecting the optional extensions at run time (the core sees only the
//! build's target features).

use ivggt_core::kernels::cpu::Cpu;

/// This CPU's features for the low-precision kernels: [`Cpu::detect`] with the AMX permission
/// requested, and on aarch64 the extensions the OS reports (`is_aarch64_feature_detected!`,
/// from the ID registers / HWCAPs) added to those the build enables, and the L2 size from
/// sysfs where the core found none.
pub fn detect() -> Cpu {
    let cpu = Cpu::detect(request_amx_tiles());
    #[cfg(target_arch = "aarch64")]
    let cpu = Cpu {
        dotprod: cpu.dotprod || std::arch::is_aarch64_feature_detected!("dotprod"),
        i8mm: cpu.i8mm || std::arch::is_aarch64_feature_detected!("i8mm"),
        bf16: cpu.bf16 || std::arch::is_aarch64_feature_detected!("bf16"),
        fhm: cpu.fhm
            || (std::arch::is_aarch64_feature_detected!("fp16") && std::arch::is_aarch64_feature_detected!("fhm")),
        ..cpu
    };
    Cpu { l2_kib: if cpu.l2_kib == 0 { l2_kib_from_sysfs().unwrap_or(0) } else { cpu.l2_kib }, ..cpu }
}

/// One core's L2 in KiB as Linux reports it (`/sys/devices/system/cpu/cpu0/cache/index*/`,
/// the level-2 data or unified cache; sizes read "1024K"), for CPUs whose core detection has
/// no size (aarch64). `None` off Linux or when the files are missing or unreadable.
fn l2_kib_from_sysfs() -> Option<u32> {
    let dir = std::path::Path::new("/sys/devices/system/cpu/cpu0/cache");
    for entry in std::fs::read_dir(dir).ok()?.flatten() {
        let read = |name: &str| std::fs::read_to_string(entry.path().join(name)).ok();
        let (Some(level), Some(kind), Some(size)) = (read("level"), read("type"), read("size")) else { continue };
        if level.trim() == "2" && kind.trim() != "Instruction" {
            return size.trim().strip_suffix('K')?.parse().ok();
        }
    }
    None
}

/// Asks the kernel, once per process, for permission to use the AMX tile data
/// (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`); without it the first tile
/// instruction traps. True when granted; false on CPUs or kernels without AMX (the request is
/// then refused, and the AMX kernels are simply not offered) and on other targets.
pub fn request_amx_tiles() -> bool {
    #[cfg(all(target_os = "linux", target_arch = "x86_64"))]
    {
        const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
        const XFEATURE_XTILEDATA: libc::c_long = 18;
        // SAFETY: arch_prctl with these arguments only changes the process's permitted xsave
        // features; it reads and writes no user memory.
        unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) == 0 }
    }
    #[cfg(not(all(target_os = "linux", target_arch = "x86_64")))]
    {
        false
    }
}
