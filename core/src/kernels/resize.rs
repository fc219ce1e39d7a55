//! Resampling of HWC maps: bilinear with `align_corners=True` (the DPT head's upsampling) and
//! antialiased bicubic as torch's `interpolate(mode="bicubic", antialias=True)` and PIL's
//! `BICUBIC` resize (a = -0.5, support scaled by the downscale factor, taps clipped to the
//! image and renormalised) for DINOv2's positional embedding.

/// Bilinear resize `h x w x c` → `oh x ow x c`, corners aligned.
pub fn bilinear_align_corners(x: &[f32], h: usize, w: usize, c: usize, out: &mut [f32], oh: usize, ow: usize) {
    let sy = if oh > 1 { (h - 1) as f32 / (oh - 1) as f32 } else { 0.0 };
    let sx = if ow > 1 { (w - 1) as f32 / (ow - 1) as f32 } else { 0.0 };
    for oy in 0..oh {
        let fy = oy as f32 * sy;
        let y0 = (fy as usize).min(h - 1);
        let y1 = (y0 + 1).min(h - 1);
        let ly = fy - y0 as f32;
        for ox in 0..ow {
            let fx = ox as f32 * sx;
            let x0 = (fx as usize).min(w - 1);
            let x1 = (x0 + 1).min(w - 1);
            let lx = fx - x0 as f32;
            let o = &mut out[(oy * ow + ox) * c..(oy * ow + ox + 1) * c];
            let p00 = &x[(y0 * w + x0) * c..];
            let p01 = &x[(y0 * w + x1) * c..];
            let p10 = &x[(y1 * w + x0) * c..];
            let p11 = &x[(y1 * w + x1) * c..];
            for ch in 0..c {
                let top = p00[ch] * (1.0 - lx) + p01[ch] * lx;
                let bot = p10[ch] * (1.0 - lx) + p11[ch] * lx;
                o[ch] = top * (1.0 - ly) + bot * ly;
            }
        }
    }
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

/// Input taps of output sample `i` when resampling `in_size` → `out_size`: returns the first
/// input index and the number of taps, with their normalised weights in `weights`.
pub fn aa_bicubic_taps(in_size: usize, out_size: usize, i: usize, weights: &mut [f64; MAX_TAPS]) -> (usize, usize) {
    let scale = in_size as f64 / out_size as f64;
    let support = if scale >= 1.0 { 2.0 * scale } else { 2.0 };
    let inv = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
    let center = scale * (i as f64 + 0.5);
    let xmin = ((center - support + 0.5) as i64).max(0) as usize;
    let xmax = ((center + support + 0.5) as i64).min(in_size as i64).max(xmin as i64) as usize;
    let n = (xmax - xmin).min(MAX_TAPS);
    let mut total = 0.0;
    for j in 0..n {
        let wv = bicubic((j as f64 + xmin as f64 - center + 0.5) * inv);
        weights[j] = wv;
        total += wv;
    }
    if total != 0.0 {
        for wv in weights[..n].iter_mut() {
            *wv /= total;
        }
    }
    (xmin, n)
}

/// Scratch for [`resize_bicubic_aa`]: the horizontally resampled intermediate.
pub const fn bicubic_aa_scratch_len(h: usize, ow: usize, c: usize) -> usize {
    h * ow * c
}

/// Antialiased bicubic resize `h x w x c` → `oh x ow x c` (width pass, then height pass).
pub fn resize_bicubic_aa(x: &[f32], h: usize, w: usize, c: usize, out: &mut [f32], oh: usize, ow: usize, tmp: &mut [f32]) {
    let mut wts = [0.0f64; MAX_TAPS];
    for ox in 0..ow {
        let (x0, n) = aa_bicubic_taps(w, ow, ox, &mut wts);
        for y in 0..h {
            for ch in 0..c {
                let mut acc = 0.0f64;
                for j in 0..n {
                    acc += wts[j] * x[(y * w + x0 + j) * c + ch] as f64;
                }
                tmp[(y * ow + ox) * c + ch] = acc as f32;
            }
        }
    }
    for oy in 0..oh {
        let (y0, n) = aa_bicubic_taps(h, oh, oy, &mut wts);
        for ox in 0..ow {
            for ch in 0..c {
                let mut acc = 0.0f64;
                for j in 0..n {
                    acc += wts[j] * tmp[((y0 + j) * ow + ox) * c + ch] as f64;
                }
                out[(oy * ow + ox) * c + ch] = acc as f32;
            }
        }
    }
}
