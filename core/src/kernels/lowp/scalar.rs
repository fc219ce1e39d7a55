//! The portable micro-kernels and the reference the SIMD ones are tested against: plain Rust,
//! any target. bf16 follows `vdpbf16ps` exactly — per output, for each K pair, first the odd
//! product then the even one is added, each sum rounded to f32 (nearest even) and flushed to
//! zero if subnormal; a product of two bf16 values is exact in f32 — so AVX512-BF16 agrees
//! with it bit for bit. int8 sums are exact in i32, so every int8 kernel agrees bit for bit.

use super::{no_setup, Bf16Kernel, I8Kernel, Tile, NR, PANEL};
use half::bf16;

/// Rows per call (any divisor of `MR` would do: speed is not this kernel's purpose).
const MR: usize = 8;

pub(super) const BF16: Bf16Kernel =
    Bf16Kernel { name: "scalar", mr: MR, kgroup: 2, tile: bf16_tile, begin: no_setup, end: no_setup, tiled: false, prefetches_out: false, kc_bytes: super::KC_BYTES, group_bytes: super::B_GROUP_BYTES, convert: super::convert::RowConverter::scalar(), writeout: super::writeout::WriteOut::scalar() };
pub(super) const I8: I8Kernel =
    I8Kernel { name: "scalar", mr: MR, kgroup: 4, tile: i8_tile, begin: no_setup, end: no_setup, tiled: false, prefetches_out: false, kc_bytes: super::KC_BYTES, group_bytes: super::B_GROUP_BYTES, convert: super::convert::RowConverter::scalar(), writeout: super::writeout::WriteOut::scalar() };

/// The scalar bf16 kernel (runs everywhere).
pub fn bf16_kernel() -> Bf16Kernel {
    BF16
}

/// The scalar int8 kernel (runs everywhere).
pub fn i8_kernel() -> I8Kernel {
    I8
}

/// Flush-to-zero, keeping the sign, as the bf16 dot-product instructions do.
pub fn ftz(x: f32) -> f32 {
    if x != 0.0 && x.abs() < f32::MIN_POSITIVE {
        0.0f32.copysign(x)
    } else {
        x
    }
}

/// One `vdpbf16ps` lane step: `acc + a_odd·b_odd`, then `+ a_even·b_even`, `a`/`b` a K pair.
pub fn bf16_pair_step(acc: f32, a: [u16; 2], b: [u16; 2]) -> f32 {
    let f = |v: u16| bf16::from_bits(v).to_f32();
    let acc = ftz(acc + f(a[1]) * f(b[1]));
    ftz(acc + f(a[0]) * f(b[0]))
}

/// # Safety
/// The [`Tile`] contract for `MR` rows.
unsafe fn bf16_tile(t: &Tile<u16, f32>) {
    // SAFETY: the Tile contract: `MR` rows of `kc`, two panel chunks of `kc × PANEL` at
    // `wpanel` apart, `MR × NR` out.
    let (a, w, c) = unsafe {
        (
            core::slice::from_raw_parts(t.a, (MR - 1) * t.lda + t.kc),
            core::slice::from_raw_parts(t.w, t.wpanel + t.kc * PANEL),
            core::slice::from_raw_parts_mut(t.c, MR * NR),
        )
    };
    for r in 0..MR {
        let row = &a[r * t.lda..r * t.lda + t.kc];
        for j in 0..NR {
            let panel = &w[(j / PANEL) * t.wpanel..][..t.kc * PANEL];
            let mut acc = if t.accumulate { c[r * NR + j] } else { 0.0 };
            for (p, ap) in row.chunks_exact(2).enumerate() {
                let bp = &panel[p * 2 * PANEL + 2 * (j % PANEL)..][..2];
                acc = bf16_pair_step(acc, [ap[0], ap[1]], [bp[0], bp[1]]);
            }
            c[r * NR + j] = acc;
        }
    }
}

/// # Safety
/// The [`Tile`] contract for `MR` rows.
unsafe fn i8_tile(t: &Tile<i8, i32>) {
    // SAFETY: as for `bf16_tile`.
    let (a, w, c) = unsafe {
        (
            core::slice::from_raw_parts(t.a, (MR - 1) * t.lda + t.kc),
            core::slice::from_raw_parts(t.w, t.wpanel + t.kc * PANEL),
            core::slice::from_raw_parts_mut(t.c, MR * NR),
        )
    };
    for r in 0..MR {
        let row = &a[r * t.lda..r * t.lda + t.kc];
        for j in 0..NR {
            let panel = &w[(j / PANEL) * t.wpanel..][..t.kc * PANEL];
            let mut acc = if t.accumulate { c[r * NR + j] } else { 0 };
            for (p, aq) in row.chunks_exact(4).enumerate() {
                let bq = &panel[p * 4 * PANEL + 4 * (j % PANEL)..][..4];
                for i in 0..4 {
                    acc += aq[i] as i32 * bq[i] as i32;
                }
            }
            c[r * NR + j] = acc;
        }
    }
}
