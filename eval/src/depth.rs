//! Video-depth metrics, following upstream's `video_depth/tools.py::depth_evaluation` and
//! `eval_depth.py`:
//! 1. each predicted depth map is resized to its ground-truth map's resolution with bicubic
//!    interpolation (OpenCV's `INTER_CUBIC`: Keys kernel a = −0.75, pixel centres aligned,
//!    borders replicated), as upstream does with `cv2.resize`;
//! 2. valid pixels are those with finite ground truth `> 0` (and `< max_depth` if given); pixels
//!    whose predicted depth is not finite are dropped too (upstream does not check);
//! 3. one alignment for the whole sequence (all frames' valid pixels together), see [`DepthAlign`];
//! 4. optionally (`--clip-pred-max M`) the aligned prediction is clipped to at most `M`, as
//!    upstream's `depth_evaluation(post_clip_max=…)` does for Sintel (70 m);
//! 5. `abs_rel = mean(|d − g| / g)`; `δ<1.25` = fraction with `max(d/g, g/d) < 1.25`, where, as
//!    upstream, `d` is first clamped to at least 1e-5.
//!
//! Frames are paired by sorted file name order; different counts are an error.

use crate::error::EvalError;
use crate::metrics::median;
use crate::npy::read_npy;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Per-sequence alignment of predicted depth to ground truth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum DepthAlign {
    /// `s = median(g) / median(d)`: `depth_evaluation`'s default branch.
    Median,
    /// L1-optimal scale by iteratively reweighted least squares (10 Weiszfeld steps from
    /// `mean(g)/mean(d)`, `s ≥ 1e-3`): upstream's `--align scale` (`align_with_scale`), the mode its
    /// `run.sh` uses.
    Scale,
    /// L1-optimal scale and shift (least absolute deviations), started from the median scale:
    /// upstream's `--align scale&shift` (`align_with_lad2`). Upstream runs Adam (lr 1e-4, ≤1000
    /// steps), which may stop short of the optimum; here IRLS is iterated to convergence, so
    /// values can be slightly better than upstream's.
    ScaleShift,
    /// Least-squares scale and shift (`align_with_lstsq`).
    Lstsq,
    /// No alignment: metric depth (`metric_scale`).
    None,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DepthMetrics {
    pub align: DepthAlign,
    pub abs_rel: f64,
    pub delta_1_25: f64,
    pub sq_rel: f64,
    pub rmse: f64,
    pub scale: f64,
    pub shift: f64,
    /// The clip applied to the aligned prediction, if any.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub clip_pred_max: Option<f64>,
    pub valid_pixels: usize,
    pub frames: usize,
}

/// A depth map, row-major.
#[derive(Debug, Clone)]
pub struct DepthMap {
    pub h: usize,
    pub w: usize,
    pub data: Vec<f32>,
}

/// Sorted files of `dir` with one of the extensions (lower-case, no dot).
pub fn list_files(dir: &Path, exts: &[&str]) -> Result<Vec<PathBuf>, EvalError> {
    let rd = std::fs::read_dir(dir).map_err(|e| EvalError::io(dir, e))?;
    let mut v = Vec::new();
    for e in rd {
        let e = e.map_err(|e| EvalError::io(dir, e))?;
        let p = e.path();
        let ok = p
            .extension()
            .and_then(|x| x.to_str())
            .is_some_and(|x| exts.iter().any(|want| x.eq_ignore_ascii_case(want)));
        if ok && p.is_file() {
            v.push(p);
        }
    }
    v.sort();
    Ok(v)
}

/// A predicted depth map (`.npy`, shape `[H, W]` or `[H, W, 1]`).
pub fn read_depth_npy(path: &Path) -> Result<DepthMap, EvalError> {
    let a = read_npy(path)?;
    let (h, w) = match a.shape.as_slice() {
        [h, w] | [h, w, 1] | [1, h, w] => (*h, *w),
        s => return Err(EvalError::format(path, format!("expected a depth map of shape [H, W], got {s:?}"))),
    };
    if h == 0 || w == 0 {
        return Err(EvalError::format(path, "depth map is empty"));
    }
    Ok(DepthMap { h, w, data: a.data })
}

/// A ground-truth depth map in metres: 16-bit PNG divided by `png_scale` (0 means invalid), or
/// `.npy` taken as metres.
pub fn read_gt_depth(path: &Path, png_scale: f64) -> Result<DepthMap, EvalError> {
    let is_npy = path.extension().and_then(|x| x.to_str()).is_some_and(|x| x.eq_ignore_ascii_case("npy"));
    if is_npy {
        return read_depth_npy(path);
    }
    let img = image::open(path).map_err(|e| EvalError::format(path, format!("cannot decode image: {e}")))?;
    match img {
        image::DynamicImage::ImageLuma16(b) => {
            let (w, h) = (b.width() as usize, b.height() as usize);
            if w == 0 || h == 0 {
                return Err(EvalError::format(path, "depth map is empty"));
            }
            let data = b.into_raw().into_iter().map(|v| (v as f64 / png_scale) as f32).collect();
            Ok(DepthMap { h, w, data })
        }
        other => Err(EvalError::format(
            path,
            format!("ground-truth depth must be a single-channel 16-bit PNG, this one is {:?}", other.color()),
        )),
    }
}

/// OpenCV's cubic kernel (a = −0.75).
fn cubic(x: f64) -> f64 {
    const A: f64 = -0.75;
    let x = x.abs();
    if x <= 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A
    } else {
        0.0
    }
}

/// Bicubic resize to `h × w` (separable; source sample at `(i + 0.5)·in/out − 0.5`, clamped).
pub fn resize_bicubic(src: &DepthMap, h: usize, w: usize) -> DepthMap {
    if src.h == h && src.w == w {
        return src.clone();
    }
    let taps = |out_n: usize, in_n: usize| -> Vec<([usize; 4], [f64; 4])> {
        let sc = in_n as f64 / out_n as f64;
        (0..out_n)
            .map(|i| {
                let x = (i as f64 + 0.5) * sc - 0.5;
                let x0 = x.floor();
                let f = x - x0;
                let mut idx = [0usize; 4];
                let mut wt = [0f64; 4];
                for k in 0..4 {
                    let j = x0 as i64 - 1 + k as i64;
                    idx[k] = j.clamp(0, in_n as i64 - 1) as usize;
                    wt[k] = cubic(f - (k as f64 - 1.0));
                }
                (idx, wt)
            })
            .collect()
    };
    let tx = taps(w, src.w);
    let ty = taps(h, src.h);
    // Horizontal pass.
    let mut tmp = vec![0f64; src.h * w];
    for r in 0..src.h {
        let row = &src.data[r * src.w..(r + 1) * src.w];
        for (c, (idx, wt)) in tx.iter().enumerate() {
            tmp[r * w + c] = (0..4).map(|k| wt[k] * row[idx[k]] as f64).sum();
        }
    }
    let mut out = vec![0f32; h * w];
    for (r, (idx, wt)) in ty.iter().enumerate() {
        for c in 0..w {
            out[r * w + c] = (0..4).map(|k| wt[k] * tmp[idx[k] * w + c]).sum::<f64>() as f32;
        }
    }
    DepthMap { h, w, data: out }
}

/// Valid (prediction, ground truth) pairs of one frame after resizing the prediction.
pub fn valid_pairs(pred: &DepthMap, gt: &DepthMap, max_depth: Option<f64>, out: &mut (Vec<f64>, Vec<f64>)) {
    let p = resize_bicubic(pred, gt.h, gt.w);
    for (d, g) in p.data.iter().zip(&gt.data) {
        let (d, g) = (*d as f64, *g as f64);
        if g.is_finite() && g > 0.0 && max_depth.is_none_or(|m| g < m) && d.is_finite() {
            out.0.push(d);
            out.1.push(g);
        }
    }
}

/// Scale and shift for `mode`, given all valid pairs of the sequence.
pub fn fit_alignment(d: &[f64], g: &[f64], mode: DepthAlign) -> (f64, f64) {
    match mode {
        DepthAlign::None => (1.0, 0.0),
        DepthAlign::Median => (median(g) / median(d), 0.0),
        DepthAlign::Scale => {
            let mut s = g.iter().sum::<f64>() / d.iter().sum::<f64>();
            for _ in 0..10 {
                let (mut num, mut den) = (0.0, 0.0);
                for (&di, &gi) in d.iter().zip(g) {
                    let w = 1.0 / ((s * di - gi).abs() + 1e-8);
                    num += w * di * gi;
                    den += w * di * di;
                }
                s = num / den;
            }
            (s.max(1e-3), 0.0)
        }
        DepthAlign::Lstsq => lstsq(d, g, None),
        DepthAlign::ScaleShift => {
            let (mut s, mut t) = (median(g) / median(d), 0.0);
            let mut w = vec![0.0; d.len()];
            let obj = |s: f64, t: f64| d.iter().zip(g).map(|(&di, &gi)| (s * di + t - gi).abs()).sum::<f64>();
            let mut best = obj(s, t);
            for _ in 0..100 {
                for ((wi, &di), &gi) in w.iter_mut().zip(d).zip(g) {
                    *wi = 1.0 / ((s * di + t - gi).abs() + 1e-8);
                }
                let (ns, nt) = lstsq(d, g, Some(&w));
                let o = obj(ns, nt);
                if !(o.is_finite()) || o > best {
                    break;
                }
                let done = (best - o) <= 1e-10 * best.max(1e-300);
                s = ns;
                t = nt;
                best = o;
                if done {
                    break;
                }
            }
            (s, t)
        }
    }
}

/// (Weighted) least-squares `g ≈ s·d + t`.
fn lstsq(d: &[f64], g: &[f64], w: Option<&[f64]>) -> (f64, f64) {
    let (mut sw, mut sd, mut sg, mut sdd, mut sdg) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for i in 0..d.len() {
        let wi = w.map_or(1.0, |w| w[i]);
        sw += wi;
        sd += wi * d[i];
        sg += wi * g[i];
        sdd += wi * d[i] * d[i];
        sdg += wi * d[i] * g[i];
    }
    let det = sw * sdd - sd * sd;
    if det.abs() <= 1e-300 {
        return (if sd != 0.0 { sg / sd } else { 1.0 }, 0.0);
    }
    ((sw * sdg - sd * sg) / det, (sdd * sg - sd * sdg) / det)
}

/// Metrics for paired values after alignment.
pub fn depth_metrics(d: &[f64], g: &[f64], mode: DepthAlign, frames: usize) -> Result<DepthMetrics, EvalError> {
    depth_metrics_clipped(d, g, mode, frames, None)
}

/// [`depth_metrics`], the aligned prediction first clipped to at most `clip_pred_max`.
pub fn depth_metrics_clipped(
    d: &[f64],
    g: &[f64],
    mode: DepthAlign,
    frames: usize,
    clip_pred_max: Option<f64>,
) -> Result<DepthMetrics, EvalError> {
    if let Some(m) = clip_pred_max {
        if !(m > 0.0) || !m.is_finite() {
            return Err(EvalError::input(format!("--clip-pred-max must be positive, got {m}")));
        }
    }
    if d.is_empty() {
        return Err(EvalError::input("depth evaluation: no valid ground-truth pixels (all are 0, negative or non-finite)"));
    }
    let (s, t) = fit_alignment(d, g, mode);
    if !s.is_finite() || !t.is_finite() {
        return Err(EvalError::input(format!("depth evaluation: alignment is undefined (scale {s}, shift {t})")));
    }
    let n = d.len() as f64;
    let (mut ar, mut sr, mut se, mut good) = (0.0, 0.0, 0.0, 0usize);
    for (&di, &gi) in d.iter().zip(g) {
        let a = clip_pred_max.map_or(s * di + t, |m| (s * di + t).min(m));
        ar += (a - gi).abs() / gi;
        sr += (a - gi).powi(2) / gi;
        se += (a - gi).powi(2);
        let c = a.max(1e-5);
        if (c / gi).max(gi / c) < 1.25 {
            good += 1;
        }
    }
    Ok(DepthMetrics {
        align: mode,
        abs_rel: ar / n,
        delta_1_25: good as f64 / n,
        sq_rel: sr / n,
        rmse: (se / n).sqrt(),
        scale: s,
        shift: t,
        clip_pred_max,
        valid_pixels: d.len(),
        frames,
    })
}

/// Whole pipeline: predicted `.npy` maps against ground-truth files, paired in sorted order.
#[allow(clippy::too_many_arguments)]
pub fn evaluate_depth_files(
    pred: &[PathBuf],
    gt: &[PathBuf],
    png_scale: f64,
    max_depth: Option<f64>,
    mode: DepthAlign,
    clip_pred_max: Option<f64>,
    pred_dir: &Path,
    gt_dir: &Path,
) -> Result<DepthMetrics, EvalError> {
    if gt.is_empty() {
        return Err(EvalError::input(format!("{}: no ground-truth depth files (.png or .npy)", gt_dir.display())));
    }
    if pred.len() != gt.len() {
        return Err(EvalError::input(format!(
            "frame count mismatch: {} has {} predicted depth maps but {} has {} ground-truth depth maps",
            pred_dir.display(),
            pred.len(),
            gt_dir.display(),
            gt.len()
        )));
    }
    let mut pairs = (Vec::new(), Vec::new());
    for (p, g) in pred.iter().zip(gt) {
        let pm = read_depth_npy(p)?;
        let gm = read_gt_depth(g, png_scale)?;
        valid_pairs(&pm, &gm, max_depth, &mut pairs);
    }
    depth_metrics_clipped(&pairs.0, &pairs.1, mode, pred.len(), clip_pred_max)
}
