//! AVX-VNNI micro-kernel: the VEX-encoded `vpdpbusd` on ymm, for CPUs that have it without
//! AVX-512 (Alder Lake, Raptor Lake, Meteor Lake; Sapphire Rapids has both). 4 rows × 32
//! outputs, one 16-output panel at a time (8 ymm accumulators: 16 registers in all). The same
//! unsigned-offset algorithm as `avx512_vnni.rs` (activations xor 0x80, `128 · Σ_k w` taken back
//! out, wrapping in i32), so the result is the exact signed sum, identical to the scalar one.

use super::{no_setup, I8Kernel, Tile, NR, PANEL};
use core::arch::x86_64::*;

const MR: usize = 4;
/// i32 lanes of a ymm: half a panel.
const LANES: usize = 8;

/// The whole K per call (`kc_bytes: 0`): 0–7% faster than 512-byte chunks on Zen 5 (ViT-L
/// shapes, 1 and 2 threads, `examples/lowp_blocking.rs`).
pub(super) const KERNEL: I8Kernel =
    I8Kernel { name: "avx-vnni", mr: MR, kgroup: 4, tile, begin: no_setup, end: no_setup, tiled: false, prefetches_out: false, kc_bytes: 0, group_bytes: super::B_GROUP_BYTES, convert: super::convert::RowConverter::scalar(), writeout: super::writeout::WriteOut::scalar() };

/// # Safety
/// The [`Tile`] contract for `MR` rows, `wsum` non-null; the CPU has AVX2 and AVX-VNNI
/// (checked by `I8Isa::kernel`).
unsafe fn tile(t: &Tile<i8, i32>) {
    // SAFETY: forwarded.
    unsafe { tile_impl(t) }
}

#[target_feature(enable = "avx2,avxvnni")]
unsafe fn tile_impl(t: &Tile<i8, i32>) {
    for half in 0..NR / PANEL {
        let (w, col) = (unsafe { t.w.add(half * t.wpanel) }, half * PANEL);
        let mut acc = [[_mm256_setzero_si256(); 2]; MR];
        for (r, acc) in acc.iter_mut().enumerate() {
            for (j, a) in acc.iter_mut().enumerate() {
                let at = col + j * LANES;
                // SAFETY: `c` holds MR × NR; the 32 outputs' sums exist (int8 driver).
                *a = unsafe {
                    if t.accumulate {
                        _mm256_loadu_si256(t.c.add(r * NR + at) as *const _)
                    } else {
                        let s = _mm256_slli_epi32::<7>(_mm256_loadu_si256(t.wsum.add(at) as *const _));
                        _mm256_sub_epi32(_mm256_setzero_si256(), s)
                    }
                };
            }
        }
        for p in 0..t.kc / 4 {
            // SAFETY (all loads): in bounds by the Tile contract; unaligned loads.
            let b = unsafe {
                [
                    _mm256_loadu_si256(w.add(p * 4 * PANEL) as *const _),
                    _mm256_loadu_si256(w.add(p * 4 * PANEL + 4 * LANES) as *const _),
                ]
            };
            for (r, acc) in acc.iter_mut().enumerate() {
                let quad = unsafe { (t.a.add(r * t.lda + 4 * p) as *const i32).read_unaligned() };
                let a = _mm256_set1_epi32(quad ^ 0x8080_8080u32 as i32);
                acc[0] = _mm256_dpbusd_avx_epi32(acc[0], a, b[0]);
                acc[1] = _mm256_dpbusd_avx_epi32(acc[1], a, b[1]);
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            for (j, a) in acc.iter().enumerate() {
                // SAFETY: `c` holds MR × NR.
                unsafe { _mm256_storeu_si256(t.c.add(r * NR + col + j * LANES) as *mut _, *a) };
            }
        }
    }
}
