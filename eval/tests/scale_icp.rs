//! Scale-refining ICP must not collapse: on the box corner, already oriented, ICP that
//! refines scale (either error metric) recovers the true scale instead of shrinking the
//! prediction into a corner of the ground truth (the issue measured scale 0.233 for 0.588).

mod common;
use common::*;
use ivggt_eval::align::{centroid_rms_init, icp, IcpMethod, IcpParams};
use ivggt_eval::knn::Knn;
use ivggt_eval::metrics::cloud_metrics;

fn oriented_box_case(angle_deg: f64) -> (Vec<[f64; 3]>, Vec<[f64; 3]>, ivggt_eval::align::Sim3) {
    let gt = box_corner(12_000, 11);
    // The prediction: scaled by 1.7, turned, shifted; `truth` maps it back.
    let truth = sim3(1.0 / 1.7, [0.0, 0.0, 1.0], angle_deg, [0.4, -0.3, 0.2]);
    let pred = predict(&gt, &truth, 0.005, &mut Rng::new(12));
    (gt, pred, truth)
}

fn check(method: IcpMethod, angle_deg: f64) {
    let (gt, pred, truth) = oriented_box_case(angle_deg);
    let tree = Knn::new(&gt);
    let init = centroid_rms_init(&pred, &gt).unwrap();
    let p = IcpParams { max_dist: 0.1, max_iter: 60, with_scale: true, rel_tol: 1e-6, method };
    let r = icp(&pred, &gt, &tree, None, init, &p).unwrap();
    let t = r.transform;
    let es = (t.scale / truth.scale - 1.0).abs();
    let er = rot_diff_deg(&t.rotation, &truth.rotation);
    let m = cloud_metrics(&t.apply_all(&pred), &gt, 30);
    // The noise floor: the metrics under the true transform (5 mm noise, 12k points).
    let ideal = cloud_metrics(&truth.apply_all(&pred), &gt, 30);
    assert!(es < 5e-3, "{method:?} at {angle_deg}°: scale {} vs {} ({es:e})", t.scale, truth.scale);
    assert!(er < 0.5, "{method:?} at {angle_deg}°: rotation off by {er}°");
    assert!(
        m.acc_mean < 1.02 * ideal.acc_mean && m.comp_mean < 1.02 * ideal.comp_mean,
        "{method:?} at {angle_deg}°: acc {} comp {} (noise floor {} {})",
        m.acc_mean,
        m.comp_mean,
        ideal.acc_mean,
        ideal.comp_mean
    );
    eprintln!("{method:?} {angle_deg}°: scale err {es:.1e}, rot err {er:.3}°, acc {:.5} comp {:.5} (floor {:.5} {:.5})", m.acc_mean, m.comp_mean, ideal.acc_mean, ideal.comp_mean);
}

#[test]
fn point_to_plane_with_scale_does_not_collapse_on_the_box_corner() {
    check(IcpMethod::PointToPlane, 0.0);
}

#[test]
fn point_to_point_with_scale_recovers_the_box_corner() {
    check(IcpMethod::PointToPoint, 0.0);
}
