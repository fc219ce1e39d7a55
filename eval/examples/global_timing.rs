//! Measures global registration (`--align cloud`'s first step) on the box corner:
//! `cargo run --release -p ivggt-eval --example global_timing -- [POINTS]` (default 200000).
//! Prints wall and CPU time and the recovered transform's errors; the figures in
//! eval/README.md come from here.

#[path = "../tests/common/mod.rs"]
mod common;
use common::*;
use ivggt_eval::global_reg::global_registration;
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
    let pred = predict(&gt, &truth, 0.005, &mut rng);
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
}
