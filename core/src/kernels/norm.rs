//! LayerNorm over the last dimension (torch `nn.LayerNorm`: biased variance, eps inside the root).

use crate::error::{Error, Result};
use crate::weights::Norm;

/// Lanes of the partial sums: independent accumulators let LLVM vectorise the reductions
/// (a single running f32 sum cannot be reordered).
const ACC: usize = 16;

/// Normalises each `norm.dim`-wide row of `x` in place. Does nothing if the parameters are
/// unusable; [`try_layer_norm`] reports them.
pub fn layer_norm(x: &mut [f32], norm: &Norm<'_>) {
    let _ = try_layer_norm(x, norm);
}

/// [`layer_norm`], failing on a zero width, short affine parameters, or a length that is not
/// a whole number of rows.
pub fn try_layer_norm(x: &mut [f32], norm: &Norm<'_>) -> Result<()> {
    check(x.len(), norm)?;
    for row in x.chunks_exact_mut(norm.dim) {
        let (mean, inv) = moments(row, norm.eps);
        apply(row, mean, inv, norm);
    }
    Ok(())
}

/// Normalises each row of `src` into the matching row of `dst`. Does nothing if the parameters
/// are unusable; [`try_layer_norm_into`] reports them.
pub fn layer_norm_into(src: &[f32], dst: &mut [f32], norm: &Norm<'_>) {
    let _ = try_layer_norm_into(src, dst, norm);
}

/// [`layer_norm_into`] with the checks of [`try_layer_norm`]; `dst` must be as long as `src`.
pub fn try_layer_norm_into(src: &[f32], dst: &mut [f32], norm: &Norm<'_>) -> Result<()> {
    check(src.len(), norm)?;
    if dst.len() < src.len() {
        return Err(Error::BufferTooSmall {
            what: "layer_norm output",
            needed: src.len() as u64,
            got: dst.len() as u64,
        });
    }
    for (s, d) in src
        .chunks_exact(norm.dim)
        .zip(dst.chunks_exact_mut(norm.dim))
    {
        d.copy_from_slice(s);
        let (mean, inv) = moments(d, norm.eps);
        apply(d, mean, inv, norm);
    }
    Ok(())
}

/// Values per segment of [`layer_norm_row_segments`] (a low-precision driver's segment).
pub const ROW_SEGMENT: usize = 64;

/// `LayerNorm(row)` handed to `emit(k0, values)` in consecutive segments of up to
/// [`ROW_SEGMENT`] values from `k0 = 0`, never stored as a whole row: for a consumer that
/// converts the values as they come (a bf16 or int8 GEMM operand, `lowp::operand`). The values
/// are those of [`layer_norm_into`] bit for bit (the same moments, the same expression per
/// element). Does nothing if the parameters are unusable for this row (`row.len() != dim`, or
/// what [`try_layer_norm`] refuses); the caller checks them once.
pub fn layer_norm_row_segments(row: &[f32], norm: &Norm<'_>, emit: &mut dyn FnMut(usize, &[f32])) {
    if row.len() != norm.dim || check(row.len(), norm).is_err() {
        return;
    }
    let (mean, inv) = moments(row, norm.eps);
    let mut seg = [0f32; ROW_SEGMENT];
    for (i, src) in row.chunks(ROW_SEGMENT).enumerate() {
        let k0 = i * ROW_SEGMENT;
        let dst = &mut seg[..src.len()];
        let (w, b) = (norm.weight.map(|w| &w[k0..]), norm.bias.map(|b| &b[k0..]));
        // The expressions of `apply`, on a copy of the segment.
        dst.copy_from_slice(src);
        match (w, b) {
            (Some(w), Some(b)) => dst.iter_mut().zip(w).zip(b).for_each(|((v, w), b)| *v = (*v - mean) * inv * w + b),
            (Some(w), None) => dst.iter_mut().zip(w).for_each(|(v, w)| *v = (*v - mean) * inv * w),
            (None, Some(b)) => dst.iter_mut().zip(b).for_each(|(v, b)| *v = (*v - mean) * inv + b),
            (None, None) => dst.iter_mut().for_each(|v| *v = (*v - mean) * inv),
        }
        emit(k0, dst);
    }
}

fn check(len: usize, norm: &Norm<'_>) -> Result<()> {
    let short = |p: Option<&[f32]>| p.is_some_and(|p| p.len() < norm.dim);
    if norm.dim == 0 || !len.is_multiple_of(norm.dim) || short(norm.weight) || short(norm.bias) {
        return Err(Error::BadInput {
            what: "layer_norm: width, affine parameters or length mismatch",
        });
    }
    Ok(())
}

/// Sum of a row in `ACC` interleaved partial sums.
#[inline]
fn sum(row: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0.0f32; ACC];
    let chunks = row.chunks_exact(ACC);
    let tail = chunks.remainder();
    for c in chunks {
        for i in 0..ACC {
            acc[i] += f(c[i]);
        }
    }
    for (a, v) in acc.iter_mut().zip(tail) {
        *a += f(*v);
    }
    acc.iter().sum()
}

/// Mean and 1/sqrt(var + eps), two-pass (no cancellation for rows with a large mean).
#[inline]
fn moments(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = sum(row, |v| v) / n;
    let var = sum(row, |v| (v - mean) * (v - mean)) / n;
    (mean, 1.0 / libm::sqrtf(var + eps))
}

#[inline]
fn apply(row: &mut [f32], mean: f32, inv: f32, norm: &Norm<'_>) {
    let d = row.len();
    match (norm.weight, norm.bias) {
        (Some(w), Some(b)) => {
            for ((v, w), b) in row.iter_mut().zip(&w[..d]).zip(&b[..d]) {
                *v = (*v - mean) * inv * w + b;
            }
        }
        (Some(w), None) => {
            for (v, w) in row.iter_mut().zip(&w[..d]) {
                *v = (*v - mean) * inv * w;
            }
        }
        (None, Some(b)) => {
            for (v, b) in row.iter_mut().zip(&b[..d]) {
                *v = (*v - mean) * inv + b;
            }
        }
        (None, None) => {
            for v in row.iter_mut() {
                *v = (*v - mean) * inv;
            }
        }
    }
}
