//! aarch64 FEAT_BF16 micro-kernel: `bfmmla`, 4 rows × 32 outputs. One `bfmmla` multiplies a
//! 2 × 4 block of bf16 activations by a 4 × 2 block of bf16 weights into a 2 × 2 block of f32
//! sums, so the weights are packed with 4 K values per output (`[k / 4][16][4]`: one 16-byte
//! vector = 2 outputs × 4 K) and two activation rows are interleaved 8 bytes at a time.
//!
//! Rounding (Arm ARM, `BFMatMulAdd` / `BFDotAdd` with FPCR.EBF = 0): per output and K pair,
//! `sum = R(sum + R(a₀·b₀ + a₁·b₁))` in K order, the products exact, `R` rounding to *odd* (not
//! to nearest), inputs and results flushed to zero when subnormal, FPCR ignored. So it is not
//! `vdpbf16ps`'s order or rounding: tests/kernels_lowp.rs holds it bit-exact to that definition.
//!
//! Inline asm: `vbfmmlaq_f32` is not in stable Rust (the bf16 NEON types are unstable).

use super::{no_setup, Bf16Kernel, Tile, NR, PANEL};
use core::arch::aarch64::*;
use core::arch::asm;

const MR: usize = 4;

pub(super) const KERNEL: Bf16Kernel =
    Bf16Kernel { name: "neon-bfmmla", mr: MR, kgroup: 4, tile, begin: no_setup, end: no_setup, tiled: false, prefetches_out: false, kc_bytes: super::KC_BYTES, group_bytes: super::B_GROUP_BYTES, convert: super::convert::RowConverter::scalar(), writeout: super::writeout::WriteOut::scalar() };

/// `acc (2 × 2) += a (2 × 4) · b (2 × 4)ᵀ`, bf16 lanes carried as u16.
#[inline(always)]
fn bfmmla(acc: float32x4_t, a: uint16x8_t, b: uint16x8_t) -> float32x4_t {
    let mut acc = acc;
    // SAFETY: a register-only instruction; callers run with `bf16` enabled.
    unsafe {
        asm!("bfmmla {acc:v}.4s, {a:v}.8h, {b:v}.8h", acc = inout(vreg) acc, a = in(vreg) a,
             b = in(vreg) b, options(pure, nomem, nostack, preserves_flags));
    }
    acc
}

/// # Safety
/// The [`Tile`] contract for `MR` rows, weights in the 4-K layout; the CPU has FEAT_BF16
/// (checked by `Bf16Isa::kernel`).
unsafe fn tile(t: &Tile<u16, f32>) {
    // SAFETY: forwarded.
    unsafe { tile_impl(t) }
}

#[target_feature(enable = "neon,bf16")]
unsafe fn tile_impl(t: &Tile<u16, f32>) {
    // As the I8MM kernel: one panel at a time, 2 row pairs × 8 output pairs of accumulators.
    for half in 0..NR / PANEL {
        let w = unsafe { t.w.add(half * t.wpanel) };
        let c = |r: usize, q: usize| unsafe { t.c.add(r * NR + half * PANEL + 2 * q) };
        let mut acc = [[vdupq_n_f32(0.0); PANEL / 2]; MR / 2];
        if t.accumulate {
            for (p, acc) in acc.iter_mut().enumerate() {
                for (q, a) in acc.iter_mut().enumerate() {
                    // SAFETY: `c` holds MR × NR.
                    *a = unsafe { vcombine_f32(vld1_f32(c(2 * p, q)), vld1_f32(c(2 * p + 1, q))) };
                }
            }
        }
        for k0 in (0..t.kc).step_by(8) {
            // SAFETY (all loads): in bounds by the Tile contract (kc a multiple of 32).
            let rows: [uint64x2_t; MR] =
                core::array::from_fn(|r| unsafe { vreinterpretq_u64_u16(vld1q_u16(t.a.add(r * t.lda + k0))) });
            for h in 0..2 {
                let a: [uint16x8_t; MR / 2] = core::array::from_fn(|p| {
                    let (r0, r1) = (rows[2 * p], rows[2 * p + 1]);
                    vreinterpretq_u16_u64(if h == 0 { vzip1q_u64(r0, r1) } else { vzip2q_u64(r0, r1) })
                });
                let b: [uint16x8_t; PANEL / 2] =
                    core::array::from_fn(|q| unsafe { vld1q_u16(w.add((k0 + 4 * h) * PANEL + 8 * q)) });
                for (acc, a) in acc.iter_mut().zip(&a) {
                    for (acc, b) in acc.iter_mut().zip(&b) {
                        *acc = bfmmla(*acc, *a, *b);
                    }
                }
            }
        }
        for (p, acc) in acc.iter().enumerate() {
            for (q, a) in acc.iter().enumerate() {
                // SAFETY: `c` holds MR × NR.
                unsafe {
                    vst1_f32(c(2 * p, q), vget_low_f32(*a));
                    vst1_f32(c(2 * p + 1, q), vget_high_f32(*a));
                }
            }
        }
    }
}
