//! Depth metrics on synthetic depth with known scale (and shift), the bicubic resize, PNG
//! ground truth, and invalid-pixel masking.

mod common;
use common::*;
use ivggt_eval::depth::{depth_metrics, depth_metrics_clipped, evaluate_depth_files, fit_alignment, read_gt_depth, resize_bicubic, DepthAlign, DepthMap};
use ivggt_eval::npy::write_npy_f32;

fn gt_values(n: usize, seed: u64) -> Vec<f64> {
    let mut rng = Rng::new(seed);
    (0..n).map(|_| rng.range(0.5, 6.0)).collect()
}

#[test]
fn median_alignment_recovers_scale_and_gives_zero_error() {
    let g = gt_values(1001, 1);
    let d: Vec<f64> = g.iter().map(|x| x / 2.5).collect();
    let m = depth_metrics(&d, &g, DepthAlign::Median, 1).unwrap();
    assert!((m.scale - 2.5).abs() < 1e-12, "scale {}", m.scale);
    assert!(m.abs_rel < 1e-12 && m.delta_1_25 == 1.0, "{m:?}");
}

#[test]
fn median_alignment_with_noise_matches_independent_computation() {
    // Multiplicative noise: d = g·(1 + e)/3 with e uniform in ±40 %. The expected metrics are
    // computed here from scratch: scale by sorted medians, then abs rel and δ by definition.
    let g = gt_values(2000, 2);
    let mut rng = Rng::new(3);
    let d: Vec<f64> = g.iter().map(|x| x * (1.0 + rng.range(-0.4, 0.4)) / 3.0).collect();
    let s = sorted_median(&g) / sorted_median(&d);
    let abs_rel = mean(&d.iter().zip(&g).map(|(d, g)| (s * d - g).abs() / g).collect::<Vec<_>>());
    let delta = d.iter().zip(&g).filter(|(d, g)| (s * *d / *g).max(*g / (s * *d)) < 1.25).count() as f64 / g.len() as f64;
    let m = depth_metrics(&d, &g, DepthAlign::Median, 1).unwrap();
    assert!((m.scale - s).abs() < 1e-12);
    assert!((m.abs_rel - abs_rel).abs() < 1e-12, "{} vs {abs_rel}", m.abs_rel);
    assert!((m.delta_1_25 - delta).abs() < 1e-12, "{} vs {delta}", m.delta_1_25);
    // And the noise really costs something (the test could fail).
    assert!(m.abs_rel > 0.05 && m.delta_1_25 < 1.0);
}

#[test]
fn scale_and_shift_modes_recover_known_parameters() {
    // g = 2·d + 0.3 exactly on 90 % of pixels, wild outliers on the rest: least absolute
    // deviations fits the inliers exactly (the optimum of an L1 line fit passes through the
    // majority when it is exact), so only the outliers contribute to abs rel, and the value is
    // known: the mean of their relative errors times their share.
    let g = gt_values(1000, 4);
    let mut rng = Rng::new(5);
    let mut d: Vec<f64> = g.iter().map(|x| (x - 0.3) / 2.0).collect();
    let mut outliers = Vec::new();
    for (i, v) in d.iter_mut().enumerate() {
        if i % 10 == 3 {
            *v *= rng.range(1.5, 3.0);
            outliers.push(i);
        }
    }
    let (s, t) = fit_alignment(&d, &g, DepthAlign::ScaleShift);
    assert!((s - 2.0).abs() < 1e-6 && (t - 0.3).abs() < 1e-6, "s {s} t {t}");
    let m = depth_metrics(&d, &g, DepthAlign::ScaleShift, 1).unwrap();
    let want: f64 = outliers.iter().map(|&i| (2.0 * d[i] + 0.3 - g[i]).abs() / g[i]).sum::<f64>() / g.len() as f64;
    assert!((m.abs_rel - want).abs() < 1e-6, "{} vs {want}", m.abs_rel);

    // Least squares recovers exact data without outliers.
    let d2: Vec<f64> = g.iter().map(|x| (x - 0.3) / 2.0).collect();
    let (s2, t2) = fit_alignment(&d2, &g, DepthAlign::Lstsq);
    assert!((s2 - 2.0).abs() < 1e-10 && (t2 - 0.3).abs() < 1e-10, "s {s2} t {t2}");

    // L1 scale (IRLS) with 10 % outliers, pure scale 3: converges to 3.
    let mut d3: Vec<f64> = g.iter().map(|x| x / 3.0).collect();
    for i in (0..d3.len()).step_by(10) {
        d3[i] *= 2.0;
    }
    let (s3, t3) = fit_alignment(&d3, &g, DepthAlign::Scale);
    // Ten Weiszfeld steps from the mean ratio (off by ~10 %) contract the error by orders of
    // magnitude; 1e-4 relative is far tighter than any outlier-free estimate could miss.
    assert!((s3 / 3.0 - 1.0).abs() < 1e-4 && t3 == 0.0, "s {s3}");

    // No alignment.
    assert_eq!(fit_alignment(&d3, &g, DepthAlign::None), (1.0, 0.0));
}

#[test]
fn delta_clamps_negative_predictions_like_upstream() {
    // After alignment a prediction may be ≤ 0: it is clamped to 1e-5, hence counted as wrong.
    let g = vec![1.0, 1.0, 1.0];
    let d = vec![1.0, 1.1, -0.5];
    let m = depth_metrics(&d, &g, DepthAlign::None, 1).unwrap();
    assert!((m.delta_1_25 - 2.0 / 3.0).abs() < 1e-12);
    assert!((m.abs_rel - (0.0 + 0.1 + 1.5) / 3.0).abs() < 1e-12);
}

/// OpenCV's `interpolateCubic` coefficients (A = −0.75) for fractional offset `f`, written
/// the way OpenCV writes them (the fourth is one minus the others).
fn opencv_cubic_weights(f: f64) -> [f64; 4] {
    const A: f64 = -0.75;
    let w0 = ((A * (f + 1.0) - 5.0 * A) * (f + 1.0) + 8.0 * A) * (f + 1.0) - 4.0 * A;
    let w1 = ((A + 2.0) * f - (A + 3.0)) * f * f + 1.0;
    let w2 = ((A + 2.0) * (1.0 - f) - (A + 3.0)) * (1.0 - f) * (1.0 - f) + 1.0;
    [w0, w1, w2, 1.0 - w0 - w1 - w2]
}

#[test]
fn bicubic_resize_matches_opencv_weights_and_keeps_constants() {
    // Hand-checked value of the coefficients at f = 1/4.
    let w = opencv_cubic_weights(0.25);
    assert!((w[0] + 0.10546875).abs() < 1e-15 && (w[1] - 0.87890625).abs() < 1e-15);
    // A separable ramp z = 1 + 0.5·x + 0.25·y: away from the borders each output equals
    // the ramp evaluated at the weighted tap positions (a = −0.75 does not reproduce linear
    // functions exactly, which is why the expectation goes through the weights).
    let (h, w) = (6, 8);
    let ramp = DepthMap { h, w, data: (0..h * w).map(|i| (1.0 + 0.5 * (i % w) as f64 + 0.25 * (i / w) as f64) as f32).collect() };
    let r = resize_bicubic(&ramp, 12, 16);
    let pos = |o: usize| {
        let s = (o as f64 + 0.5) / 2.0 - 0.5; // upscaling by 2
        let s0 = s.floor();
        let wt = opencv_cubic_weights(s - s0);
        (0..4).map(|k| wt[k] * (s0 - 1.0 + k as f64)).sum::<f64>()
    };
    for y in 3..9 {
        for x in 3..13 {
            let want = 1.0 + 0.5 * pos(x) + 0.25 * pos(y);
            let got = r.data[y * 16 + x] as f64;
            assert!((got - want).abs() < 1e-5, "({y},{x}) {got} vs {want}");
        }
    }
    let c = resize_bicubic(&DepthMap { h: 5, w: 7, data: vec![2.5; 35] }, 9, 3);
    assert!(c.data.iter().all(|v| (v - 2.5).abs() < 1e-6));
}

#[test]
fn png_ground_truth_with_scale_and_invalid_zeros() {
    let dir = tmpdir("depthpng");
    let (h, w) = (4usize, 5usize);
    // 16-bit PNG in millimetres, zeros mark invalid pixels.
    let mm: Vec<u16> = (0..h * w).map(|i| if i % 7 == 0 { 0 } else { 1000 + 37 * i as u16 }).collect();
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w as u32, h as u32, mm.clone()).unwrap();
    let gt_dir = dir.join("gt");
    std::fs::create_dir_all(&gt_dir).unwrap();
    img.save(gt_dir.join("000000.png")).unwrap();
    let g = read_gt_depth(&gt_dir.join("000000.png"), 1000.0).unwrap();
    assert_eq!((g.h, g.w), (h, w));
    for (a, b) in g.data.iter().zip(&mm) {
        assert!((*a as f64 - *b as f64 / 1000.0).abs() < 1e-6);
    }
    // Prediction at the same resolution, half the metric depth, NaN in one valid pixel.
    let pred_dir = dir.join("pred");
    std::fs::create_dir_all(&pred_dir).unwrap();
    let mut pd: Vec<f32> = mm.iter().map(|&v| v as f32 / 2000.0).collect();
    pd[1] = f32::NAN;
    write_npy_f32(&pred_dir.join("000000.npy"), &[h, w], &pd).unwrap();
    let m = evaluate_depth_files(
        &[pred_dir.join("000000.npy")],
        &[gt_dir.join("000000.png")],
        1000.0,
        None,
        DepthAlign::Median,
        None,
        &pred_dir,
        &gt_dir,
    )
    .unwrap();
    let zeros = mm.iter().filter(|&&v| v == 0).count();
    assert_eq!(m.valid_pixels, h * w - zeros - 1, "zeros and the NaN prediction are masked");
    assert!((m.scale - 2.0).abs() < 1e-6 && m.abs_rel < 1e-6 && m.delta_1_25 == 1.0, "{m:?}");

    // An 8-bit PNG is refused with a clear message.
    let p8 = gt_dir.join("8bit.png");
    image::GrayImage::from_raw(2, 2, vec![1, 2, 3, 4]).unwrap().save(&p8).unwrap();
    assert_eq!(
        read_gt_depth(&p8, 1000.0).unwrap_err().to_string(),
        format!("{}: ground-truth depth must be a single-channel 16-bit PNG, this one is L8", p8.display())
    );
}

#[test]
fn depth_errors() {
    assert_eq!(
        depth_metrics(&[], &[], DepthAlign::Median, 0).unwrap_err().to_string(),
        "depth evaluation: no valid ground-truth pixels (all are 0, negative or non-finite)"
    );
}

#[test]
fn clip_pred_max_clips_the_aligned_prediction() {
    // Metric depth (no alignment): g in [0.5, 6); d = g except a quarter of the pixels, which
    // predict 10x too far. Clipping at 8 caps those at 8: their error becomes (8 − g)/g.
    let g = gt_values(400, 9);
    let d: Vec<f64> = g.iter().enumerate().map(|(i, &x)| if i % 4 == 0 { 10.0 * x } else { x }).collect();
    let m = depth_metrics_clipped(&d, &g, DepthAlign::None, 1, Some(8.0)).unwrap();
    let expect = g.iter().step_by(4).map(|&x| ((10.0 * x).min(8.0) - x) / x).sum::<f64>() / g.len() as f64;
    assert!((m.abs_rel - expect).abs() < 1e-12, "{} vs {expect}", m.abs_rel);
    assert_eq!(m.clip_pred_max, Some(8.0));
    let unclipped = depth_metrics(&d, &g, DepthAlign::None, 1).unwrap();
    assert!((unclipped.abs_rel - 9.0 / 4.0).abs() < 1e-12 && unclipped.clip_pred_max.is_none());
    // The clip applies after the alignment: halved predictions, median-aligned, clipped at 3.
    let half: Vec<f64> = g.iter().map(|x| x / 2.0).collect();
    let c = depth_metrics_clipped(&half, &g, DepthAlign::Median, 1, Some(3.0)).unwrap();
    let expect = g.iter().map(|&x| (x.min(3.0) - x).abs() / x).sum::<f64>() / g.len() as f64;
    assert!((c.scale - 2.0).abs() < 1e-12 && (c.abs_rel - expect).abs() < 1e-12, "{c:?}");
    assert_eq!(
        depth_metrics_clipped(&d, &g, DepthAlign::None, 1, Some(0.0)).unwrap_err().to_string(),
        "--clip-pred-max must be positive, got 0"
    );
}
