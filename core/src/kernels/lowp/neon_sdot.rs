//! aarch64 FEAT_DotProd micro-kernel: `sdot` (by element), 4 rows × 32 outputs, in the quad
//! layout the x86 int8 kernels read (`[k / 4][16][4]`: one 16-byte vector = 4 outputs × 4 K).
//! Signed × signed bytes, so no offset correction; the i32 sums are exact, identical to the
//! scalar reference. The SDOT algorithm of the former `kernels/gemm_sdot.rs` as a `lowp` kernel.
//!
//! Inline asm: `vdotq_laneq_s32` is not stable Rust (`stdarch_neon_dotprod`).

use super::{no_setup, I8Kernel, Tile, NR, PANEL};
use core::arch::aarch64::*;
use core::arch::asm;

const MR: usize = 4;

pub(super) const KERNEL: I8Kernel =
    I8Kernel { name: "neon-sdot", mr: MR, kgroup: 4, tile, begin: no_setup, end: no_setup, tiled: false, prefetches_out: false, kc_bytes: super::KC_BYTES, group_bytes: super::B_GROUP_BYTES, convert: super::convert::RowConverter::scalar(), writeout: super::writeout::WriteOut::scalar() };

/// `acc += ` the dot products of each 4-byte group of `b` with the group `LANE` of `a`.
#[inline(always)]
fn sdot<const LANE: i32>(acc: int32x4_t, b: int8x16_t, a: int8x16_t) -> int32x4_t {
    let mut acc = acc;
    // SAFETY: a register-only instruction; callers run with `dotprod` enabled.
    unsafe {
        asm!("sdot {acc:v}.4s, {b:v}.16b, {a:v}.4b[{lane}]", acc = inout(vreg) acc, b = in(vreg) b,
             a = in(vreg) a, lane = const LANE, options(pure, nomem, nostack, preserves_flags));
    }
    acc
}

/// # Safety
/// The [`Tile`] contract for `MR` rows; the CPU has FEAT_DotProd (checked by `I8Isa::kernel`).
unsafe fn tile(t: &Tile<i8, i32>) {
    // SAFETY: forwarded.
    unsafe { tile_impl(t) }
}

#[target_feature(enable = "neon,dotprod")]
unsafe fn tile_impl(t: &Tile<i8, i32>) {
    // One panel (16 outputs) at a time: 16 accumulators, 4 row vectors, 4 weight vectors.
    for half in 0..NR / PANEL {
        let w = unsafe { t.w.add(half * t.wpanel) };
        let c = |r: usize, j: usize| unsafe { t.c.add(r * NR + half * PANEL + 4 * j) };
        let mut acc = [[vdupq_n_s32(0); 4]; MR];
        if t.accumulate {
            for (r, acc) in acc.iter_mut().enumerate() {
                for (j, a) in acc.iter_mut().enumerate() {
                    // SAFETY: `c` holds MR × NR.
                    *a = unsafe { vld1q_s32(c(r, j)) };
                }
            }
        }
        for k0 in (0..t.kc).step_by(16) {
            // SAFETY (all loads): in bounds by the Tile contract (kc a multiple of 64).
            let a: [int8x16_t; MR] = core::array::from_fn(|r| unsafe { vld1q_s8(t.a.add(r * t.lda + k0)) });
            let b = |q: usize| -> [int8x16_t; 4] {
                core::array::from_fn(|j| unsafe { vld1q_s8(w.add((k0 + 4 * q) * PANEL + 16 * j)) })
            };
            macro_rules! quad {
                ($q:literal) => {
                    let b = b($q);
                    for (acc, a) in acc.iter_mut().zip(&a) {
                        for (acc, b) in acc.iter_mut().zip(&b) {
                            *acc = sdot::<$q>(*acc, *b, *a);
                        }
                    }
                };
            }
            quad!(0);
            quad!(1);
            quad!(2);
            quad!(3);
        }
        for (r, acc) in acc.iter().enumerate() {
            for (j, a) in acc.iter().enumerate() {
                // SAFETY: `c` holds MR × NR.
                unsafe { vst1q_s32(c(r, j), *a) };
            }
        }
    }
}
