//! Robustness sweep of cloud-only alignment (global registration + scale-refining
//! point-to-plane ICP, `--align cloud`'s defaults): random axes, angles uniform in [0, π],
//! scales log-uniform in [0.2, 5], on the box corner and the room.
//! `cargo run --release -p ivggt-eval --example global_sweep -- [CASES]` (default 30 per scene).

#[path = "../tests/common/mod.rs"]
mod common;
use common::*;
use ivggt_eval::align::{icp, IcpMethod, IcpParams};
use ivggt_eval::global_reg::global_registration;
use ivggt_eval::knn::Knn;

fn main() {
    let cases: usize = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(30);
    for scene in ["box", "room"] {
        let gt = if scene == "box" { box_corner(12_000, 5) } else { room(0.06, 0.5) };
        let tree = Knn::new(&gt);
        let normals = ivggt_eval::normals::estimate_normals(&gt, &tree, 30);
        let mut rng = Rng::new(6);
        let (mut worst_r, mut worst_s, mut fails) = (0.0f64, 0.0f64, 0);
        for _ in 0..cases {
            let deg = rng.range(0.0, 180.0);
            let scale = (rng.range(0.2f64.ln(), 5.0f64.ln())).exp();
            let truth = sim3(scale, random_axis(&mut rng), deg, [rng.range(-2.0, 2.0), rng.range(-2.0, 2.0), rng.range(-2.0, 2.0)]);
            let src = if scene == "box" { gt.clone() } else { room(0.06, 0.0) };
            let pred = predict(&src, &truth, 0.005, &mut rng);
            let g = global_registration(&pred, &gt, 42).unwrap();
            let p = IcpParams { max_dist: 0.1, max_iter: 30, with_scale: true, rel_tol: 1e-6, method: IcpMethod::PointToPlane };
            let t = icp(&pred, &gt, &tree, Some(&normals), g.transform, &p).unwrap().transform;
            let er = rot_diff_deg(&t.rotation, &truth.rotation);
            let es = (t.scale / truth.scale - 1.0).abs();
            if er > 0.5 || es > 5e-3 {
                fails += 1;
                println!("  {scene}: FAIL at {deg:.1}° x{scale:.3}: rotation error {er:.3}°, scale error {es:.2e}");
            }
            worst_r = worst_r.max(er);
            worst_s = worst_s.max(es);
        }
        println!("{scene}: {cases} cases, {fails} outside 0.5° / 0.5 %; worst rotation error {worst_r:.4}°, worst scale error {worst_s:.2e}");
    }
}
