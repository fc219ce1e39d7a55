//! `--preview`: per frame `OUT/preview/NNNNNN.png`, three panels side by side — the input frame,
//! the depth (turbo colormap, near = red, far = blue) and the depth confidence (viridis, low =
//! dark). Each panel's colour range is robust (2nd to 98th percentile of the first frame's finite
//! values) and then fixed for the whole stream, so colours compare across frames; `--preview-range`
//! fixes the depth range instead. Written atomically, before the frame's camera line (so a frame
//! listed in `cameras.jsonl` has its preview, which `ivggt view` relies on).
//!
//! Everything is allocated in [`Previewer::new`]; per frame only the PNG encoder allocates its
//! (bounded) compression state.

use crate::atomic::write_atomic;
use crate::error::{Error, Result};
use clap::Args;
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder};
use std::path::{Path, PathBuf};

/// The preview folder inside a run's output.
pub const PREVIEW_DIR: &str = "preview";
/// Panels per preview image: input, depth, confidence.
pub const PANELS: usize = 3;
/// Share of the values cut at each end of the robust range.
const ROBUST_TAIL: f64 = 0.02;

/// The preview options of `run` and `demo`.
#[derive(Debug, Clone, Default, Args)]
pub struct PreviewArgs {
    /// Write preview/NNNNNN.png per frame: input, depth (turbo) and confidence side by side.
    #[arg(long)]
    pub preview: bool,
    /// Depth range of the previews' colormap (default: the first frame's 2nd..98th percentile, then fixed).
    #[arg(long, value_name = "MIN,MAX", value_parser = parse_range, requires = "preview")]
    pub preview_range: Option<Range>,
}

/// A colormap range `[lo, hi]`, `lo < hi`, both finite.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Range {
    pub lo: f32,
    pub hi: f32,
}

impl Range {
    /// `t` in [0, 1] of `v` (clamped); `None` for a non-finite value.
    fn unit(self, v: f32) -> Option<f32> {
        v.is_finite()
            .then(|| ((v - self.lo) / (self.hi - self.lo)).clamp(0.0, 1.0))
    }
}

/// `MIN,MAX` → a range.
pub fn parse_range(s: &str) -> std::result::Result<Range, String> {
    let bad = || {
        format!("`{s}` is not a range MIN,MAX of two finite numbers with MIN < MAX (e.g. 0.5,10)")
    };
    let (a, b) = s.split_once(',').ok_or_else(bad)?;
    let lo: f32 = a.trim().parse().map_err(|_| bad())?;
    let hi: f32 = b.trim().parse().map_err(|_| bad())?;
    if !(lo.is_finite() && hi.is_finite() && lo < hi) {
        return Err(bad());
    }
    Ok(Range { lo, hi })
}

/// The robust range of the finite values of `v`: its 2nd and 98th percentiles, widened when they
/// coincide (a constant map still gets a valid range). `scratch` holds at least `v.len()` values.
/// `None` when no value is finite.
pub fn robust_range(v: &[f32], scratch: &mut [f32]) -> Option<Range> {
    let mut n = 0;
    for &x in v.iter().filter(|x| x.is_finite()) {
        scratch[n] = x;
        n += 1;
    }
    if n == 0 {
        return None;
    }
    let s = &mut scratch[..n];
    let at = |q: f64| ((n - 1) as f64 * q).round() as usize;
    let (lo_i, hi_i) = (at(ROBUST_TAIL), at(1.0 - ROBUST_TAIL));
    let lo = *s.select_nth_unstable_by(lo_i, f32::total_cmp).1;
    let hi = *s.select_nth_unstable_by(hi_i, f32::total_cmp).1;
    if lo < hi {
        return Some(Range { lo, hi });
    }
    let pad = (lo.abs() * 1e-3).max(1e-6);
    Some(Range {
        lo: lo - pad,
        hi: hi + pad,
    })
}

/// A 256-entry RGB lookup table of a colorous gradient (evaluated once, not per pixel).
fn lut(g: colorous::Gradient) -> [[u8; 3]; 256] {
    std::array::from_fn(|i| {
        let c = g.eval_rational(i, 256);
        [c.r, c.g, c.b]
    })
}

/// Colours `v` into `out` (3 bytes per value) with `lut` over `r`; `flip` maps `hi` to entry 0.
/// Non-finite values are black.
fn colorize(v: &[f32], r: Range, lut: &[[u8; 3]; 256], flip: bool, out: &mut [u8]) {
    for (px, &x) in out.chunks_exact_mut(3).zip(v) {
        px.copy_from_slice(&match r.unit(x) {
            Some(t) => {
                let t = if flip { 1.0 - t } else { t };
                lut[(t * 255.0).round() as usize]
            }
            None => [0, 0, 0],
        });
    }
}

/// Writes the previews of one stream.
pub struct Previewer {
    dir: PathBuf,
    h: usize,
    w: usize,
    depth_range: Option<Range>,
    conf_range: Option<Range>,
    turbo: [[u8; 3]; 256],
    viridis: [[u8; 3]; 256],
    /// One panel's colours, then copied row by row into `image`.
    panel: Vec<u8>,
    image: Vec<u8>,
    scratch: Vec<f32>,
}

impl Previewer {
    /// `None` without `--preview`; otherwise creates `OUT/preview` and allocates for `h x w` frames.
    pub fn new(a: &PreviewArgs, out: &Path, h: usize, w: usize) -> Result<Option<Self>> {
        if !a.preview {
            return Ok(None);
        }
        let dir = out.join(PREVIEW_DIR);
        if dir.exists() && !dir.is_dir() {
            return Err(Error::new(format!(
                "{} exists and is not a folder",
                dir.display()
            )));
        }
        std::fs::create_dir_all(&dir).map_err(|e| Error::io("cannot create", &dir, e))?;
        Ok(Some(Previewer {
            dir,
            h,
            w,
            depth_range: a.preview_range,
            conf_range: None,
            turbo: lut(colorous::TURBO),
            viridis: lut(colorous::VIRIDIS),
            panel: vec![0; 3 * h * w],
            image: vec![0; PANELS * 3 * h * w],
            scratch: vec![0.0; h * w],
        }))
    }

    /// The depth range in use (after the first frame, or from `--preview-range`).
    pub fn depth_range(&self) -> Option<Range> {
        self.depth_range
    }

    /// The path of frame `i`'s preview.
    pub fn path(out: &Path, i: u64) -> PathBuf {
        out.join(PREVIEW_DIR).join(format!("{i:06}.png"))
    }

    /// Composes frame `index`'s preview from its input (`rgb`, HWC) and maps, and writes it
    /// atomically. The first frame with finite values fixes the ranges.
    pub fn write(&mut self, index: u64, rgb: &[u8], depth: &[f32], conf: &[f32]) -> Result<()> {
        let (h, w) = (self.h, self.w);
        if self.depth_range.is_none() {
            self.depth_range = robust_range(depth, &mut self.scratch);
        }
        if self.conf_range.is_none() {
            self.conf_range = robust_range(conf, &mut self.scratch);
        }
        let row = 3 * w;
        let stride = PANELS * row;
        let place = |image: &mut [u8], panel: &[u8], k: usize| {
            for (y, src) in panel.chunks_exact(row).enumerate() {
                image[y * stride + k * row..][..row].copy_from_slice(src);
            }
        };
        place(&mut self.image, rgb, 0);
        // A map with no finite value yet keeps no range: draw it black.
        let none = Range { lo: 0.0, hi: 1.0 };
        let d = self.depth_range;
        colorize(depth, d.unwrap_or(none), &self.turbo, true, &mut self.panel);
        if d.is_none() {
            self.panel.fill(0);
        }
        place(&mut self.image, &self.panel, 1);
        let c = self.conf_range;
        colorize(
            conf,
            c.unwrap_or(none),
            &self.viridis,
            false,
            &mut self.panel,
        );
        if c.is_none() {
            self.panel.fill(0);
        }
        place(&mut self.image, &self.panel, 2);

        let path = self.dir.join(format!("{index:06}.png"));
        let image = &self.image;
        write_atomic(&path, |f| {
            // Fast deflate and the Sub filter: previews are for looking at, not archiving.
            PngEncoder::new_with_quality(f, CompressionType::Fast, FilterType::Sub)
                .write_image(
                    image,
                    (PANELS * w) as u32,
                    h as u32,
                    ExtendedColorType::Rgb8,
                )
                .map_err(std::io::Error::other)
        })?;
        crate::atomic::sync_dir(&self.dir);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_parses_and_refuses() {
        assert_eq!(parse_range("0.5,10"), Ok(Range { lo: 0.5, hi: 10.0 }));
        assert_eq!(parse_range(" -1 , 2 "), Ok(Range { lo: -1.0, hi: 2.0 }));
        for bad in ["3", "2,1", "1,1", "a,2", "1,inf", "nan,2", ""] {
            let e = parse_range(bad).unwrap_err();
            assert!(e.contains("MIN < MAX"), "{bad}: {e}");
        }
    }

    #[test]
    fn robust_range_cuts_the_tails_and_skips_non_finite() {
        // 0..=99, plus outliers and NaN: the 2nd..98th percentile of the finite values.
        let mut v: Vec<f32> = (0..100).map(|i| i as f32).collect();
        v.push(f32::NAN);
        v.push(f32::INFINITY);
        let mut s = vec![0.0; v.len()];
        let r = robust_range(&v, &mut s).unwrap();
        assert_eq!(r, Range { lo: 2.0, hi: 97.0 });
        let r = robust_range(&[5.0; 10], &mut s).unwrap();
        assert!(r.lo < 5.0 && r.hi > 5.0 && r.hi - r.lo < 0.02, "{r:?}");
        assert_eq!(robust_range(&[f32::NAN; 4], &mut s), None);
    }

    #[test]
    fn colorize_maps_ends_and_blacks_out_non_finite() {
        let t = lut(colorous::TURBO);
        let r = Range { lo: 1.0, hi: 3.0 };
        let mut out = [0u8; 12];
        colorize(&[0.0, 3.0, 9.0, f32::NAN], r, &t, true, &mut out);
        assert_eq!(out[0..3], t[255]); // below the range, flipped: the near end
        assert_eq!(out[3..6], t[0]);
        assert_eq!(out[6..9], t[0]); // clamped
        assert_eq!(out[9..12], [0, 0, 0]);
    }
}
