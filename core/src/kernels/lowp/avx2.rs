//! AVX2 int8 micro-kernel, for x86-64 CPUs without VNNI (Zen 1–3, Intel before Ice Lake /
//! Alder Lake): 4 rows × 32 outputs, one 16-output panel at a time, in the packed layout of
//! the VNNI kernels (K quads, `kgroup` 4), so a model packs the same bytes for either.
//!
//! AVX2 has no 4-way byte dot product; `vpmaddubsw` multiplies unsigned by signed bytes and
//! adds pairs into i16 with saturation, which an unsigned-offset activation (up to 255 · 127 · 2)
//! would overflow. So the sign moves onto the activation instead: `|w| · (a · sgn w) = w · a`
//! (`vpabsb` once per weight vector, `vpsignb` per row), each pair at most 2 · 128 · 127 =
//! 32512 < 2¹⁵, exact; `vpmaddwd` by ones then adds the pairs into the quad's i32. Exact for
//! every weight byte (−128 included: `vpabsb` gives 128 as unsigned) and for activations in
//! ±127, which is what the driver's quantiser produces (`lowp::quantise`: clamped to ±127);
//! so the result is the exact signed sum, identical to the scalar kernel. 16 products per
//! multiply instruction against an FMA's 8: up to twice f32's rate on cores with two
//! vector-integer multiply pipes (Zen 3: 1.46× measured), but on Zen 1 (one, beside two FMA
//! pipes) about f32's (`benches/gemm_lowp.rs`; the lowp README; `Cpu::dual_imul`).

use super::{no_setup, I8Kernel, Tile, NR, PANEL};
use core::arch::x86_64::*;

const MR: usize = 4;
/// i32 lanes of a ymm: half a panel.
const LANES: usize = 8;

/// The whole K per call (`kc_bytes: 0`): 0–6% faster than 512-byte chunks on Zen 5 (ViT-L
/// shapes, 1 and 2 threads, `examples/lowp_blocking.rs`).
pub(super) const KERNEL: I8Kernel =
    I8Kernel { name: "avx2", mr: MR, kgroup: 4, tile, begin: no_setup, end: no_setup, tiled: false, prefetches_out: false, kc_bytes: 0, group_bytes: super::B_GROUP_BYTES, convert: super::convert::RowConverter::scalar(), writeout: super::writeout::WriteOut::scalar() };

/// # Safety
/// The [`Tile`] contract for `MR` rows, every activation byte in ±127; the CPU has AVX2
/// (checked by `I8Isa::kernel`).
unsafe fn tile(t: &Tile<i8, i32>) {
    // SAFETY: forwarded.
    unsafe { tile_impl(t) }
}

#[target_feature(enable = "avx2")]
unsafe fn tile_impl(t: &Tile<i8, i32>) {
    let ones = _mm256_set1_epi16(1);
    for half in 0..NR / PANEL {
        let (w, col) = (unsafe { t.w.add(half * t.wpanel) }, half * PANEL);
        let mut acc = [[_mm256_setzero_si256(); 2]; MR];
        if t.accumulate {
            for (r, acc) in acc.iter_mut().enumerate() {
                for (j, a) in acc.iter_mut().enumerate() {
                    // SAFETY: `c` holds MR × NR.
                    *a = unsafe { _mm256_loadu_si256(t.c.add(r * NR + col + j * LANES) as *const _) };
                }
            }
        }
        for p in 0..t.kc / 4 {
            // SAFETY (all loads): in bounds by the Tile contract; unaligned loads.
            let b = unsafe {
                [
                    _mm256_loadu_si256(w.add(p * 4 * PANEL) as *const _),
                    _mm256_loadu_si256(w.add(p * 4 * PANEL + 4 * LANES) as *const _),
                ]
            };
            let babs = [_mm256_abs_epi8(b[0]), _mm256_abs_epi8(b[1])];
            for (r, acc) in acc.iter_mut().enumerate() {
                let quad = unsafe { (t.a.add(r * t.lda + 4 * p) as *const i32).read_unaligned() };
                let a = _mm256_set1_epi32(quad);
                for j in 0..2 {
                    let pairs = _mm256_maddubs_epi16(babs[j], _mm256_sign_epi8(a, b[j]));
                    acc[j] = _mm256_add_epi32(acc[j], _mm256_madd_epi16(pairs, ones));
                }
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            for (j, a) in acc.iter().enumerate() {
                // SAFETY: `c` holds MR × NR.
                unsafe { _mm256_storeu_si256(t.c.add(r * NR + col + j * LANES) as *mut _, *a) };
            }
        }
    }
}
