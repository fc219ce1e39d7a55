//! Resampling of HWC maps: bilinear with `align_corners=True` (the DPT head's upsampling) and
//! antialiased bicubic as torch's `interpolate(mode="bicubic", antialias=True)` and PIL's
//! `BICUBIC` resize (a = -0.5, support scaled by the downscale factor, taps clipped to the
//! image and renormalised) for DINOv2's positional embedding.
//!
//! The two bicubic tap functions differ only in rounding: [`aa_bicubic_taps`] computes in f64
//! as PIL does (the CLI's image preprocessing relies on it), [`aa_bicubic_taps_f32`] follows
//! torch's f32 arithmetic step by step and drives [`resize_bicubic_aa`].

use crate::error::{Error, Result};

/// Source index and weight of output `i` along one axis, as torch computes them in f32 for
/// `align_corners=True`: `src = i * (in-1)/(out-1)`, `i0 = min(floor(src), in-1)`, the weight
/// of `i0 + 1` clamped to [0, 1], and an exact copy when the sizes are equal.
#[inline]
fn linear_tap(in_size: usize, out_size: usize, ratio: f32, i: usize) -> (usize, usize, f32) {
    if in_size == out_size {
        return (i, i, 0.0);
    }
    let src = ratio * i as f32;
    let i0 = (src as usize).min(in_size - 1); // src >= 0: truncation is floor
    let l1 = (src - i0 as f32).clamp(0.0, 1.0);
    (i0, if i0 < in_size - 1 { i0 + 1 } else { i0 }, l1)
}

/// Bilinear resize `h x w x c` → `oh x ow x c`, corners aligned (torch
/// `interpolate(mode="bilinear", align_corners=True)`). Does nothing if the shapes are unusable;
/// [`try_bilinear_align_corners`] reports them.
pub fn bilinear_align_corners(
    x: &[f32],
    h: usize,
    w: usize,
    c: usize,
    out: &mut [f32],
    oh: usize,
    ow: usize,
) {
    let _ = try_bilinear_align_corners(x, h, w, c, out, oh, ow);
}

/// [`bilinear_align_corners`], failing on empty sizes or short buffers.
pub fn try_bilinear_align_corners(
    x: &[f32],
    h: usize,
    w: usize,
    c: usize,
    out: &mut [f32],
    oh: usize,
    ow: usize,
) -> Result<()> {
    check(x, h, w, c, out, oh, ow)?;
    let (ry, rx) = align_corner_ratios(h, w, oh, ow);
    bilinear_rows(x, h, w, c, out, 0..oh, oh, ow, ry, rx);
    Ok(())
}

/// [`try_bilinear_align_corners`] with the output rows split over the executor (the same
/// arithmetic per element, so the same result).
#[allow(clippy::too_many_arguments)]
pub fn try_bilinear_align_corners_par(
    par: &dyn crate::parallel::Parallel,
    x: &[f32],
    h: usize,
    w: usize,
    c: usize,
    out: &mut [f32],
    oh: usize,
    ow: usize,
) -> Result<()> {
    check(x, h, w, c, out, oh, ow)?;
    let (ry, rx) = align_corner_ratios(h, w, oh, ow);
    crate::parallel::for_row_chunks(par, &mut out[..oh * ow * c], ow * c, &|rows, chunk| {
        bilinear_rows(x, h, w, c, chunk, rows, oh, ow, ry, rx)
    });
    Ok(())
}

/// The ratios torch uses: (in - 1) / (out - 1) in f32, 0 for a single output.
fn align_corner_ratios(h: usize, w: usize, oh: usize, ow: usize) -> (f32, f32) {
    let ratio = |i: usize, o: usize| if o > 1 { (i - 1) as f32 / (o - 1) as f32 } else { 0.0 };
    (ratio(h, oh), ratio(w, ow))
}

/// Output rows `rows` of the bilinear resize into `out` (which starts at the first of them).
#[allow(clippy::too_many_arguments)]
fn bilinear_rows(x: &[f32], h: usize, w: usize, c: usize, out: &mut [f32], rows: core::ops::Range<usize>, oh: usize, ow: usize, ry: f32, rx: f32) {
    let first = rows.start;
    for oy in rows {
        let (y0, y1, ly1) = linear_tap(h, oh, ry, oy);
        let ly0 = 1.0 - ly1;
        let orow = &mut out[(oy - first) * ow * c..(oy - first + 1) * ow * c];
        for ox in 0..ow {
            let (x0, x1, lx1) = linear_tap(w, ow, rx, ox);
            let lx0 = 1.0 - lx1;
            let o = &mut orow[ox * c..(ox + 1) * c];
            let p00 = &x[(y0 * w + x0) * c..][..c];
            let p01 = &x[(y0 * w + x1) * c..][..c];
            let p10 = &x[(y1 * w + x0) * c..][..c];
            let p11 = &x[(y1 * w + x1) * c..][..c];
            // torch's order: each row blended along x, then the two rows along y.
            for ((((o, a), b), cc), d) in o.iter_mut().zip(p00).zip(p01).zip(p10).zip(p11) {
                *o = (a * lx0 + b * lx1) * ly0 + (cc * lx0 + d * lx1) * ly1;
            }
        }
    }
}

fn check(x: &[f32], h: usize, w: usize, c: usize, out: &[f32], oh: usize, ow: usize) -> Result<()> {
    if h == 0 || w == 0 || oh == 0 || ow == 0 {
        return Err(Error::BadInput {
            what: "resize: empty input or output",
        });
    }
    let need = |a: usize, b: usize| a.checked_mul(b).and_then(|v| v.checked_mul(c));
    if need(h, w).is_none_or(|n| x.len() < n) {
        return Err(Error::BadInput {
            what: "resize: input shorter than h*w*c",
        });
    }
    if need(oh, ow).is_none_or(|n| out.len() < n) {
        return Err(Error::BufferTooSmall {
            what: "resize output",
            needed: (oh * ow * c) as u64,
            got: out.len() as u64,
        });
    }
    Ok(())
}

/// Most taps one output sample of [`aa_bicubic_taps`] can have (a 1/16 downscale).
pub const MAX_TAPS: usize = 72;

fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Input taps of output sample `i` when resampling `in_size` → `out_size`, computed in f64 as
/// PIL's `precompute_coeffs` does: returns the first input index and the number of taps, with
/// their normalised weights in `weights`.
pub fn aa_bicubic_taps(
    in_size: usize,
    out_size: usize,
    i: usize,
    weights: &mut [f64; MAX_TAPS],
) -> (usize, usize) {
    let scale = in_size as f64 / out_size as f64;
    let support = if scale >= 1.0 { 2.0 * scale } else { 2.0 };
    let inv = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
    let center = scale * (i as f64 + 0.5);
    let xmin = ((center - support + 0.5) as i64).max(0) as usize;
    let xmax = ((center + support + 0.5) as i64)
        .min(in_size as i64)
        .max(xmin as i64) as usize;
    let n = (xmax - xmin).min(MAX_TAPS);
    let mut total = 0.0;
    for (j, w) in weights[..n].iter_mut().enumerate() {
        *w = bicubic((j as f64 + xmin as f64 - center + 0.5) * inv);
        total += *w;
    }
    if total != 0.0 {
        for wv in weights[..n].iter_mut() {
            *wv /= total;
        }
    }
    (xmin, n)
}

/// torch's `aa_filter` for bicubic (Keys, a = -0.5), in f32 and in torch's operation order.
fn bicubic_f32(x: f32) -> f32 {
    const A: f32 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A
    } else {
        0.0
    }
}

/// [`aa_bicubic_taps`] with torch's rounding (`_compute_indices_min_size_weights_aa` for an f32
/// tensor): scale, support, centre and weights are f32, the `+ 0.5` offsets are added in f64
/// (C++ promotes them), and the tap bounds truncate toward zero.
pub fn aa_bicubic_taps_f32(
    in_size: usize,
    out_size: usize,
    i: usize,
    weights: &mut [f32; MAX_TAPS],
) -> (usize, usize) {
    if in_size == 0 || out_size == 0 {
        return (0, 0);
    }
    let scale = in_size as f32 / out_size as f32;
    let support = if scale >= 1.0 {
        (2.0 * scale as f64) as f32
    } else {
        2.0
    };
    let invscale = if scale >= 1.0 {
        (1.0 / scale as f64) as f32
    } else {
        1.0
    };
    let center = (scale as f64 * (i as f64 + 0.5)) as f32;
    let xmin = (((center - support) as f64 + 0.5) as i64).max(0);
    let xmax = (((center + support) as f64 + 0.5) as i64).min(in_size as i64);
    let n = (xmax - xmin).clamp(0, MAX_TAPS as i64) as usize;
    let xmin = xmin as usize;
    let mut total = 0.0f32;
    for (j, wv) in weights[..n].iter_mut().enumerate() {
        let d = (((j + xmin) as f32 - center) as f64 + 0.5) * invscale as f64;
        *wv = bicubic_f32(d as f32);
        total += *wv;
    }
    if total != 0.0 {
        for wv in weights[..n].iter_mut() {
            *wv /= total;
        }
    }
    (xmin.min(in_size), n)
}

/// Scratch for [`resize_bicubic_aa`]: the horizontally resampled intermediate.
pub const fn bicubic_aa_scratch_len(h: usize, ow: usize, c: usize) -> usize {
    h * ow * c
}

/// Antialiased bicubic resize `h x w x c` → `oh x ow x c` as torch's
/// `interpolate(mode="bicubic", antialias=True, align_corners=False)` on an f32 tensor: width
/// pass then height pass, each skipped when that size is unchanged, f32 weights and sums.
/// Does nothing if the shapes are unusable; [`try_resize_bicubic_aa`] reports them.
#[allow(clippy::too_many_arguments)] // the tensor, its sizes, the output and its sizes, scratch
pub fn resize_bicubic_aa(
    x: &[f32],
    h: usize,
    w: usize,
    c: usize,
    out: &mut [f32],
    oh: usize,
    ow: usize,
    tmp: &mut [f32],
) {
    let _ = try_resize_bicubic_aa(x, h, w, c, out, oh, ow, tmp);
}

/// [`resize_bicubic_aa`], failing on empty sizes or short buffers.
#[allow(clippy::too_many_arguments)] // as resize_bicubic_aa
pub fn try_resize_bicubic_aa(
    x: &[f32],
    h: usize,
    w: usize,
    c: usize,
    out: &mut [f32],
    oh: usize,
    ow: usize,
    tmp: &mut [f32],
) -> Result<()> {
    check(x, h, w, c, out, oh, ow)?;
    let mut wts = [0.0f32; MAX_TAPS];
    let src: &[f32] = if w == ow {
        &x[..h * w * c]
    } else {
        if tmp.len() < h * ow * c {
            return Err(Error::BufferTooSmall {
                what: "bicubic scratch",
                needed: (h * ow * c) as u64,
                got: tmp.len() as u64,
            });
        }
        for ox in 0..ow {
            let (x0, n) = aa_bicubic_taps_f32(w, ow, ox, &mut wts);
            for y in 0..h {
                let dst = &mut tmp[(y * ow + ox) * c..(y * ow + ox + 1) * c];
                accumulate(dst, &x[(y * w + x0) * c..], c, &wts[..n]);
            }
        }
        &tmp[..h * ow * c]
    };
    if h == oh {
        out[..h * ow * c].copy_from_slice(src);
        return Ok(());
    }
    for oy in 0..oh {
        let (y0, n) = aa_bicubic_taps_f32(h, oh, oy, &mut wts);
        for ox in 0..ow {
            let dst = &mut out[(oy * ow + ox) * c..(oy * ow + ox + 1) * c];
            accumulate(dst, &src[(y0 * ow + ox) * c..], ow * c, &wts[..n]);
        }
    }
    Ok(())
}

/// `dst = sum_j w[j] * src[j*stride ..][..dst.len()]`, summed in tap order like torch.
#[inline]
fn accumulate(dst: &mut [f32], src: &[f32], stride: usize, w: &[f32]) {
    match w.split_first() {
        None => dst.fill(0.0),
        Some((w0, rest)) => {
            for (d, s) in dst.iter_mut().zip(src) {
                *d = s * w0;
            }
            for (j, wj) in rest.iter().enumerate() {
                for (d, s) in dst.iter_mut().zip(&src[(j + 1) * stride..]) {
                    *d += s * wj;
                }
            }
        }
    }
}
