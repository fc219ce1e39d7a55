//! aarch64 FEAT_FHM micro-kernel for the f16 precision (`super::f16`): `fmlal` / `fmlal2` by
//! element, 4 rows × 32 outputs, one 16-output panel at a time (16 f32x4 accumulators). Each
//! instruction multiplies 4 f16 weights (the low or high half of 8 outputs at one K) by one f16
//! activation and adds the exact products to f32 sums with one rounding (FPCR's mode; Linux
//! starts processes in round-to-nearest without flush-to-zero), so it is bit-identical to the
//! scalar definition.
//!
//! Inline asm: `vfmlalq_laneq_low_f16` takes `float16x8_t`, whose loads are not stable Rust.

use super::f16::F16Kernel;
use super::{no_setup, Tile, NR, PANEL};
use core::arch::aarch64::*;
use core::arch::asm;
use half::f16;

const MR: usize = 4;

pub(super) const KERNEL: F16Kernel =
    F16Kernel { name: "neon-fhm", mr: MR, kgroup: 1, tile, begin: no_setup, end: no_setup, tiled: false, prefetches_out: false, kc_bytes: super::KC_BYTES, group_bytes: super::B_GROUP_BYTES, convert: super::convert::RowConverter::scalar(), writeout: super::writeout::WriteOut::scalar() };

/// `lo += w[0..4] · a[L]`, `hi += w[4..8] · a[L]` (f16 lanes carried as u16). The indexed
/// operand must be one of v0-v15 for a 16-bit element.
#[inline(always)]
fn fmlal_pair<const L: i32>(lo: float32x4_t, hi: float32x4_t, w: uint16x8_t, a: uint16x8_t) -> (float32x4_t, float32x4_t) {
    let (mut lo, mut hi) = (lo, hi);
    // SAFETY: register-only instructions; callers run with `fp16` and `fhm` enabled.
    unsafe {
        asm!("fmlal {lo:v}.4s, {w:v}.4h, {a:v}.h[{l}]",
             "fmlal2 {hi:v}.4s, {w:v}.4h, {a:v}.h[{l}]",
             lo = inout(vreg) lo, hi = inout(vreg) hi, w = in(vreg) w, a = in(vreg_low16) a,
             l = const L, options(pure, nomem, nostack, preserves_flags));
    }
    (lo, hi)
}

/// # Safety
/// The [`Tile`] contract for `MR` rows, weights in the `[k][16]` layout; the CPU has FEAT_FP16
/// and FEAT_FHM (checked by `F16Isa::kernel`).
unsafe fn tile(t: &Tile<f16, f32>) {
    // SAFETY: forwarded.
    unsafe { tile_impl(t) }
}

#[target_feature(enable = "neon,fp16,fhm")]
unsafe fn tile_impl(t: &Tile<f16, f32>) {
    let (a, w) = (t.a as *const u16, t.w as *const u16);
    for half in 0..NR / PANEL {
        let w = unsafe { w.add(half * t.wpanel) };
        let c = |r: usize, j: usize| unsafe { t.c.add(r * NR + half * PANEL + 4 * j) };
        // acc[r][j]: row r, outputs 4j .. 4j + 4 of the panel.
        let mut acc = [[vdupq_n_f32(0.0); 4]; MR];
        if t.accumulate {
            for (r, acc) in acc.iter_mut().enumerate() {
                for (j, v) in acc.iter_mut().enumerate() {
                    // SAFETY: `c` holds MR × NR.
                    *v = unsafe { vld1q_f32(c(r, j)) };
                }
            }
        }
        for k0 in (0..t.kc).step_by(8) {
            // SAFETY (all loads): in bounds by the Tile contract (kc a multiple of 32).
            let rows: [uint16x8_t; MR] = core::array::from_fn(|r| unsafe { vld1q_u16(a.add(r * t.lda + k0)) });
            macro_rules! step {
                ($l:literal) => {
                    let wk = unsafe { [vld1q_u16(w.add((k0 + $l) * PANEL)), vld1q_u16(w.add((k0 + $l) * PANEL + 8))] };
                    for (acc, row) in acc.iter_mut().zip(&rows) {
                        (acc[0], acc[1]) = fmlal_pair::<$l>(acc[0], acc[1], wk[0], *row);
                        (acc[2], acc[3]) = fmlal_pair::<$l>(acc[2], acc[3], wk[1], *row);
                    }
                };
            }
            step!(0);
            step!(1);
            step!(2);
            step!(3);
            step!(4);
            step!(5);
            step!(6);
            step!(7);
        }
        for (r, acc) in acc.iter().enumerate() {
            for (j, v) in acc.iter().enumerate() {
                // SAFETY: `c` holds MR × NR.
                unsafe { vst1q_f32(c(r, j), *v) };
            }
        }
    }
}
