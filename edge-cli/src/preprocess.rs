//! Frames from image files, as upstream's `load_and_preprocess_images`: decode, composite an
//! alpha channel on white, resize with PIL's 8-bit bicubic, then centre-crop (`crop`) or pad
//! with white to a square (`pad`), and finally pad to the stream's frame size when frames
//! differ (upstream pads the whole batch to the largest frame).
//!
//! The resize reproduces Pillow's `ImagingResample` for 8-bit images bit for bit: separable
//! (horizontal pass, then vertical), bicubic `a = -0.5` with its support widened by the
//! downscale factor, taps clipped to the image and renormalised, coefficients in fixed point
//! with 22 fractional bits rounded half away from zero, accumulators starting at one half, and
//! an 8-bit intermediate between the passes. JPEGs are decoded by libjpeg-turbo's decoder with
//! Pillow's settings, so on the reference photos the result is identical to upstream's.

use crate::error::{Error, Result};
use ivggt_core::kernels::resize::{aa_bicubic_taps, MAX_TAPS};
use std::path::Path;

/// How frames are fitted to the target width.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Width = target, height keeps the aspect (multiple of 14), centre-cropped to the target.
    Crop,
    /// Longest side = target, the other keeps the aspect (multiple of 14), white-padded to a square.
    Pad,
}

/// Where one source image lands in its frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Geometry {
    /// Source size.
    pub src_w: usize,
    pub src_h: usize,
    /// Size the source is resized to.
    pub resize_w: usize,
    pub resize_h: usize,
    /// Rows of the resized image skipped by the centre crop.
    pub crop_top: usize,
    /// Rows of the resized image kept.
    pub kept_h: usize,
    /// Size of the frame after crop or pad (before any padding across frames).
    pub frame_h: usize,
    pub frame_w: usize,
    /// Offset of the kept rows inside the frame (pad mode).
    pub pad_top: usize,
    pub pad_left: usize,
}

/// Python's `round()`: to the nearest integer, ties to even.
pub fn round_half_even(x: f64) -> f64 {
    x.round_ties_even()
}

/// The patch size every frame dimension is a multiple of.
pub const PATCH: usize = 14;

/// Upstream's sizes for a `src_w x src_h` image and target size `target`.
pub fn geometry(
    src_w: usize,
    src_h: usize,
    target: usize,
    mode: Mode,
) -> std::result::Result<Geometry, String> {
    if src_w == 0 || src_h == 0 {
        return Err(format!("image is empty ({src_w}x{src_h})"));
    }
    let (w, h) = (src_w as f64, src_h as f64);
    let t = target as f64;
    let p = PATCH as f64;
    let (resize_w, resize_h) = match mode {
        Mode::Pad if src_w < src_h => {
            let nw = round_half_even(w * (t / h) / p) * p;
            (nw as usize, target)
        }
        _ => {
            let nh = round_half_even(h * (t / w) / p) * p;
            (target, nh as usize)
        }
    };
    if resize_w == 0 || resize_h == 0 {
        return Err(format!(
            "a {src_w}x{src_h} image resizes to {resize_w}x{resize_h} at target size {target}: too elongated"
        ));
    }
    let (crop_top, kept_h) = if mode == Mode::Crop && resize_h > target {
        ((resize_h - target) / 2, target)
    } else {
        (0, resize_h)
    };
    let (frame_h, frame_w, pad_top, pad_left) = match mode {
        Mode::Crop => (kept_h, resize_w, 0, 0),
        Mode::Pad => (
            target.max(kept_h),
            target.max(resize_w),
            (target.saturating_sub(kept_h)) / 2,
            (target.saturating_sub(resize_w)) / 2,
        ),
    };
    Ok(Geometry {
        src_w,
        src_h,
        resize_w,
        resize_h,
        crop_top,
        kept_h,
        frame_h,
        frame_w,
        pad_top,
        pad_left,
    })
}

/// Fixed-point resampling coefficients of one axis, as Pillow's `precompute_coeffs` followed by
/// `normalize_coeffs_8bpc`.
struct Coeffs {
    /// (first input index, tap count) per output sample.
    bounds: Vec<(usize, usize)>,
    /// `ksize` coefficients per output sample.
    k: Vec<i32>,
    ksize: usize,
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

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

/// Normalised taps for downscales beyond what the core's fixed tap array holds (> 16x).
fn wide_taps(in_size: usize, out_size: usize, i: usize, weights: &mut Vec<f64>) -> usize {
    let scale = in_size as f64 / out_size as f64;
    let support = if scale >= 1.0 { 2.0 * scale } else { 2.0 };
    let inv = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
    let center = scale * (i as f64 + 0.5);
    let xmin = ((center - support + 0.5) as i64).max(0) as usize;
    let xmax = ((center + support + 0.5) as i64)
        .min(in_size as i64)
        .max(xmin as i64) as usize;
    weights.clear();
    let mut total = 0.0;
    for j in 0..xmax - xmin {
        let wv = bicubic((j as f64 + xmin as f64 - center + 0.5) * inv);
        weights.push(wv);
        total += wv;
    }
    if total != 0.0 {
        for wv in weights.iter_mut() {
            *wv /= total;
        }
    }
    xmin
}

impl Coeffs {
    fn new(in_size: usize, out_size: usize) -> Coeffs {
        let scale = in_size as f64 / out_size as f64;
        let support = 2.0 * scale.max(1.0);
        let ksize = support.ceil() as usize * 2 + 1;
        let mut bounds = Vec::with_capacity(out_size);
        let mut k = vec![0i32; out_size * ksize];
        let mut fixed = [0.0f64; MAX_TAPS];
        let mut wide = Vec::new();
        for i in 0..out_size {
            let (x0, w): (usize, &[f64]) = if ksize <= MAX_TAPS {
                let (x0, n) = aa_bicubic_taps(in_size, out_size, i, &mut fixed);
                (x0, &fixed[..n])
            } else {
                let x0 = wide_taps(in_size, out_size, i, &mut wide);
                (x0, &wide[..])
            };
            let n = w.len().min(ksize);
            for (dst, &wv) in k[i * ksize..i * ksize + n].iter_mut().zip(w) {
                let s = wv * (1u32 << PRECISION_BITS) as f64;
                // C's `(int)(±0.5 + x)`: round half away from zero, truncating.
                *dst = if wv < 0.0 {
                    (s - 0.5) as i32
                } else {
                    (s + 0.5) as i32
                };
            }
            bounds.push((x0, n));
        }
        Coeffs { bounds, k, ksize }
    }
}

#[inline]
fn clip8(acc: i64) -> u8 {
    if acc <= 0 {
        0
    } else if acc >= (256i64 << PRECISION_BITS) {
        255
    } else {
        (acc >> PRECISION_BITS) as u8
    }
}

/// Resizes an 8-bit RGB image (`w x h`, HWC) to `ow x oh` exactly as Pillow's
/// `Image.resize((ow, oh), Image.BICUBIC)`.
pub fn resize_rgb8(src: &[u8], w: usize, h: usize, ow: usize, oh: usize) -> Vec<u8> {
    assert_eq!(src.len(), w * h * 3);
    if w == ow && h == oh {
        return src.to_vec();
    }
    const HALF: i64 = 1 << (PRECISION_BITS - 1);
    // Horizontal pass, over only the rows the vertical pass reads.
    let vert = (h != oh).then(|| Coeffs::new(h, oh));
    let (row0, row1) = match &vert {
        Some(c) => {
            let first = c.bounds[0].0;
            let (lx, ln) = c.bounds[oh - 1];
            (first, lx + ln)
        }
        None => (0, h),
    };
    let tmp_h = row1 - row0;
    let tmp: Vec<u8>;
    let (mid, mid_w): (&[u8], usize) = if w != ow {
        let c = Coeffs::new(w, ow);
        let mut t = vec![0u8; tmp_h * ow * 3];
        for y in 0..tmp_h {
            let srow = &src[(row0 + y) * w * 3..(row0 + y + 1) * w * 3];
            let drow = &mut t[y * ow * 3..(y + 1) * ow * 3];
            for ox in 0..ow {
                let (x0, n) = c.bounds[ox];
                let k = &c.k[ox * c.ksize..ox * c.ksize + n];
                let (mut r, mut g, mut b) = (HALF, HALF, HALF);
                for (j, &kj) in k.iter().enumerate() {
                    let p = &srow[(x0 + j) * 3..(x0 + j) * 3 + 3];
                    r += p[0] as i64 * kj as i64;
                    g += p[1] as i64 * kj as i64;
                    b += p[2] as i64 * kj as i64;
                }
                drow[ox * 3] = clip8(r);
                drow[ox * 3 + 1] = clip8(g);
                drow[ox * 3 + 2] = clip8(b);
            }
        }
        tmp = t;
        (&tmp[..], ow)
    } else {
        (&src[row0 * w * 3..row1 * w * 3], w)
    };
    let Some(c) = vert else {
        return mid.to_vec();
    };
    let mut out = vec![0u8; oh * ow * 3];
    for oy in 0..oh {
        let (y0, n) = c.bounds[oy];
        let y0 = y0 - row0;
        let k = &c.k[oy * c.ksize..oy * c.ksize + n];
        let drow = &mut out[oy * ow * 3..(oy + 1) * ow * 3];
        for (xc, d) in drow.iter_mut().enumerate() {
            let mut acc = HALF;
            for (j, &kj) in k.iter().enumerate() {
                acc += mid[(y0 + j) * mid_w * 3 + xc] as i64 * kj as i64;
            }
            *d = clip8(acc);
        }
    }
    out
}

/// Pillow's `Image.alpha_composite(white, img)` for one channel value `c` of alpha `a`.
#[inline]
fn over_white(c: u8, a: u8) -> u8 {
    if a == 0 {
        return 255;
    }
    const PB: u32 = 7;
    let (c, a) = (c as u32, a as u32);
    let coef1 = a * 255 * 255 * (1 << PB) / (255 * 255);
    let coef2 = 255 * (1 << PB) - coef1;
    let t = c * coef1 + 255 * coef2 + (0x80 << PB);
    (((t >> 8) + t) >> 8 >> PB) as u8
}

/// The file extensions taken as frames (compared case-insensitively).
pub fn is_frame_file(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .map(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
        .unwrap_or(false)
}

/// The pixel size of an image from its header, without decoding it.
pub fn image_size(path: &Path) -> Result<(usize, usize)> {
    let r = image::ImageReader::open(path)
        .map_err(|e| Error::bad_frame(path, format!("cannot open: {e}")))?
        .with_guessed_format()
        .map_err(|e| Error::bad_frame(path, format!("cannot read: {e}")))?;
    let (w, h) = r
        .into_dimensions()
        .map_err(|e| Error::bad_frame(path, format!("not a readable image: {e}")))?;
    Ok((w as usize, h as usize))
}

/// Decodes an image file to 8-bit RGB (HWC), as Pillow's `open` + RGBA-over-white + `convert("RGB")`.
///
/// JPEG goes through libjpeg-turbo's decoder (islow IDCT, fancy upsampling: Pillow's defaults);
/// PNG and JPEG colour spaces libjpeg cannot turn into RGB (CMYK) through the `image` crate.
pub fn decode_rgb8(path: &Path) -> Result<(Vec<u8>, usize, usize)> {
    let bytes =
        std::fs::read(path).map_err(|e| Error::bad_frame(path, format!("cannot read: {e}")))?;
    decode_rgb8_bytes(path, &bytes)
}

/// [`decode_rgb8`] of an image already in memory (a frame of a JPEG/PNG stream); `path` names
/// it in errors.
pub fn decode_rgb8_bytes(path: &Path, bytes: &[u8]) -> Result<(Vec<u8>, usize, usize)> {
    if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        if let Some(r) = decode_jpeg(path, bytes)? {
            return Ok(r);
        }
    }
    decode_other(path, bytes)
}

/// libjpeg-turbo decoding; `None` for colour spaces it cannot convert to RGB.
fn decode_jpeg(path: &Path, bytes: &[u8]) -> Result<Option<(Vec<u8>, usize, usize)>> {
    // Pillow refuses truncated files ("image file is truncated"); libjpeg would pad them with
    // grey and warn. A complete file has its end-of-image marker at the end (only trailing
    // padding may follow); FF D9 cannot occur inside entropy-coded data.
    let tail = &bytes[bytes.len().saturating_sub(4096)..];
    if !tail.windows(2).any(|w| w == [0xFF, 0xD9]) {
        return Err(Error::bad_frame(
            path,
            "does not decode: truncated JPEG (no end-of-image marker)",
        ));
    }
    let res = std::panic::catch_unwind(|| -> std::io::Result<Option<(Vec<u8>, usize, usize)>> {
        let d = mozjpeg::Decompress::new_mem(bytes)?;
        use mozjpeg::ColorSpace as C;
        if !matches!(
            d.color_space(),
            C::JCS_YCbCr | C::JCS_RGB | C::JCS_GRAYSCALE
        ) {
            return Ok(None);
        }
        let mut s = d.rgb()?;
        let (w, h) = (s.width(), s.height());
        let px: Vec<u8> = s.read_scanlines::<u8>()?;
        s.finish()?;
        Ok(Some((px, w, h)))
    });
    match res {
        Ok(Ok(Some((px, w, h)))) if px.len() == w * h * 3 && w > 0 && h > 0 => Ok(Some((px, w, h))),
        Ok(Ok(Some(_))) => Err(Error::bad_frame(path, "does not decode: JPEG ended early")),
        Ok(Ok(None)) => Ok(None),
        Ok(Err(e)) => Err(Error::bad_frame(path, format!("does not decode: {e}"))),
        Err(p) => {
            let msg = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "libjpeg error".into());
            Err(Error::bad_frame(path, format!("does not decode: {msg}")))
        }
    }
}

fn decode_other(path: &Path, bytes: &[u8]) -> Result<(Vec<u8>, usize, usize)> {
    use image::DynamicImage as D;
    let r = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| Error::bad_frame(path, format!("cannot read: {e}")))?;
    let img = r
        .decode()
        .map_err(|e| Error::bad_frame(path, format!("does not decode: {e}")))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    // Pillow composites only true RGBA images (PNG colour type 6). A palette or RGB PNG with a
    // tRNS chunk opens as "P"/"RGB" there and `convert("RGB")` drops the transparency; the png
    // decoder here expands tRNS to an alpha channel, which is dropped the same way.
    let png_rgba = bytes.len() > 25 && bytes.starts_with(b"\x89PNG") && bytes[25] == 6;
    let img = match img {
        D::ImageRgba8(b) if !png_rgba && bytes.starts_with(b"\x89PNG") => {
            D::ImageRgb8(D::ImageRgba8(b).to_rgb8())
        }
        D::ImageRgba16(b) if !png_rgba && bytes.starts_with(b"\x89PNG") => {
            D::ImageRgb16(D::ImageRgba16(b).to_rgb16())
        }
        other => other,
    };
    let rgb = match img {
        D::ImageRgb8(b) => b.into_raw(),
        D::ImageRgba8(b) => b
            .pixels()
            .flat_map(|p| {
                [
                    over_white(p[0], p[3]),
                    over_white(p[1], p[3]),
                    over_white(p[2], p[3]),
                ]
            })
            .collect(),
        // Pillow keeps the high byte of 16-bit samples.
        D::ImageRgb16(b) => b.into_raw().iter().map(|&v| (v >> 8) as u8).collect(),
        D::ImageRgba16(b) => b
            .pixels()
            .flat_map(|p| {
                let a = (p[3] >> 8) as u8;
                [
                    over_white((p[0] >> 8) as u8, a),
                    over_white((p[1] >> 8) as u8, a),
                    over_white((p[2] >> 8) as u8, a),
                ]
            })
            .collect(),
        D::ImageLuma16(b) => b
            .into_raw()
            .iter()
            .flat_map(|&v| [(v >> 8) as u8; 3])
            .collect(),
        D::ImageLumaA16(b) => b.pixels().flat_map(|p| [(p[0] >> 8) as u8; 3]).collect(),
        // Gray (with or without alpha: Pillow's LA -> RGB drops alpha), and anything else.
        other => other.to_rgb8().into_raw(),
    };
    if w == 0 || h == 0 {
        return Err(Error::bad_frame(path, "image is empty"));
    }
    Ok((rgb, w, h))
}

/// Decodes `path` and places it, preprocessed, into a `canvas_h x canvas_w` RGB canvas (HWC),
/// white around it, centred as upstream pads frames of different sizes to the largest.
pub fn load_frame(
    path: &Path,
    target: usize,
    mode: Mode,
    canvas_h: usize,
    canvas_w: usize,
    canvas: &mut [u8],
) -> Result<Geometry> {
    let (rgb, w, h) = decode_rgb8(path)?;
    fit_rgb8(path, &rgb, w, h, target, mode, canvas_h, canvas_w, canvas)
}

/// The preprocessing after decoding, for every source: resizes a decoded `w x h` RGB image
/// (HWC) as upstream and places it into the `canvas_h x canvas_w` canvas (white around it).
/// `path` names the frame in errors.
#[allow(clippy::too_many_arguments)]
pub fn fit_rgb8(
    path: &Path,
    rgb: &[u8],
    w: usize,
    h: usize,
    target: usize,
    mode: Mode,
    canvas_h: usize,
    canvas_w: usize,
    canvas: &mut [u8],
) -> Result<Geometry> {
    let g = geometry(w, h, target, mode).map_err(|m| Error::bad_frame(path, m))?;
    if g.frame_h > canvas_h || g.frame_w > canvas_w {
        return Err(Error::bad_frame(
            path,
            format!(
                "preprocesses to {}x{}, larger than the stream's {}x{} frames (fixed when the stream started)",
                g.frame_h, g.frame_w, canvas_h, canvas_w
            ),
        ));
    }
    let resized = resize_rgb8(rgb, w, h, g.resize_w, g.resize_h);
    place(&resized, &g, canvas_h, canvas_w, canvas);
    Ok(g)
}

/// Copies the kept rows of a resized image into the canvas, white elsewhere.
pub fn place(resized: &[u8], g: &Geometry, canvas_h: usize, canvas_w: usize, canvas: &mut [u8]) {
    canvas[..canvas_h * canvas_w * 3].fill(255);
    let top = g.pad_top + (canvas_h - g.frame_h) / 2;
    let left = g.pad_left + (canvas_w - g.frame_w) / 2;
    for y in 0..g.kept_h {
        let s = &resized[(g.crop_top + y) * g.resize_w * 3..(g.crop_top + y + 1) * g.resize_w * 3];
        let o = ((top + y) * canvas_w + left) * 3;
        canvas[o..o + g.resize_w * 3].copy_from_slice(s);
    }
}

/// 8-bit HWC RGB → f32 CHW in [0, 1] (torchvision's `to_tensor`).
pub fn to_chw(rgb: &[u8], h: usize, w: usize, out: &mut [f32]) {
    let n = h * w;
    for i in 0..n {
        for c in 0..3 {
            out[c * n + i] = rgb[i * 3 + c] as f32 / 255.0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn python_round() {
        assert_eq!(round_half_even(0.5), 0.0);
        assert_eq!(round_half_even(1.5), 2.0);
        assert_eq!(round_half_even(2.5), 2.0);
        assert_eq!(round_half_even(2.4), 2.0);
        assert_eq!(round_half_even(2.6), 3.0);
        assert_eq!(round_half_even(27.999), 28.0);
    }

    #[test]
    fn geometry_as_upstream() {
        // 512x384 at 518: height 384*518/512/14 = 27.75 -> 28*14 = 392.
        let g = geometry(512, 384, 518, Mode::Crop).unwrap();
        assert_eq!(
            (g.resize_w, g.resize_h, g.frame_h, g.frame_w),
            (518, 392, 392, 518)
        );
        let g = geometry(512, 384, 518, Mode::Pad).unwrap();
        assert_eq!(
            (g.frame_h, g.frame_w, g.pad_top, g.pad_left),
            (518, 518, 63, 0)
        );
        // Portrait, crop: 384x512 -> 518 x 690.67 -> round(49.33)*14 = 686, crop to 518 from 84.
        let g = geometry(384, 512, 518, Mode::Crop).unwrap();
        assert_eq!((g.resize_h, g.crop_top, g.kept_h), (686, 84, 518));
        // Portrait, pad: width = round(384*518/512/14)*14 = 392.
        let g = geometry(384, 512, 518, Mode::Pad).unwrap();
        assert_eq!((g.resize_w, g.resize_h, g.pad_left), (392, 518, 63));
        assert!(geometry(10000, 5, 518, Mode::Crop).is_err());
    }

    #[test]
    fn identity_and_constant() {
        let src: Vec<u8> = (0..5 * 4 * 3).map(|i| (i * 7 % 256) as u8).collect();
        assert_eq!(resize_rgb8(&src, 5, 4, 5, 4), src);
        let flat = vec![77u8; 13 * 9 * 3];
        for (ow, oh) in [(5, 3), (26, 20), (13, 4), (2, 9), (1, 1)] {
            assert!(
                resize_rgb8(&flat, 13, 9, ow, oh).iter().all(|&v| v == 77),
                "{ow}x{oh}"
            );
        }
        // Extreme downscale beyond the core's tap array.
        let wide = vec![200u8; 2000 * 2 * 3];
        assert!(resize_rgb8(&wide, 2000, 2, 50, 1).iter().all(|&v| v == 200));
    }

    /// Pillow 13.0 `Image.resize(size, BICUBIC)` of a 37x23 pseudo-random RGB image, as FNV-1a
    /// hashes of the output bytes (generated once with Pillow; downscales, upscales, mixed, 1x1).
    #[test]
    fn resize_matches_pillow() {
        let (w, h) = (37usize, 23usize);
        let src: Vec<u8> = (0..w * h * 3).map(|i| ((i * 73 + (i / 7) * 29 + (i * i) % 251) % 256) as u8).collect();
        let fnv = |b: &[u8]| b.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &x| (h ^ x as u64).wrapping_mul(0x0100_0000_01b3));
        let small = resize_rgb8(&src, w, h, 5, 4);
        let want = "7c8c938f858c757d867e837b787b8288748a8377847d7c747084857b7d8c8888767073737b8589767d8485748a7b78798b83807b7d8a817982848467";
        let got: String = small.iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(got, want);
        for ((ow, oh), hash) in [
            ((5, 4), 0xbe793f1c9033c4e1u64),
            ((11, 23), 0xdc830dc47ff11122),
            ((37, 7), 0x34f20b9b01ab44f5),
            ((80, 50), 0xfe175bb23601473c),
            ((3, 41), 0xeb489091a79d8354),
            ((1, 1), 0xaddf3a1975b1159d),
            ((18, 12), 0x201a93c9ee351009),
            ((36, 22), 0x3331985e7b22f269),
            ((2, 100), 0x2e6bb8af258b62bb),
        ] {
            assert_eq!(fnv(&resize_rgb8(&src, w, h, ow, oh)), hash, "{ow}x{oh}");
        }
    }

    /// Pillow 13.0 `alpha_composite(white, img).convert("RGB")` over every (value, alpha) pair,
    /// as an FNV-1a hash (generated once with Pillow).
    #[test]
    fn alpha_composite_matches_pillow() {
        let mut out = Vec::with_capacity(256 * 256 * 3);
        for a in 0..=255u8 {
            for c in 0..=255u8 {
                for v in [c, c.wrapping_mul(7), 255 - c] {
                    out.push(over_white(v, a));
                }
            }
        }
        let h = out.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &x| (h ^ x as u64).wrapping_mul(0x0100_0000_01b3));
        assert_eq!(h, 0xfb5fee27faba129f);
    }

    #[test]
    fn png_alpha_as_pillow() {
        let dir = std::env::temp_dir().join(format!("ivggt-pre-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // RGBA: composited on white.
        let p = dir.join("rgba.png");
        image::RgbaImage::from_raw(2, 1, vec![10, 20, 30, 0, 10, 20, 30, 255])
            .unwrap()
            .save(&p)
            .unwrap();
        assert_eq!(
            decode_rgb8(&p).unwrap(),
            (vec![255, 255, 255, 10, 20, 30], 2, 1)
        );
        // Gray + alpha: Pillow's LA -> RGB drops the alpha.
        let p = dir.join("la.png");
        image::GrayAlphaImage::from_raw(1, 1, vec![77, 0])
            .unwrap()
            .save(&p)
            .unwrap();
        assert_eq!(decode_rgb8(&p).unwrap(), (vec![77, 77, 77], 1, 1));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn alpha_over_white() {
        assert_eq!(over_white(0, 255), 0);
        assert_eq!(over_white(123, 255), 123);
        assert_eq!(over_white(0, 0), 255);
        assert_eq!(over_white(0, 128), 127);
    }
}
