//! The bf16 attention's products on AMX-BF16 (`tdpbf16ps`), one tile of 16 queries at a time;
//! the conversions and the softmax are the zmm steps of [`super::avx512_bf16`]. Tiles (the
//! configuration of `lowp::amx`: eight 16 × 64-byte tiles): C = tmm0..3, B = tmm4, A = tmm5..7.
//!
//! - Scores `Sᵀ = K·Qᵀ`: C_kt = 16 keys × 16 queries (f32) for the chunk's four key tiles; per 32
//!   elements of the head, B = the tile's queries `[16 pairs][16][2]`, A = 16 key rows.
//! - `Oᵀ += Vᵀ·Pᵀ`: C = 16 output elements × 16 queries loaded from the accumulator, four at a
//!   time; per 32 keys, B = the weights `[16 pairs][16][2]`, A = 16 rows of the transposed V.

use super::avx512_bf16 as vector;
use super::bf16::{Ahead, Bufs, Ctx, Next, Products, KT};
use super::{KvBlock, KvBlocks, LANES};
use core::arch::asm;

macro_rules! tload {
    ($t:literal, $p:expr, $stride:expr) => {
        asm!(concat!("tileloadd tmm", $t, ", [{p} + {s}*1]"), p = in(reg) $p, s = in(reg) $stride, options(nostack, readonly, preserves_flags))
    };
}
macro_rules! tstore {
    ($t:literal, $p:expr, $stride:expr) => {
        asm!(concat!("tilestored [{p} + {s}*1], tmm", $t), p = in(reg) $p, s = in(reg) $stride, options(nostack, preserves_flags))
    };
}
macro_rules! tzero {
    ($t:literal) => {
        asm!(concat!("tilezero tmm", $t), options(nostack, nomem, preserves_flags))
    };
}
macro_rules! tdp {
    ($c:literal, $a:literal, $b:literal) => {
        asm!(concat!("tdpbf16ps tmm", $c, ", tmm", $a, ", tmm", $b), options(nostack, nomem, preserves_flags))
    };
}

/// Row bytes of every tile operand but the K and V chunks'.
const ROW: usize = 64;

struct Amx;

// SAFETY: only instantiated by `items`, whose caller checked AMX-BF16 (tiles configured there).
unsafe impl Products for Amx {
    #[inline(always)]
    unsafe fn scores(qb: *const u16, kb: *const u16, s: *mut f32, dp: usize) {
        let ks = dp * 2; // bytes per key row
        // SAFETY: the trait's contract bounds every tile read (16 rows at the strides below
        // inside qb / kb) and write (the 64 score rows); tiles configured by `items`.
        unsafe {
            tzero!(0);
            tzero!(1);
            tzero!(2);
            tzero!(3);
            for step in 0..dp / 32 {
                let b = qb.add(step * 16 * 32);
                let a = kb.add(step * 32);
                tload!(4, b, ROW);
                tload!(5, a, ks);
                tdp!(0, 5, 4);
                tload!(6, a.add(16 * dp), ks);
                tdp!(1, 6, 4);
                tload!(7, a.add(32 * dp), ks);
                tdp!(2, 7, 4);
                tload!(5, a.add(48 * dp), ks);
                tdp!(3, 5, 4);
            }
            tstore!(0, s, ROW);
            tstore!(1, s.add(16 * LANES), ROW);
            tstore!(2, s.add(32 * LANES), ROW);
            tstore!(3, s.add(48 * LANES), ROW);
        }
    }

    #[inline(always)]
    unsafe fn weighted_values(vt: *const u16, pb: *const u32, o: *mut f32, dp: usize) {
        const VS: usize = KT * 2; // bytes per transposed V row
        // SAFETY: as for `scores`: rows e < dp of vt and o, the KT/2 pair rows of pb.
        unsafe {
            let mut eb = 0;
            while eb + 4 <= dp / 16 {
                let (c, a) = (o.add(eb * 16 * LANES), vt.add(eb * 16 * KT));
                tload!(0, c, ROW);
                tload!(1, c.add(16 * LANES), ROW);
                tload!(2, c.add(32 * LANES), ROW);
                tload!(3, c.add(48 * LANES), ROW);
                for step in 0..KT / 32 {
                    let a = a.add(step * 32);
                    tload!(4, pb.add(step * 16 * LANES), ROW);
                    tload!(5, a, VS);
                    tdp!(0, 5, 4);
                    tload!(6, a.add(16 * KT), VS);
                    tdp!(1, 6, 4);
                    tload!(7, a.add(32 * KT), VS);
                    tdp!(2, 7, 4);
                    tload!(5, a.add(48 * KT), VS);
                    tdp!(3, 5, 4);
                }
                tstore!(0, c, ROW);
                tstore!(1, c.add(16 * LANES), ROW);
                tstore!(2, c.add(32 * LANES), ROW);
                tstore!(3, c.add(48 * LANES), ROW);
                eb += 4;
            }
            while eb < dp / 16 {
                let (c, a) = (o.add(eb * 16 * LANES), vt.add(eb * 16 * KT));
                tload!(0, c, ROW);
                for step in 0..KT / 32 {
                    tload!(4, pb.add(step * 16 * LANES), ROW);
                    tload!(5, a.add(step * 32), VS);
                    tdp!(0, 5, 4);
                }
                tstore!(0, c, ROW);
                eb += 1;
            }
        }
    }

    #[inline(always)]
    unsafe fn softmax(s: &[f32], len: usize, m: &mut [f32], l: &mut [f32], pb: &mut [u32], ot: &mut [f32], ahead: Ahead) {
        // SAFETY: AVX-512F/BW/BF16 present (the kernel's contract).
        unsafe { vector::softmax16(s, len, m, l, pb, ot, ahead) }
    }

    #[inline(always)]
    unsafe fn load_queries(ctx: &Ctx<'_>, q0: usize, nq: usize, h: usize, qb: &mut [u16]) {
        // SAFETY: as above.
        unsafe { vector::load_queries(ctx, q0, nq, h, qb) }
    }

    #[inline(always)]
    unsafe fn write_out(ctx: &Ctx<'_>, q0: usize, nq: usize, h: usize, ot: &[f32], l: &[f32]) {
        // SAFETY: the caller's contract.
        unsafe { vector::write_out(ctx, q0, nq, h, ot, l) }
    }

    #[inline(always)]
    unsafe fn convert(blk: &KvBlock<'_>, first: usize, len: usize, d: usize, dp: usize, kb: &mut [u16], vt: &mut [u16], vrow: &mut [u16]) -> bool {
        // SAFETY: as above.
        unsafe { vector::convert(blk, first, len, d, dp, kb, vt, vrow) }
    }

    unsafe fn chunk(ctx: &Ctx<'_>, b: &mut Bufs<'_>, pending: usize, next: Option<Next<'_, '_>>, tiles: usize) -> bool {
        // SAFETY: forwarded contract (AMX and AVX-512F present).
        unsafe { vector::chunk::<Amx>(ctx, b, pending, next, tiles) }
    }
}

/// Runs work items `range` of one task on AMX, configuring the tiles for this thread first and
/// releasing them after.
///
/// # Safety
/// The CPU has AMX-BF16 with the tile state granted to the process, AVX-512F and AVX512-BF16.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16,avx2,fma,f16c")]
pub(super) unsafe fn items(ctx: &Ctx<'_>, range: core::ops::Range<usize>, kv: &dyn KvBlocks, scratch: &mut [f32]) {
    // SAFETY: the caller's contract.
    unsafe { crate::kernels::lowp::amx::begin() };
    ctx.items::<Amx>(range, kv, scratch);
    // SAFETY: as above.
    unsafe { crate::kernels::lowp::amx::end() };
}
