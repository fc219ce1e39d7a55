//! The GELU in AVX-512F intrinsics: the erfc of [`super`] with `vrcp14ps` and one Newton step in
//! place of the division (`vdivps` on zmm issues once per ~16 cycles; the rest of the formula
//! is ~25 FMA-port operations per 16 lanes) and `vscalefps` for the power of two (no clamping,
//! no exponent arithmetic).

use super::GeluPoly;
use core::arch::x86_64::*;

/// Lanes `0..len` of a 16-lane block.
fn lanes(len: usize) -> __mmask16 {
    if len >= 16 { 0xffff } else { (1u16 << len) - 1 }
}

/// GELU of 16 lanes with the polynomials of `p` (also the low-precision write-out's, on its
/// registers: `lowp::writeout`).
///
/// # Safety
/// The CPU has AVX-512F.
#[inline]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn gelu16(x: __m512, p: &GeluPoly) -> __m512 {
    // z ≤ 1e4: keeps the Newton step finite for infinite x (t = 0, then exp2 underflows to 0
    // as it would have), and changes no finite result (erfc(1e4) is 0 in f32 either way).
    let z = _mm512_min_ps(_mm512_mul_ps(_mm512_abs_ps(x), _mm512_set1_ps(core::f32::consts::FRAC_1_SQRT_2)), _mm512_set1_ps(1e4));
    let d = _mm512_fmadd_ps(z, _mm512_set1_ps(0.5), _mm512_set1_ps(1.0));
    let r = _mm512_rcp14_ps(d);
    // t = r·(2 − d·r): the relative error 2⁻¹⁴ of `vrcp14ps` squared, below f32's rounding.
    let t = _mm512_mul_ps(r, _mm512_fnmadd_ps(d, r, _mm512_set1_ps(2.0)));
    let mut q = _mm512_set1_ps(p.erfc[0]);
    for c in &p.erfc[1..] {
        q = _mm512_fmadd_ps(q, t, _mm512_set1_ps(*c));
    }
    let a = _mm512_mul_ps(_mm512_fnmadd_ps(z, z, q), _mm512_set1_ps(core::f32::consts::LOG2_E));
    let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(a);
    let f = _mm512_sub_ps(a, n);
    let mut e = _mm512_set1_ps(p.exp2[0]);
    for c in &p.exp2[1..] {
        e = _mm512_fmadd_ps(e, f, _mm512_set1_ps(*c));
    }
    let half_erfc = _mm512_mul_ps(_mm512_mul_ps(t, _mm512_set1_ps(0.5)), _mm512_scalef_ps(e, n));
    let pos = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(x, _mm512_setzero_ps());
    let s = _mm512_mask_sub_ps(half_erfc, pos, _mm512_set1_ps(1.0), half_erfc);
    _mm512_mul_ps(x, s)
}

/// `x = gelu(x)` in place with the polynomials of `p`.
///
/// # Safety
/// The CPU has AVX-512F.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn gelu(x: &mut [f32], p: &GeluPoly) {
    for c in x.chunks_mut(16) {
        let m = lanes(c.len());
        // SAFETY: masked lanes stay within the chunk; the CPU has AVX-512F (caller).
        unsafe {
            let v = _mm512_maskz_loadu_ps(m, c.as_ptr());
            _mm512_mask_storeu_ps(c.as_mut_ptr(), m, gelu16(v, p));
        }
    }
}
