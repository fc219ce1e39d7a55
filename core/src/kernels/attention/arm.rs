//! NEON instantiation: 16 lanes as four 128-bit registers, with fused multiply-adds (which
//! the portable code cannot get: Rust never contracts `a * b + c`).

use super::{chunk_each_tile, Bufs, Chunk, Lanes, EXP2_C, EXP2_MIN, ROUND_MAGIC};
use core::arch::aarch64::*;

#[derive(Clone, Copy)]
struct Neon([float32x4_t; 4]);

#[inline(always)]
fn map(a: Neon, f: impl Fn(float32x4_t) -> float32x4_t) -> Neon {
    Neon([f(a.0[0]), f(a.0[1]), f(a.0[2]), f(a.0[3])])
}

#[inline(always)]
fn zip(a: Neon, b: Neon, f: impl Fn(float32x4_t, float32x4_t) -> float32x4_t) -> Neon {
    Neon([
        f(a.0[0], b.0[0]),
        f(a.0[1], b.0[1]),
        f(a.0[2], b.0[2]),
        f(a.0[3], b.0[3]),
    ])
}

// SAFETY: NEON is enabled for the whole build (this module is cfg'd on it).
unsafe impl Lanes for Neon {
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        // SAFETY: 16 readable values (caller).
        unsafe {
            Neon([
                vld1q_f32(p),
                vld1q_f32(p.add(4)),
                vld1q_f32(p.add(8)),
                vld1q_f32(p.add(12)),
            ])
        }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        // SAFETY: 16 writable values (caller).
        unsafe {
            for i in 0..4 {
                vst1q_f32(p.add(4 * i), self.0[i]);
            }
        }
    }
    #[inline(always)]
    fn splat(x: f32) -> Self {
        // SAFETY: NEON is baseline here.
        Neon([unsafe { vdupq_n_f32(x) }; 4])
    }
    #[inline(always)]
    fn mul_add(self, b: Self, c: Self) -> Self {
        // SAFETY: NEON is baseline here.
        Neon([0, 1, 2, 3].map(|i| unsafe { vfmaq_f32(c.0[i], self.0[i], b.0[i]) }))
    }
    #[inline(always)]
    fn mul(self, b: Self) -> Self {
        // SAFETY: NEON is baseline here.
        zip(self, b, |x, y| unsafe { vmulq_f32(x, y) })
    }
    #[inline(always)]
    fn add(self, b: Self) -> Self {
        // SAFETY: NEON is baseline here.
        zip(self, b, |x, y| unsafe { vaddq_f32(x, y) })
    }
    #[inline(always)]
    fn sub(self, b: Self) -> Self {
        // SAFETY: NEON is baseline here.
        zip(self, b, |x, y| unsafe { vsubq_f32(x, y) })
    }
    #[inline(always)]
    fn max(self, b: Self) -> Self {
        // SAFETY: NEON is baseline here.
        zip(self, b, |x, y| unsafe { vmaxq_f32(x, y) })
    }
    #[inline(always)]
    fn exp2(self) -> Self {
        // SAFETY: NEON is baseline here. Same algorithm as `exp2_lane`.
        map(self, |x| unsafe {
            let x = vmaxq_f32(x, vdupq_n_f32(EXP2_MIN));
            let t = vaddq_f32(x, vdupq_n_f32(ROUND_MAGIC));
            let f = vsubq_f32(x, vsubq_f32(t, vdupq_n_f32(ROUND_MAGIC)));
            let mut p = vdupq_n_f32(EXP2_C[6]);
            for c in EXP2_C[..6].iter().rev() {
                p = vfmaq_f32(vdupq_n_f32(*c), p, f);
            }
            p = vfmaq_f32(vdupq_n_f32(1.0), p, f);
            let bias = 127 - ROUND_MAGIC.to_bits() as i32;
            let e = vshlq_n_s32::<23>(vaddq_s32(vreinterpretq_s32_f32(t), vdupq_n_s32(bias)));
            vmulq_f32(p, vreinterpretq_f32_s32(e))
        })
    }
}

/// # Safety
/// See `chunk_each_tile`.
pub(super) unsafe fn chunk_neon(b: &Bufs, tiles: usize, d: usize, c: Chunk) {
    // SAFETY: forwarded contract; NEON is baseline. 32 registers: 4 keys x 4 quarters of
    // accumulators plus the query vector.
    unsafe { chunk_each_tile::<Neon, 4, 4>(b, tiles, d, c) }
}
