//! The write-out in AVX-512F: 16 lanes at a time, the ragged end of a segment by mask (a
//! segment is at most 32 outputs, too short for an autovectorised loop's main body at this
//! width). The residual update and the GELU are fused into the same pass, on the registers:
//! the GELU is `act`'s AVX-512 one (what `act::gelu` runs on this CPU, `WriteOut::new` checks),
//! so the values are those of the scalar order (store, then GELU the segment) bit for bit,
//! without the second pass and its per-segment dispatch (5 % of an int8 frame).

use super::WriteOut;
use crate::kernels::act::{avx512::gelu16, EXACT, ROUNDED};
use crate::kernels::epilogue::Epilogue;
use core::arch::x86_64::*;

pub(super) const WRITEOUT: WriteOut = WriteOut { name: "avx512f", bf16: bf16_entry, i8: i8_entry, i8_max: i8_max_entry };

/// Lanes `0..len` of a 16-lane block.
#[inline(always)]
fn lanes(len: usize) -> __mmask16 {
    if len >= 16 { 0xffff } else { (1u16 << len) - 1 }
}

/// Stores `d` (lanes `m`) at `dst`, and adds `g ⊙ d` to the residual `x` unless it is null:
/// a multiply then an add, as the scalar epilogue.
///
/// # Safety
/// AVX-512F; lanes `m` of `dst` (and of `x`, `g` unless null) valid.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn store(d: __m512, m: __mmask16, dst: *mut f32, x: *mut f32, g: *const f32) {
    // SAFETY: the caller's contract (masked lanes are neither read nor written).
    unsafe {
        _mm512_mask_storeu_ps(dst, m, d);
        if !x.is_null() {
            let xv = _mm512_maskz_loadu_ps(m, x);
            let gv = _mm512_maskz_loadu_ps(m, g);
            _mm512_mask_storeu_ps(x, m, _mm512_add_ps(xv, _mm512_mul_ps(gv, d)));
        }
    }
}

/// The residual's and gamma's first elements for the segment, or nulls (no residual), and the
/// bias from `col0`, or null: plain pointers, so the loops carry no `Option` (its closures
/// were not inlined into these functions).
///
/// # Safety
/// As [`Epilogue::residual_segment`]; `bias` (if any) holds `col0 + n` values.
#[inline(always)]
unsafe fn pointers(bias: Option<&[f32]>, ep: &Epilogue<'_>, r: usize, c0: usize, n: usize) -> (*const f32, *mut f32, *const f32) {
    let b = match bias {
        Some(b) => b[c0..c0 + n].as_ptr(),
        None => core::ptr::null(),
    };
    // SAFETY: the caller's contract.
    match unsafe { ep.residual_segment(r, c0, n) } {
        Some((x, g)) => (b, x.as_mut_ptr(), g.as_ptr()),
        None => (b, core::ptr::null_mut(), core::ptr::null()),
    }
}

/// `d` after `ep`'s GELU, if it is one (the residual is [`store`]'s): a match per vector, so
/// each arm inlines [`gelu16`] with its polynomials as constants.
///
/// # Safety
/// AVX-512F.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn gelu(d: __m512, ep: &Epilogue<'_>) -> __m512 {
    // SAFETY: the caller's contract.
    unsafe {
        match ep {
            Epilogue::Gelu => gelu16(d, &EXACT),
            Epilogue::GeluRounded => gelu16(d, &ROUNDED),
            _ => d,
        }
    }
}

/// # Safety
/// As [`WriteOut::bf16`]; the CPU has AVX-512F (only [`WriteOut::new`] hands this out).
unsafe fn bf16_entry(bias: Option<&[f32]>, ep: &Epilogue<'_>, r: usize, c0: usize, acc: &[f32], dst: &mut [f32]) {
    // SAFETY: forwarded.
    unsafe { bf16(bias, ep, r, c0, acc, dst) }
}

#[target_feature(enable = "avx512f")]
unsafe fn bf16(bias: Option<&[f32]>, ep: &Epilogue<'_>, r: usize, c0: usize, acc: &[f32], dst: &mut [f32]) {
    let n = dst.len();
    let acc = &acc[..n];
    // SAFETY: the caller's contract.
    let (bp, xp, gp) = unsafe { pointers(bias, ep, r, c0, n) };
    for i in (0..n).step_by(16) {
        let m = lanes(n - i);
        // SAFETY: lanes `m` from `i` lie within the `n`-long slices above.
        unsafe {
            let a = _mm512_maskz_loadu_ps(m, acc.as_ptr().add(i));
            let b = if bp.is_null() { _mm512_setzero_ps() } else { _mm512_maskz_loadu_ps(m, bp.add(i)) };
            let (x, g) = if xp.is_null() { (xp, gp) } else { (xp.add(i), gp.add(i)) };
            store(gelu(_mm512_add_ps(a, b), ep), m, dst.as_mut_ptr().add(i), x, g);
        }
    }
}

/// # Safety
/// As [`WriteOut::i8`]; the CPU has AVX-512F (only [`WriteOut::new`] hands this out).
#[allow(clippy::too_many_arguments)]
unsafe fn i8_entry(bias: Option<&[f32]>, sw: &[f32], s: f32, ep: &Epilogue<'_>, r: usize, c0: usize, acc: &[i32], dst: &mut [f32]) {
    // SAFETY: forwarded.
    unsafe { i8::<false>(bias, sw, s, ep, r, c0, acc, dst) };
}

/// # Safety
/// As [`WriteOut::i8_max`]; the CPU has AVX-512F (only [`WriteOut::new`] hands this out).
#[allow(clippy::too_many_arguments)]
unsafe fn i8_max_entry(bias: Option<&[f32]>, sw: &[f32], s: f32, ep: &Epilogue<'_>, r: usize, c0: usize, acc: &[i32], dst: &mut [f32]) -> f32 {
    // SAFETY: forwarded.
    unsafe { i8::<true>(bias, sw, s, ep, r, c0, acc, dst) }
}

/// The int8 write-out; with `MAX`, also the largest `|dst|` (else 0).
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f")]
unsafe fn i8<const MAX: bool>(bias: Option<&[f32]>, sw: &[f32], s: f32, ep: &Epilogue<'_>, r: usize, c0: usize, acc: &[i32], dst: &mut [f32]) -> f32 {
    let n = dst.len();
    let (acc, sw) = (&acc[..n], &sw[c0..c0 + n]);
    // SAFETY: the caller's contract.
    let (bp, xp, gp) = unsafe { pointers(bias, ep, r, c0, n) };
    let sv = _mm512_set1_ps(s);
    let mut mx = _mm512_setzero_ps();
    for i in (0..n).step_by(16) {
        let m = lanes(n - i);
        // SAFETY: lanes `m` from `i` lie within the `n`-long slices above.
        unsafe {
            // `vcvtdq2ps` rounds to nearest (the default MXCSR), as `as f32` does.
            let a = _mm512_cvtepi32_ps(_mm512_maskz_loadu_epi32(m, acc.as_ptr().add(i)));
            let w = _mm512_maskz_loadu_ps(m, sw.as_ptr().add(i));
            let b = if bp.is_null() { _mm512_setzero_ps() } else { _mm512_maskz_loadu_ps(m, bp.add(i)) };
            let (x, g) = if xp.is_null() { (xp, gp) } else { (xp.add(i), gp.add(i)) };
            let d = gelu(_mm512_add_ps(_mm512_mul_ps(a, _mm512_mul_ps(sv, w)), b), ep);
            store(d, m, dst.as_mut_ptr().add(i), x, g);
            if MAX {
                // max(|d|, mx): `vmaxps` returns its second operand for a NaN first, so NaNs
                // are skipped as the quantiser's maximum skips them. Masked-off lanes hold
                // 0 · (s · 0) + 0, through the GELU 0 (or NaN, skipped): no effect.
                mx = _mm512_max_ps(_mm512_abs_ps(d), mx);
            }
        }
    }
    if MAX { _mm512_reduce_max_ps(mx) } else { 0.0 }
}
