//! aarch64 dot-product micro-kernel (`SDOT`, FEAT_DotProd: Cortex-A55/A75 and later): 2 rows ×
//! 32 outputs in 16 accumulators of 4 lanes. The quad layout `[k/4][16 outputs][4]` gives 4
//! outputs' 4-byte K groups in one 16-byte vector; each row's K group is broadcast to all four
//! lanes, so one `sdot` adds 4 outputs' products. Signed by signed bytes: no offset correction
//! (VNNI's), and the exact i32 sums are the scalar reference's bit for bit. Compiled in when
//! the build enables `dotprod` (a compile-time feature on aarch64, as for every NEON path).

use super::{no_setup, I8Kernel, Tile, NR, PANEL};
use core::arch::aarch64::*;
use core::arch::asm;

const MR: usize = 2;

pub(super) const KERNEL: I8Kernel = I8Kernel { name: "neon-sdot", mr: MR, tile, begin: no_setup, end: no_setup };

/// `acc += Σ` of each 4-byte group of `a · b`. Inline asm: `vdotq_s32` is not stable Rust yet.
#[inline(always)]
fn sdot(acc: int32x4_t, a: int8x16_t, b: int8x16_t) -> int32x4_t {
    let mut acc = acc;
    // SAFETY: a register-only instruction, present because the build enables dotprod.
    unsafe {
        asm!("sdot {acc:v}.4s, {a:v}.16b, {b:v}.16b", acc = inout(vreg) acc, a = in(vreg) a,
             b = in(vreg) b, options(pure, nomem, nostack, preserves_flags));
    }
    acc
}

/// # Safety
/// The [`Tile`] contract for `MR` rows.
unsafe fn tile(t: &Tile<i8, i32>) {
    // 8 vectors of 4 outputs cover the 32 of the call: 4 from each panel.
    let mut acc = [[unsafe { vdupq_n_s32(0) }; NR / 4]; MR];
    if t.accumulate {
        for (r, acc) in acc.iter_mut().enumerate() {
            for (j, v) in acc.iter_mut().enumerate() {
                // SAFETY: `c` holds MR × NR.
                *v = unsafe { vld1q_s32(t.c.add(r * NR + 4 * j)) };
            }
        }
    }
    for g in 0..t.kc / 4 {
        // SAFETY (all loads): in bounds by the Tile contract (K group g of both panels' chunk,
        // the rows' 4 bytes at 4g).
        let w: [int8x16_t; NR / 4] = core::array::from_fn(|j| {
            let panel = if j < PANEL / 4 { 0 } else { t.wpanel };
            unsafe { vld1q_s8(t.w.add(panel + g * 4 * PANEL + 16 * (j % (PANEL / 4)))) }
        });
        for (r, acc) in acc.iter_mut().enumerate() {
            let quad = unsafe { (t.a.add(r * t.lda + 4 * g) as *const i32).read_unaligned() };
            // SAFETY: NEON (baseline on aarch64).
            let a = unsafe { vreinterpretq_s8_s32(vdupq_n_s32(quad)) };
            for (v, w) in acc.iter_mut().zip(&w) {
                *v = sdot(*v, *w, a);
            }
        }
    }
    for (r, acc) in acc.iter().enumerate() {
        for (j, v) in acc.iter().enumerate() {
            // SAFETY: `c` holds MR × NR.
            unsafe { vst1q_s32(t.c.add(r * NR + 4 * j), *v) };
        }
    }
}
