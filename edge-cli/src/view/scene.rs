//! What the viewer page shows, gathered from a run's output folder: a subsample of every
//! finished frame's world points (at most N, at an even stride over all pixels of all frames)
//! with their colours and confidence ranks, the cameras as frustum rays, and the previews.
//!
//! Only frames with a complete line in `cameras.jsonl` are read: the run writes a frame's maps
//! (and preview) before that line, so this works on a run that is still going.

use crate::error::{Error, Result};
use crate::output::cameras::{self, CameraLine};
use crate::output::preview::{Previewer, PANELS};
use crate::output::{map_paths, npy};
use std::path::Path;

/// One camera: its centre and the world directions of its four image corners at unit depth
/// (so a frustum of depth `s` has corners `center + s * corner`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Frustum {
    pub frame: u64,
    pub center: [f32; 3],
    /// Corners (0,0), (W,0), (W,H), (0,H) in pixels.
    pub corners: [[f32; 3]; 4],
}

/// Where the points' colours came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Coloring {
    /// The input pixels, from the previews.
    Preview,
    /// No preview (a run without `--preview`): turbo over the points' height.
    Height,
    /// Some frames had previews, some not.
    Mixed,
}

/// Everything the page draws.
#[derive(Debug, Default)]
pub struct Scene {
    pub height: usize,
    pub width: usize,
    /// Every finished frame: its index and input file name.
    pub frames: Vec<(u64, String)>,
    /// Every `stride`-th pixel of the stream was taken (non-finite points are left out).
    pub stride: u64,
    pub positions: Vec<[f32; 3]>,
    pub colors: Vec<[u8; 3]>,
    /// Per point: the share of points at or below its confidence, 0..=255 (255: the most confident).
    pub conf_rank: Vec<u8>,
    /// Points of frame k are `frame_start[k]..frame_start[k + 1]` (points are in frame order).
    pub frame_start: Vec<u32>,
    /// One per frame whose camera is finite.
    pub cameras: Vec<Frustum>,
    /// `(frame, PNG bytes)` of the embedded previews.
    pub previews: Vec<(u64, Vec<u8>)>,
    pub coloring: Option<Coloring>,
    /// A robust centre (per-axis median) and radius (90th percentile distance) of the scene.
    pub center: [f32; 3],
    pub radius: f32,
    /// The farthest camera centre's distance from `center`, or `radius` if larger (the far plane).
    pub extent: f32,
    /// The frustums' unit: `radius`, or the cameras' own spread (90th-percentile distance from
    /// their median) if larger, so cameras far from the cloud still get visible frustums.
    pub camera_scale: f32,
}

/// Maps a frame's map file: on a long stream only the pages of the taken pixels are read.
/// The run replaces files by renaming new ones into place, never by writing into them, so the
/// mapped bytes stay as they were while we read them.
fn map(path: &Path) -> Result<memmap2::Mmap> {
    let f = std::fs::File::open(path).map_err(|e| Error::io("cannot read", path, e))?;
    // SAFETY: the file is not modified in place while mapped (see above).
    unsafe { memmap2::Mmap::map(&f) }.map_err(|e| Error::io("cannot map", path, e))
}

/// `center - Rᵀ t` and the corner rays of a camera line; `None` if anything is non-finite.
pub fn frustum(c: &CameraLine, h: usize, w: usize) -> Option<Frustum> {
    let e = &c.extrinsic;
    let k = &c.intrinsic;
    // World from camera: x_w = Rᵀ (x_c - t).
    let rt =
        |v: [f32; 3]| -> [f32; 3] { std::array::from_fn(|j| (0..3).map(|i| e[i][j] * v[i]).sum()) };
    let t = [e[0][3], e[1][3], e[2][3]];
    let c0 = rt(t);
    let center = [-c0[0], -c0[1], -c0[2]];
    let (fx, fy, cx, cy) = (k[0][0], k[1][1], k[0][2], k[1][2]);
    let (wf, hf) = (w as f32, h as f32);
    let corners = [(0.0, 0.0), (wf, 0.0), (wf, hf), (0.0, hf)]
        .map(|(u, v)| rt([(u - cx) / fx, (v - cy) / fy, 1.0]));
    let finite = center
        .iter()
        .chain(corners.iter().flatten())
        .all(|v| v.is_finite());
    finite.then_some(Frustum {
        frame: c.frame,
        center,
        corners,
    })
}

/// Indices `0..n` of `k` evenly spaced items, always the first and the last (for `k >= 2`).
fn evenly(n: usize, k: usize) -> Vec<usize> {
    match (n, k) {
        (0, _) | (_, 0) => vec![],
        (n, k) if k >= n => (0..n).collect(),
        (n, 1) => vec![n - 1],
        (n, k) => (0..k).map(|i| i * (n - 1) / (k - 1)).collect(),
    }
}

/// The value at quantile `q` of `v` (reordered).
fn quantile(v: &mut [f32], q: f64) -> f32 {
    let i = ((v.len() - 1) as f64 * q).round() as usize;
    *v.select_nth_unstable_by(i, f32::total_cmp).1
}

/// Reads the run in `out`: at most `max_points` points, and the previews of at most
/// `max_previews` frames evenly spaced over the stream (the last one included).
pub fn gather(out: &Path, max_points: u64, max_previews: usize) -> Result<Scene> {
    if !out.is_dir() {
        return Err(Error::new(format!(
            "{} does not exist or is not a folder",
            out.display()
        )));
    }
    let log = out.join("cameras.jsonl");
    if !log.is_file() {
        return Err(Error::new(format!(
            "{} is not an ivggt output folder: it has no cameras.jsonl",
            out.display()
        )));
    }
    let lines = cameras::read(&log)?;
    let mut s = Scene {
        stride: 1,
        frame_start: vec![0],
        radius: 1.0,
        extent: 1.0,
        camera_scale: 1.0,
        ..Scene::default()
    };
    let mut has_color: Vec<bool> = Vec::new();
    let mut conf_raw: Vec<f32> = Vec::new();
    // The frames whose previews the page embeds (only those are kept in memory).
    let embed = evenly(lines.len(), max_previews);
    for (k, line) in lines.iter().enumerate() {
        let [_, _, pp, ppc] = map_paths(out, line.frame);
        let pts_file = map(&pp)?;
        let (shape, pts) = npy::parse_f32(&pts_file, &pp)?;
        if k == 0 {
            if shape.len() != 3 || shape[2] != 3 || shape[0] == 0 || shape[1] == 0 {
                return Err(Error::new(format!(
                    "{}: shape {shape:?}, expected [H, W, 3]",
                    pp.display()
                )));
            }
            (s.height, s.width) = (shape[0], shape[1]);
            let total = (s.height * s.width) as u64 * lines.len() as u64;
            s.stride = total.div_ceil(max_points).max(1);
        }
        let (h, w) = (s.height, s.width);
        if shape != [h, w, 3] {
            return Err(Error::new(format!(
                "{}: shape {shape:?}, expected [{h}, {w}, 3] like the first frame's",
                pp.display()
            )));
        }
        let conf_file = map(&ppc)?;
        let (cshape, conf) = npy::parse_f32(&conf_file, &ppc)?;
        if cshape != [h, w] {
            return Err(Error::new(format!(
                "{}: shape {cshape:?}, expected [{h}, {w}]",
                ppc.display()
            )));
        }
        // Pixel g of the stream (frame-major) is taken when g is a multiple of the stride.
        let base = (k * h * w) as u64;
        let first = (base.div_ceil(s.stride) * s.stride - base) as usize;
        let png_path = Previewer::path(out, line.frame);
        let preview = if png_path.is_file() {
            let bytes =
                std::fs::read(&png_path).map_err(|e| Error::io("cannot read", &png_path, e))?;
            let bad = |e: image::ImageError| Error::new(format!("{}: {e}", png_path.display()));
            let mut dec = image::ImageReader::with_format(
                std::io::Cursor::new(&bytes[..]),
                image::ImageFormat::Png,
            );
            dec.no_limits();
            let dims = dec.into_dimensions().map_err(bad)?;
            if dims != ((PANELS * w) as u32, h as u32) {
                return Err(Error::new(format!(
                    "{}: {}x{} pixels, expected {}x{h} (input | depth | confidence of a {h}x{w} frame)",
                    png_path.display(),
                    dims.0,
                    dims.1,
                    PANELS * w
                )));
            }
            let img = if first < h * w {
                image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
                    .map_err(bad)?
                    .to_rgb8()
            } else {
                image::RgbImage::new(0, 0)
            };
            if embed.binary_search(&k).is_ok() {
                s.previews.push((line.frame, bytes));
            }
            // Decoded for the colours only when a pixel of this frame is taken.
            (first < h * w).then_some(img)
        } else {
            None
        };
        for i in (first..h * w).step_by(s.stride as usize) {
            let p = [0, 1, 2].map(|c| npy::f32_at(pts, 3 * i + c));
            if !p.iter().all(|v| v.is_finite()) {
                continue;
            }
            s.positions.push(p);
            let (x, y) = ((i % w) as u32, (i / w) as u32);
            s.colors
                .push(preview.as_ref().map_or([0; 3], |img| img.get_pixel(x, y).0));
            has_color.push(preview.is_some());
            conf_raw.push(npy::f32_at(conf, i));
        }
        s.frame_start.push(s.positions.len() as u32);
        s.frames.push((line.frame, line.file.clone()));
        if let Some(f) = frustum(line, h, w) {
            s.cameras.push(f);
        }
    }
    s.conf_rank = confidence_ranks(&conf_raw);
    bounds(&mut s);
    color_by_height(&mut s, &has_color);
    Ok(s)
}

/// Each confidence's rank: round(255 · #{points with conf ≤ it} / n), so hiding the least
/// confident X% keeps the points of rank ≥ 2.55·X, and the most confident point has 255.
/// Non-finite: rank 0.
pub fn confidence_ranks(conf: &[f32]) -> Vec<u8> {
    let n = conf.len() as u64;
    let mut sorted: Vec<f32> = conf.iter().copied().filter(|c| c.is_finite()).collect();
    sorted.sort_unstable_by(f32::total_cmp);
    conf.iter()
        .map(|&c| {
            if c.is_finite() {
                let le = sorted.partition_point(|&x| x <= c) as u64;
                ((255 * le + n / 2) / n) as u8
            } else {
                0
            }
        })
        .collect()
}

/// A robust centre (per-axis median) and radius (90th-percentile distance) of the points, or of
/// the camera centres when there are no points: the first view frames the cloud.
fn bounds(s: &mut Scene) {
    let centers: Vec<[f32; 3]> = s.cameras.iter().map(|c| c.center).collect();
    let basis: &[[f32; 3]] = if s.positions.is_empty() {
        &centers
    } else {
        &s.positions
    };
    if basis.is_empty() {
        return;
    }
    let mut scratch: Vec<f32> = Vec::with_capacity(basis.len());
    let center: [f32; 3] = std::array::from_fn(|a| {
        scratch.clear();
        scratch.extend(basis.iter().map(|p| p[a]));
        quantile(&mut scratch, 0.5)
    });
    scratch.clear();
    scratch.extend(basis.iter().map(|p| {
        (0..3)
            .map(|a| (p[a] - center[a]).powi(2))
            .sum::<f32>()
            .sqrt()
    }));
    let r = quantile(&mut scratch, 0.9);
    s.center = center;
    s.radius = if r.is_finite() && r > 0.0 { r } else { 1.0 };
    let dist =
        |p: &[f32; 3], c: &[f32; 3]| (0..3).map(|a| (p[a] - c[a]).powi(2)).sum::<f32>().sqrt();
    let far = centers
        .iter()
        .map(|p| dist(p, &center))
        .fold(0.0f32, f32::max);
    s.extent = s.radius.max(far);
    s.camera_scale = s.radius;
    if !centers.is_empty() {
        let cam_center: [f32; 3] = std::array::from_fn(|a| {
            scratch.clear();
            scratch.extend(centers.iter().map(|p| p[a]));
            quantile(&mut scratch, 0.5)
        });
        scratch.clear();
        scratch.extend(centers.iter().map(|p| dist(p, &cam_center)));
        let spread = quantile(&mut scratch, 0.9);
        if spread.is_finite() {
            s.camera_scale = s.camera_scale.max(spread);
        }
    }
}

/// Points without a preview get turbo over their height (OpenCV y points down).
fn color_by_height(s: &mut Scene, has_color: &[bool]) {
    let (with, without) = has_color
        .iter()
        .fold((0, 0), |(a, b), &c| if c { (a + 1, b) } else { (a, b + 1) });
    s.coloring = match (with, without) {
        (0, 0) => None,
        (_, 0) => Some(Coloring::Preview),
        (0, _) => Some(Coloring::Height),
        _ => Some(Coloring::Mixed),
    };
    if without == 0 {
        return;
    }
    let mut ys: Vec<f32> = s.positions.iter().map(|p| -p[1]).collect();
    let lo = quantile(&mut ys, 0.02);
    let hi = quantile(&mut ys, 0.98);
    for (i, p) in s.positions.iter().enumerate() {
        if !has_color[i] {
            let t = if hi > lo {
                ((-p[1] - lo) / (hi - lo)).clamp(0.0, 1.0)
            } else {
                0.5
            };
            let c = colorous::TURBO.eval_continuous(t as f64);
            s.colors[i] = [c.r, c.g, c.b];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn confidence_ranks_are_shares_at_or_below() {
        assert_eq!(
            confidence_ranks(&[3.0, 1.0, 2.0, 2.0]),
            vec![255, 64, 191, 191]
        );
        assert_eq!(confidence_ranks(&[7.0]), vec![255]);
        assert_eq!(confidence_ranks(&[f32::NAN, 1.0]), vec![0, 128]);
        assert!(confidence_ranks(&[]).is_empty());
    }

    #[test]
    fn evenly_keeps_the_ends() {
        assert_eq!(evenly(10, 3), vec![0, 4, 9]);
        assert_eq!(evenly(3, 5), vec![0, 1, 2]);
        assert_eq!(evenly(5, 1), vec![4]);
        assert!(evenly(0, 4).is_empty() && evenly(4, 0).is_empty());
    }

    #[test]
    fn frustum_of_a_translated_camera() {
        // Camera from world = identity rotation, t = (0, 0, -2): the camera sits at z = 2.
        let c = CameraLine {
            frame: 3,
            file: "a".into(),
            pose_enc: [0.0; 9],
            extrinsic: [
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, -2.0],
            ],
            intrinsic: [[10.0, 0.0, 5.0], [0.0, 10.0, 4.0], [0.0, 0.0, 1.0]],
            timestamp: crate::output::cameras::Timestamp::Name("a".into()),
        };
        let f = frustum(&c, 8, 10).unwrap();
        assert_eq!(f.center, [0.0, 0.0, 2.0]);
        assert_eq!(f.corners[0], [-0.5, -0.4, 1.0]);
        assert_eq!(f.corners[2], [0.5, 0.4, 1.0]);
        let mut bad = c.clone();
        bad.intrinsic[0][0] = f32::NAN;
        assert_eq!(frustum(&bad, 8, 10), None);
    }
}
