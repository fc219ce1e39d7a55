//! Measures global registration (`--align cloud`'s first step) on the box corner, the
//! prediction an independent sample of it (scaled by 1/1.7, turned 143°, 5 mm noise), then the
//! final ICP (`--align cloud`'s defaults):
//! `cargo run --release -p ivggt-eval --example global_timing -- [POINTS]` (default 200000).
//! Prints wall and CPU time and the recovered transform's errors; the figures in
//! eval/README.md come from here.

#[path = "../tests/common/mod.rs"]
mod common;
use common::*;
use ivggt_eval::align::{icp, IcpMethod, IcpParams};
use ivggt_eval::global_reg::global_registration;
use ivggt_eval::knn::Knn;
use ivggt_eval::metrics::cloud_metrics;
use std::time::Instant;

fn cpu_seconds() -> f64 {
    // utime + stime of this process, from /proc (Linux); NaN elsewhere.
    let Ok(s) = std::fs::read_to_string("/proc/self/stat") else { return f64::NAN };
    let f: Vec<&str> = s.rsplit(')').next().unwrap_or("").split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(f64::NAN);
    (ticks(11) + ticks(12)) / 100.0
}

fn main() {
    let n: usize = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(200_000);
    let gt = box_corner(n, 1);
    let mut rng = Rng::new(2);
    let truth = sim3(1.0 / 1.7, random_axis(&mut rng), 143.0, [0.3, -1.0, 2.0]);
    let pred = predict(&box_corner(n, 3), &truth, 0.005, &mut rng);
    let (w0, c0) = (Instant::now(), cpu_seconds());
    let g = global_registration(&pred, &gt, 42).unwrap();
    let (wall, cpu) = (w0.elapsed().as_secs_f64(), cpu_seconds() - c0);
    println!(
        "{n} points each, {} threads: global registration {wall:.2} s wall, {cpu:.2} s CPU; hypothesis {} of {}, score {:.3}; rotation error {:.3}°, scale error {:.2e}",
        rayon::current_num_threads(),
        g.chosen,
        g.hypotheses,
        g.score,
        rot_diff_deg(&g.transform.rotation, &truth.rotation),
        (g.transform.scale / truth.scale - 1.0).abs()
    );
    finish(&pred, &gt, g.transform, &truth);
}

/// The rest of `--align cloud`, for the final figures (not timed).
fn finish(pred: &[[f64; 3]], gt: &[[f64; 3]], init: ivggt_eval::align::Sim3, truth: &ivggt_eval::align::Sim3) {
    let tree = Knn::new(gt);
    let iters: usize = std::env::var("ITERS").ok().and_then(|v| v.parse().ok()).unwrap_or(30);
    let p = IcpParams { max_dist: 0.1, max_iter: iters, with_scale: true, rel_tol: std::env::var("TOL").ok().and_then(|v| v.parse().ok()).unwrap_or(1e-6), method: IcpMethod::PointToPlane };
    let r = icp(pred, gt, &tree, None, init, &p).unwrap();
    let m = cloud_metrics(&r.transform.apply_all(pred), gt, 30);
    let ideal = cloud_metrics(&truth.apply_all(pred), gt, 30);
    println!(
        "after ICP ({} iterations, fitness {:.4}, RMSE {:.5}): rotation error {:.4}°, scale error {:+.2e}; acc {:.5} comp {:.5} (true transform: {:.5} {:.5})",
        r.iterations,
        r.fitness,
        r.inlier_rmse,
        rot_diff_deg(&r.transform.rotation, &truth.rotation),
        r.transform.scale / truth.scale - 1.0,
        m.acc_mean,
        m.comp_mean,
        ideal.acc_mean,
        ideal.comp_mean
    );
}
