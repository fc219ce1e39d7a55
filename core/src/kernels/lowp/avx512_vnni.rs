//! AVX512-VNNI micro-kernel: `vpdpbusd`, 8 rows × 32 outputs in 16 zmm accumulators. The
//! instruction multiplies unsigned by signed bytes, so each activation quad is offset by 128
//! (xor 0x80) as it is broadcast and `128 · Σ_k w` is taken back out at the end; the sums wrap
//! in i32 and the correction wraps back, so the result is the exact signed sum (for K within
//! `MAX_K`), identical to the scalar reference.

use super::{no_setup, I8Kernel, Tile, NR, PANEL};
use core::arch::x86_64::*;

const MR: usize = 8;

/// The whole K per call (`kc_bytes: 0`): 0–19% faster than 512-byte chunks on Zen 5 (ViT-L
/// shapes, 1 and 2 threads, `examples/lowp_blocking.rs`).
pub(super) const KERNEL: I8Kernel =
    I8Kernel { name: "avx512-vnni", mr: MR, kgroup: 4, tile, begin: no_setup, end: no_setup, tiled: false, prefetches_out: false, kc_bytes: 0, group_bytes: super::B_GROUP_BYTES, convert: super::convert::RowConverter::scalar(), writeout: super::writeout::WriteOut::scalar() };

/// # Safety
/// The [`Tile`] contract for `MR` rows, `wsum` non-null; the CPU has AVX512-VNNI and BW.
unsafe fn tile(t: &Tile<i8, i32>) {
    // SAFETY: forwarded.
    unsafe { tile_impl(t) }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn tile_impl(t: &Tile<i8, i32>) {
    // The first chunk starts from `−128 · Σ_k w` (the offset's correction, wrapping like the
    // sums); later chunks continue from `c`.
    let mut acc = [[_mm512_setzero_si512(); 2]; MR];
    for (r, acc) in acc.iter_mut().enumerate() {
        // SAFETY: `c` holds MR × NR; the 32 outputs' sums exist (int8 driver).
        *acc = unsafe {
            if t.accumulate {
                [
                    _mm512_loadu_si512(t.c.add(r * NR) as *const _),
                    _mm512_loadu_si512(t.c.add(r * NR + PANEL) as *const _),
                ]
            } else {
                let s = |at: usize| _mm512_slli_epi32::<7>(_mm512_loadu_si512(t.wsum.add(at) as *const _));
                [_mm512_sub_epi32(_mm512_setzero_si512(), s(0)), _mm512_sub_epi32(_mm512_setzero_si512(), s(PANEL))]
            }
        };
    }
    let w1 = t.wpanel;
    for p in 0..t.kc / 4 {
        // SAFETY (all loads): in bounds by the Tile contract; unaligned loads.
        let (b0, b1) = unsafe {
            (
                _mm512_loadu_si512(t.w.add(p * 4 * PANEL) as *const _),
                _mm512_loadu_si512(t.w.add(w1 + p * 4 * PANEL) as *const _),
            )
        };
        for (r, acc) in acc.iter_mut().enumerate() {
            let quad = unsafe { (t.a.add(r * t.lda + 4 * p) as *const i32).read_unaligned() };
            let a = _mm512_set1_epi32(quad ^ 0x8080_8080u32 as i32);
            acc[0] = _mm512_dpbusd_epi32(acc[0], a, b0);
            acc[1] = _mm512_dpbusd_epi32(acc[1], a, b1);
        }
    }
    for (r, acc) in acc.iter().enumerate() {
        // SAFETY: `c` holds MR × NR.
        unsafe {
            _mm512_storeu_si512(t.c.add(r * NR) as *mut _, acc[0]);
            _mm512_storeu_si512(t.c.add(r * NR + PANEL) as *mut _, acc[1]);
        }
    }
}
