//! AVX512-BF16 micro-kernel: `vdpbf16ps` (Zen 4, Sapphire Rapids and later), 8 rows × 32
//! outputs in 16 zmm accumulators. Each instruction adds one K pair's two products to 16
//! outputs; a row's pair is broadcast as one dword, the packed panel row is the other operand
//! as it is. Same order and rounding as the scalar reference, so bit-identical to it.

use super::{no_setup, Bf16Kernel, Tile, NR, PANEL};
use core::arch::x86_64::*;

const MR: usize = 8;

/// The whole K per call (`kc_bytes: 0`): 3–20% faster than 512-byte chunks on Zen 5 (ViT-L
/// shapes, 1 and 2 threads, `examples/lowp_blocking.rs`).
pub(super) const KERNEL: Bf16Kernel =
    Bf16Kernel { name: "avx512-bf16", mr: MR, kgroup: 2, tile, begin: no_setup, end: no_setup, tiled: false, prefetches_out: false, kc_bytes: 0, group_bytes: super::B_GROUP_BYTES, convert: super::convert::RowConverter::scalar(), writeout: super::writeout::WriteOut::scalar() };

/// # Safety
/// The [`Tile`] contract for `MR` rows; the CPU has AVX512-BF16 (checked by `Bf16Isa::kernel`).
unsafe fn tile(t: &Tile<u16, f32>) {
    // SAFETY: forwarded.
    unsafe { tile_impl(t) }
}

#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn tile_impl(t: &Tile<u16, f32>) {
    let mut acc = [[_mm512_setzero_ps(); 2]; MR];
    if t.accumulate {
        for (r, acc) in acc.iter_mut().enumerate() {
            // SAFETY: `c` holds MR × NR.
            unsafe { *acc = [_mm512_loadu_ps(t.c.add(r * NR)), _mm512_loadu_ps(t.c.add(r * NR + PANEL))] };
        }
    }
    let w1 = t.wpanel;
    for p in 0..t.kc / 2 {
        // SAFETY (all loads): in bounds by the Tile contract; unaligned loads.
        let (b0, b1): (__m512bh, __m512bh) = unsafe {
            (
                core::mem::transmute::<__m512i, __m512bh>(_mm512_loadu_si512(t.w.add(p * 2 * PANEL) as *const _)),
                core::mem::transmute::<__m512i, __m512bh>(_mm512_loadu_si512(t.w.add(w1 + p * 2 * PANEL) as *const _)),
            )
        };
        for (r, acc) in acc.iter_mut().enumerate() {
            let pair = unsafe { (t.a.add(r * t.lda + 2 * p) as *const i32).read_unaligned() };
            // SAFETY: a zmm of 32 bf16 lanes is a zmm of 16 dwords, bit for bit.
            let a = unsafe { core::mem::transmute::<__m512i, __m512bh>(_mm512_set1_epi32(pair)) };
            acc[0] = _mm512_dpbf16_ps(acc[0], a, b0);
            acc[1] = _mm512_dpbf16_ps(acc[1], a, b1);
        }
    }
    for (r, acc) in acc.iter().enumerate() {
        // SAFETY: `c` holds MR × NR.
        unsafe {
            _mm512_storeu_ps(t.c.add(r * NR), acc[0]);
            _mm512_storeu_ps(t.c.add(r * NR + PANEL), acc[1]);
        }
    }
}
