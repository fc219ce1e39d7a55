//! int8 rows of cached keys and values: symmetric quantisation with one f32 scale per row (one
//! head of one token), applied when a frame's tokens are written to a KV arena and undone per
//! attention tile and per eviction score.
//!
//! Plain loops on purpose: LLVM vectorises them for every target's baseline, so there is no
//! SIMD path to gate, and a row is `head_dim` (64) values — next to the 64 queries that use each
//! widened row in the attention tile, the widening is a small part of the work.

/// Largest stored magnitude: symmetric, so -128 is never used and `-q` is always representable.
const QMAX: f32 = 127.0;

/// Quantises `src` into `dst` (same length) and returns the row's scale: `src[i] ≈ dst[i] ·
/// scale`, `scale = max |src| / 127`, rounding half away from zero. A row of zeros has scale
/// 0; a row holding NaN or ±inf gets a NaN scale, so the fault reaches the outputs as it would
/// with f32 storage instead of being rounded away.
pub fn quantise_row(src: &[f32], dst: &mut [i8]) -> f32 {
    let mut amax = 0.0f32;
    let mut finite = true;
    for &x in src {
        amax = amax.max(x.abs());
        finite &= x.is_finite();
    }
    if !finite {
        dst.fill(0);
        return f32::NAN;
    }
    if amax == 0.0 {
        dst.fill(0);
        return 0.0;
    }
    let inv = QMAX / amax;
    for (q, &x) in dst.iter_mut().zip(src) {
        let r = x * inv;
        // |r| <= 127 (up to one rounding), so the saturating cast only truncates the +-0.5.
        *q = (r + if r >= 0.0 { 0.5 } else { -0.5 }) as i8;
    }
    amax / QMAX
}

/// `dst[i] = src[i] · scale` (same length).
#[inline]
pub fn dequantise_row(src: &[i8], scale: f32, dst: &mut [f32]) {
    for (d, &q) in dst.iter_mut().zip(src) {
        *d = q as f32 * scale;
    }
}

/// Widens one attention chunk of int8 keys and values (rows `first + j · token_stride`, `j <
/// kd.len() / d`) into the f32 rows `kd` and `vd` (`d` apart). The caller has checked the
/// block's bounds and that every row starts on a multiple of `d`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn dequantise_rows(
    kq: &[i8],
    ks: &[f32],
    vq: &[i8],
    vs: &[f32],
    first: usize,
    token_stride: usize,
    d: usize,
    kd: &mut [f32],
    vd: &mut [f32],
) {
    for (j, (kr, vr)) in kd.chunks_exact_mut(d).zip(vd.chunks_exact_mut(d)).enumerate() {
        let o = first + j * token_stride;
        dequantise_row(&kq[o..o + d], ks[o / d], kr);
        dequantise_row(&vq[o..o + d], vs[o / d], vr);
    }
}
