//! Which SIMD paths the build target runs. On aarch64 (CI runs this under qemu-user with
//! `QEMU_CPU=max`) the NEON GEMM and attention kernels must be available and chosen, so the
//! kernel suites (which test every available path against the references) really exercise
//! them; a build where a cfg quietly dropped them fails here instead of passing on the fallback.
//! Elsewhere the NEON paths must report unavailable (and be refused), never be picked.

use ivggt_core::kernels::attention::Isa;
use ivggt_core::kernels::gemm::GemmPath;

#[test]
fn neon_paths_exactly_on_aarch64() {
    let arm = cfg!(target_arch = "aarch64");
    assert_eq!(GemmPath::Neon.is_available(), arm);
    assert_eq!(Isa::Neon.is_available(), arm);
    if arm {
        assert_eq!(GemmPath::best(), GemmPath::Neon);
        assert_eq!(Isa::best(), Isa::Neon);
    } else {
        assert_ne!(GemmPath::best(), GemmPath::Neon);
        assert_ne!(Isa::best(), Isa::Neon);
    }
    // The portable references are always there.
    assert!(GemmPath::Scalar.is_available());
    assert!(Isa::Portable.is_available());
}

/// The x86 paths never claim to run on ARM.
#[test]
fn no_x86_paths_on_arm() {
    if cfg!(target_arch = "aarch64") {
        for p in [GemmPath::Avx2, GemmPath::Avx512] {
            assert!(!p.is_available(), "{p:?}");
        }
        for i in [Isa::Avx2, Isa::Avx512] {
            assert!(!i.is_available(), "{i:?}");
        }
    }
}
