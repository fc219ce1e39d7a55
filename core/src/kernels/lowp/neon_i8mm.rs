//! aarch64 FEAT_I8MM micro-kernel: `smmla`, 4 rows × 32 outputs. One `smmla` multiplies a
//! 2 × 8 block of activations (two rows, 8 K) by an 8 × 2 block of weights (two outputs, 8 K)
//! into a 2 × 2 block of i32 sums, so the weights are packed with 8 K values per output
//! (`[k / 8][16][8]`: one 16-byte vector = 2 outputs × 8 K) and two activation rows are
//! interleaved 8 bytes at a time as they are loaded. Signed × signed, exact i32 sums: identical
//! to the scalar reference.
//!
//! Inline asm: `vmmlaq_s32` is not stable Rust (`stdarch_neon_i8mm`).

use super::{no_setup, I8Kernel, Tile, NR, PANEL};
use core::arch::aarch64::*;
use core::arch::asm;

const MR: usize = 4;

pub(super) const KERNEL: I8Kernel =
    I8Kernel { name: "neon-i8mm", mr: MR, kgroup: 8, tile, begin: no_setup, end: no_setup, tiled: false, prefetches_out: false, kc_bytes: super::KC_BYTES, group_bytes: super::B_GROUP_BYTES, convert: super::convert::RowConverter::scalar(), writeout: super::writeout::WriteOut::scalar() };

/// `acc (2 × 2) += a (2 × 8) · b (2 × 8)ᵀ`.
#[inline(always)]
fn smmla(acc: int32x4_t, a: int8x16_t, b: int8x16_t) -> int32x4_t {
    let mut acc = acc;
    // SAFETY: a register-only instruction; callers run with `i8mm` enabled.
    unsafe {
        asm!("smmla {acc:v}.4s, {a:v}.16b, {b:v}.16b", acc = inout(vreg) acc, a = in(vreg) a,
             b = in(vreg) b, options(pure, nomem, nostack, preserves_flags));
    }
    acc
}

/// # Safety
/// The [`Tile`] contract for `MR` rows, weights in the 8-K layout; the CPU has FEAT_I8MM
/// (checked by `I8Isa::kernel`).
unsafe fn tile(t: &Tile<i8, i32>) {
    // SAFETY: forwarded.
    unsafe { tile_impl(t) }
}

#[target_feature(enable = "neon,i8mm")]
unsafe fn tile_impl(t: &Tile<i8, i32>) {
    // One panel (8 output pairs) at a time: 2 row pairs × 8 output pairs = 16 accumulators,
    // each `[r0·c0, r0·c1, r1·c0, r1·c1]`.
    for half in 0..NR / PANEL {
        let w = unsafe { t.w.add(half * t.wpanel) };
        let c = |r: usize, q: usize| unsafe { t.c.add(r * NR + half * PANEL + 2 * q) };
        let mut acc = [[vdupq_n_s32(0); PANEL / 2]; MR / 2];
        if t.accumulate {
            for (p, acc) in acc.iter_mut().enumerate() {
                for (q, a) in acc.iter_mut().enumerate() {
                    // SAFETY: `c` holds MR × NR.
                    *a = unsafe { vcombine_s32(vld1_s32(c(2 * p, q)), vld1_s32(c(2 * p + 1, q))) };
                }
            }
        }
        for k0 in (0..t.kc).step_by(16) {
            // SAFETY (all loads): in bounds by the Tile contract (kc a multiple of 64).
            let rows: [int64x2_t; MR] =
                core::array::from_fn(|r| unsafe { vreinterpretq_s64_s8(vld1q_s8(t.a.add(r * t.lda + k0))) });
            for h in 0..2 {
                // Row pair p, K k0 + 8h .. +8: the low or high 8 bytes of both rows.
                let a: [int8x16_t; MR / 2] = core::array::from_fn(|p| {
                    let (r0, r1) = (rows[2 * p], rows[2 * p + 1]);
                    vreinterpretq_s8_s64(if h == 0 { vzip1q_s64(r0, r1) } else { vzip2q_s64(r0, r1) })
                });
                let b: [int8x16_t; PANEL / 2] =
                    core::array::from_fn(|q| unsafe { vld1q_s8(w.add((k0 + 8 * h) * PANEL + 16 * q)) });
                for (acc, a) in acc.iter_mut().zip(&a) {
                    for (acc, b) in acc.iter_mut().zip(&b) {
                        *acc = smmla(*acc, *a, *b);
                    }
                }
            }
        }
        for (p, acc) in acc.iter().enumerate() {
            for (q, a) in acc.iter().enumerate() {
                // SAFETY: `c` holds MR × NR.
                unsafe {
                    vst1_s32(c(2 * p, q), vget_low_s32(*a));
                    vst1_s32(c(2 * p + 1, q), vget_high_s32(*a));
                }
            }
        }
    }
}
