//! What this CPU can run for the low-precision kernels, detected once at run time on x86-64
//! (`cpuid` + `xgetbv`, no std needed). On aarch64 the core sees only the build's target
//! features (`cfg!(target_feature)`: reading the ID registers needs the OS's help on Linux, and
//! `is_aarch64_feature_detected!` is std-only), so the std side adds what it detects at run
//! time (`ivggt_cli::cpu::detect`): one binary then uses I8MM / BF16 / FP16 where the CPU has
//! them, and bare metal builds name their CPU's features at compile time.
//!
//! AMX is special: the OS enables the tile state (XCR0 bits 17/18), but on Linux a process may
//! only use it after asking the kernel once (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`);
//! without that, the first tile instruction traps. The core cannot make that system call, so the
//! std side asks and tells [`Cpu::detect`] whether it was granted.

/// The instruction sets the low-precision kernels can use on this CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Cpu {
    /// AVX2 with FMA and F16C, the OS saving ymm state (the base of every x86 SIMD path here;
    /// the int8 kernel of CPUs without VNNI).
    pub avx2: bool,
    /// The CPU issues vector integer multiplies (`vpmaddubsw`, `vpmaddwd`) on two pipes, so the
    /// AVX2 int8 kernel outruns f32 FMAs. No CPUID bit says so: it is read off the vendor and
    /// family, for the cores measured. AMD family 19h and later (Zen 3 on): the AVX2 int8 GEMM
    /// at 1.46x the f32 one. Family 17h is left out: Zen 1 measured at f32's rate (one such
    /// pipe), Zen 2 not measured. Intel's AVX2 cores are not counted until one is measured
    /// (Haswell issues these multiplies on one port, Skylake on two).
    pub dual_imul: bool,
    /// AVX-512F with the OS saving zmm and mask state (the base of every AVX-512 path).
    pub avx512f: bool,
    /// AVX512-BF16 (`vdpbf16ps`): Zen 4, Sapphire Rapids and later.
    pub avx512_bf16: bool,
    /// AVX512-VNNI (`vpdpbusd`) with AVX512-BW.
    pub avx512_vnni: bool,
    /// AVX-VNNI (the VEX encoding of `vpdpbusd`, ymm only): Alder Lake, Sapphire Rapids.
    pub avx_vnni: bool,
    /// AMX-TILE and AMX-BF16, the OS saving the tile state and this process allowed to use it.
    pub amx_bf16: bool,
    /// AMX-TILE and AMX-INT8, likewise.
    pub amx_int8: bool,
    /// The CPU and OS have AMX, whether or not the process was granted the tile state (so a
    /// caller can tell "no AMX here" from "AMX not requested").
    pub amx_hardware: bool,
    /// aarch64 FEAT_DotProd (`sdot`): Cortex-A55/A75 and later.
    pub dotprod: bool,
    /// aarch64 FEAT_I8MM (`smmla`): Cortex-A510/A710/X2, Neoverse V1/N2 and later.
    pub i8mm: bool,
    /// aarch64 FEAT_BF16 (`bfmmla`, `bfdot`): the same cores as I8MM.
    pub bf16: bool,
    /// aarch64 FEAT_FHM (`fmlal`: f16 × f16 products accumulated in f32), with FEAT_FP16.
    pub fhm: bool,
    /// One core's L2 in KiB (0: unknown), which the low-precision driver sizes the weights it
    /// keeps in L2 by. x86-64: CPUID leaf 0x8000_0006 (AMD and Intel); elsewhere the std
    /// side fills it in from the OS.
    pub l2_kib: u32,
}

impl Cpu {
    /// No optional instruction set: only the scalar kernels.
    pub const SCALAR: Cpu = Cpu {
        avx2: false,
        dual_imul: false,
        avx512f: false,
        avx512_bf16: false,
        avx512_vnni: false,
        avx_vnni: false,
        amx_bf16: false,
        amx_int8: false,
        amx_hardware: false,
        dotprod: false,
        i8mm: false,
        bf16: false,
        fhm: false,
        l2_kib: 0,
    };

    /// This CPU's features. `amx_granted`: whether the process holds the AMX tile permission
    /// (on Linux, the std side's `arch_prctl` succeeded; on an OS without that step, whether the
    /// OS enables tiles for every process). AMX kernels are only offered when it is true; a
    /// `true` that was not granted makes the first tile instruction trap (SIGILL on Linux).
    pub fn detect(amx_granted: bool) -> Cpu {
        #[cfg(target_arch = "x86_64")]
        {
            x86::detect(amx_granted)
        }
        #[cfg(target_arch = "aarch64")]
        {
            let _ = amx_granted;
            Cpu {
                dotprod: cfg!(target_feature = "dotprod"),
                i8mm: cfg!(target_feature = "i8mm"),
                bf16: cfg!(target_feature = "bf16"),
                fhm: cfg!(all(target_feature = "fp16", target_feature = "fhm")),
                ..Cpu::SCALAR
            }
        }
        #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
        {
            let _ = amx_granted;
            Cpu::SCALAR
        }
    }

    /// The features both `self` and `other` have (to run a test or bench on a weaker path).
    pub fn intersect(self, other: Cpu) -> Cpu {
        Cpu {
            avx2: self.avx2 && other.avx2,
            dual_imul: self.dual_imul && other.dual_imul,
            avx512f: self.avx512f && other.avx512f,
            avx512_bf16: self.avx512_bf16 && other.avx512_bf16,
            avx512_vnni: self.avx512_vnni && other.avx512_vnni,
            avx_vnni: self.avx_vnni && other.avx_vnni,
            amx_bf16: self.amx_bf16 && other.amx_bf16,
            amx_int8: self.amx_int8 && other.amx_int8,
            amx_hardware: self.amx_hardware && other.amx_hardware,
            dotprod: self.dotprod && other.dotprod,
            i8mm: self.i8mm && other.i8mm,
            bf16: self.bf16 && other.bf16,
            fhm: self.fhm && other.fhm,
            // A size, not a feature: the smaller known one.
            l2_kib: match (self.l2_kib, other.l2_kib) {
                (0, l2) | (l2, 0) => l2,
                (a, b) => a.min(b),
            },
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Cpu;
    use core::arch::x86_64::{__cpuid, __cpuid_count, _xgetbv};

    pub(super) fn detect(amx_granted: bool) -> Cpu {
        let bit = |r: u32, b: u32| r >> b & 1 != 0;
        // `cpuid` exists on every x86_64 CPU; leaf 7 is read only when leaf 0 reports it.
        // SAFETY (all cpuid calls, `unsafe` before Rust 1.94): see above.
        #[allow(unused_unsafe)]
        let (l0, l1) = unsafe { (__cpuid(0), __cpuid(1)) };
        let (max_leaf, vendor) = (l0.eax, [l0.ebx, l0.edx, l0.ecx]);
        // Without OSXSAVE, xgetbv faults and the OS saves no vector state: scalar only.
        if !bit(l1.ecx, 27) || max_leaf < 7 {
            return Cpu::SCALAR;
        }
        #[allow(unused_unsafe)]
        let (l7, l7_1) = unsafe { (__cpuid_count(7, 0), __cpuid_count(7, 1)) };
        // SAFETY: OSXSAVE is set (checked above), so xgetbv is enabled.
        let xcr0 = unsafe { xgetbv0() };
        let ymm_saved = xcr0 & 0b110 == 0b110;
        // opmask, upper zmm0-15 and zmm16-31 (bits 5..7) besides xmm/ymm.
        let zmm_saved = xcr0 & 0xe6 == 0xe6;
        // XTILECFG (bit 17) and XTILEDATA (bit 18).
        let tiles_saved = xcr0 >> 17 & 0b11 == 0b11;
        let avx512f = zmm_saved && bit(l7.ebx, 16);
        let avx512bw = avx512f && bit(l7.ebx, 30);
        let amx_tile = tiles_saved && bit(l7.edx, 24);
        let avx2 = ymm_saved && bit(l7.ebx, 5) && bit(l1.ecx, 12) && bit(l1.ecx, 29);
        Cpu {
            avx2,
            dual_imul: avx2 && amd_family(vendor, l1.eax) >= 0x19,
            avx512f,
            avx512_bf16: avx512bw && bit(l7_1.eax, 5),
            avx512_vnni: avx512bw && bit(l7.ecx, 11),
            // AVX2 too: the VEX `vpdpbusd` kernel uses AVX2 loads and shifts.
            avx_vnni: ymm_saved && bit(l7.ebx, 5) && bit(l7_1.eax, 4),
            amx_bf16: amx_granted && amx_tile && bit(l7.edx, 22),
            amx_int8: amx_granted && amx_tile && bit(l7.edx, 25),
            amx_hardware: amx_tile && (bit(l7.edx, 22) || bit(l7.edx, 25)),
            l2_kib: l2_kib(),
            ..Cpu::SCALAR
        }
    }

    /// L2 per core in KiB from CPUID leaf 0x8000_0006 ECX[31:16] (defined by both AMD and
    /// Intel), 0 when the CPU does not report the leaf.
    fn l2_kib() -> u32 {
        // SAFETY: as above; the leaf is read only when the extended maximum reports it.
        #[allow(unused_unsafe)]
        let max_ext = unsafe { __cpuid(0x8000_0000).eax };
        if max_ext < 0x8000_0006 {
            return 0;
        }
        #[allow(unused_unsafe)]
        let ecx = unsafe { __cpuid(0x8000_0006).ecx };
        ecx >> 16
    }

    /// The CPU family of an AMD CPU (base plus extended family, from CPUID leaf 1's EAX), 0 for
    /// any other vendor.
    fn amd_family(vendor: [u32; 3], eax1: u32) -> u32 {
        // "AuthenticAMD" as CPUID leaf 0 returns it in EBX, EDX, ECX.
        const AMD: [u32; 3] = [u32::from_le_bytes(*b"Auth"), u32::from_le_bytes(*b"enti"), u32::from_le_bytes(*b"cAMD")];
        if vendor != AMD {
            return 0;
        }
        let base = eax1 >> 8 & 0xf;
        if base == 0xf { base + (eax1 >> 20 & 0xff) } else { base }
    }

    /// # Safety
    /// CPUID.1:ECX.OSXSAVE must be set.
    #[target_feature(enable = "xsave")]
    unsafe fn xgetbv0() -> u64 {
        // SAFETY: the caller checked OSXSAVE.
        unsafe { _xgetbv(0) }
    }
}
