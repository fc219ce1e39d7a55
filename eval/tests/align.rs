//! Alignment with known answers: Umeyama on exact and noisy correspondences, ICP from the
//! cloud-only initialisation on a synthetic room transformed by a known similarity.

mod common;
use common::*;
use ivggt_eval::align::{centroid_rms_init, icp, umeyama, IcpMethod, IcpParams, Sim3};
use ivggt_eval::knn::Knn;

/// Checks `est ≈ truth` in scale (relative), rotation (degrees) and translation.
fn assert_close(est: &Sim3, truth: &Sim3, ds: f64, dr_deg: f64, dt: f64) {
    let es = (est.scale / truth.scale - 1.0).abs();
    let er = rot_diff_deg(&est.rotation, &truth.rotation);
    let et = dist(&est.translation, &truth.translation);
    assert!(es <= ds, "scale {} vs {} (rel err {es:e} > {ds:e})", est.scale, truth.scale);
    assert!(er <= dr_deg, "rotation differs by {er} deg > {dr_deg}");
    assert!(et <= dt, "translation {:?} vs {:?} ({et} > {dt})", est.translation, truth.translation);
}

#[test]
fn umeyama_recovers_exact_similarity() {
    let mut rng = Rng::new(1);
    let src: Vec<[f64; 3]> = (0..50).map(|_| [rng.range(-1.0, 1.0), rng.range(-2.0, 2.0), rng.range(0.0, 3.0)]).collect();
    let truth = sim3(2.5, [0.3, -1.0, 0.5], 137.0, [1.0, -2.0, 0.25]);
    let dst = truth.apply_all(&src);
    let est = umeyama(&src, &dst, true).unwrap();
    // Exact data: only floating-point rounding remains.
    assert_close(&est, &truth, 1e-12, 1e-9, 1e-11);
    let rigid = umeyama(&src, &sim3(1.0, [0.0, 0.0, 1.0], -60.0, [0.0, 3.0, 0.0]).apply_all(&src), false).unwrap();
    assert_close(&rigid, &sim3(1.0, [0.0, 0.0, 1.0], -60.0, [0.0, 3.0, 0.0]), 0.0, 1e-9, 1e-11);
}

#[test]
fn umeyama_never_returns_a_reflection() {
    // A mirrored copy: the best proper rotation is not the reflection.
    let mut rng = Rng::new(2);
    let src: Vec<[f64; 3]> = (0..30).map(|_| [rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-1.0, 1.0)]).collect();
    let dst: Vec<[f64; 3]> = src.iter().map(|p| [p[0], p[1], -p[2]]).collect();
    let est = umeyama(&src, &dst, true).unwrap();
    let det = mat(&est.rotation).determinant();
    assert!((det - 1.0).abs() < 1e-12, "det {det}");
}

#[test]
fn umeyama_with_noise_on_the_room() {
    // 20k correspondences with isotropic Gaussian noise σ = 1 cm on the targets. The estimate's
    // errors scale like σ / (RMS radius · √N) ≈ 0.01 / (1.5 · 140) ≈ 5e-5 (relative scale,
    // radians); tolerances are ~20x that, translation likewise ~σ/√N·20 ≈ 2e-3.
    let mut rng = Rng::new(3);
    let src = room(0.1, 0.5);
    let truth = sim3(0.37, [1.0, 2.0, -0.5], 33.0, [-4.0, 0.5, 10.0]);
    let dst: Vec<[f64; 3]> = truth
        .apply_all(&src)
        .into_iter()
        .map(|p| p.map(|c| c + 0.01 * rng.normal()))
        .collect();
    let est = umeyama(&src, &dst, true).unwrap();
    assert_close(&est, &truth, 1e-3, 0.06, 2e-3);
}

/// Ground truth: the room sampled on a 5 cm grid. Prediction: the room sampled on a
/// *different* grid (offset by half a cell), with 5 mm Gaussian noise, then mapped by the
/// inverse of a known similarity (scale 1/0.6, 6° rotation, a translation), so that aligning
/// it back must recover `truth`. 6° keeps the identity-rotation start inside ICP's basin for a
/// 0.25 m correspondence gate (the largest start-up displacement is ≈ 2.5 m · sin 6° ≈ 0.26 m).
fn room_case() -> (Vec<[f64; 3]>, Vec<[f64; 3]>, Sim3) {
    let mut rng = Rng::new(4);
    let gt = room(0.05, 0.5);
    let truth = sim3(0.6, [0.2, 1.0, 0.3], 6.0, [0.7, -1.2, 0.4]);
    let inv = truth.inverse();
    let pred: Vec<[f64; 3]> = room(0.05, 0.0)
        .into_iter()
        .map(|p| inv.apply(&p.map(|c| c + 0.005 * rng.normal())))
        .collect();
    (gt, pred, truth)
}

#[test]
fn point_to_plane_icp_with_scale_recovers_room_similarity() {
    let (gt, pred, truth) = room_case();
    let tree = Knn::new(&gt);
    let init = centroid_rms_init(&pred, &gt).unwrap();
    let params = IcpParams { max_dist: 0.25, max_iter: 100, with_scale: true, rel_tol: 1e-9, method: IcpMethod::PointToPlane };
    let r = icp(&pred, &gt, &tree, None, init, &params).unwrap();
    // Point-to-plane is blind to the in-plane grid offset, so only the 5 mm noise limits the
    // estimate: over ~24k points its effect is ~σ/(extent·√N) ≈ 1e-5 rad; the tolerances
    // (0.05°, 0.1 % scale, 3 mm) also absorb the small normal errors at the room's edges.
    assert_close(&r.transform, &truth, 1e-3, 0.05, 3e-3);
    assert!(r.fitness > 0.99, "fitness {}", r.fitness);
}

#[test]
fn point_to_point_icp_with_scale_is_biased_by_sampling_only_up_to_a_cell() {
    let (gt, pred, truth) = room_case();
    let tree = Knn::new(&gt);
    let init = centroid_rms_init(&pred, &gt).unwrap();
    let params = IcpParams { max_dist: 0.25, max_iter: 100, with_scale: true, rel_tol: 1e-9, method: IcpMethod::PointToPoint };
    let r = icp(&pred, &gt, &tree, None, init, &params).unwrap();
    // Nearest neighbours on two grids offset by half a cell snap sideways, a bias of order
    // (cell / room size) = 0.05 / 3 rad ≈ 1°; the bounds check the estimate is in that regime
    // (and far from the 6° start), i.e. that ICP converged rather than stalled.
    assert_close(&r.transform, &truth, 5e-3, 1.5, 0.05);
    assert!(r.fitness > 0.99, "fitness {}", r.fitness);
}

#[test]
fn rigid_icp_refines_small_error_exactly_on_identical_samples() {
    // Same samples on both sides, a small rigid offset: ICP converges to the exact inverse.
    let gt = room(0.1, 0.5);
    let off = sim3(1.0, [0.0, 0.0, 1.0], 2.0, [0.02, -0.03, 0.01]);
    let pred = off.inverse().apply_all(&gt);
    let tree = Knn::new(&gt);
    let p = IcpParams { max_dist: 0.2, max_iter: 50, with_scale: false, rel_tol: 1e-12, method: IcpMethod::PointToPoint };
    let r = icp(&pred, &gt, &tree, None, Sim3::identity(), &p).unwrap();
    assert_close(&r.transform, &off, 0.0, 1e-6, 1e-6);
    assert!(r.inlier_rmse < 1e-6);
}

#[test]
fn degenerate_alignment_inputs() {
    let p = [[1.0, 2.0, 3.0]; 5];
    assert_eq!(umeyama(&p, &p, true).unwrap_err().to_string(), "alignment is undefined: all source points coincide");
    assert_eq!(
        umeyama(&p[..2], &p[..2], true).unwrap_err().to_string(),
        "alignment needs at least 3 point pairs, got 2"
    );
    assert_eq!(
        umeyama(&p[..3], &p[..4], true).unwrap_err().to_string(),
        "alignment needs paired points, got 3 source and 4 target points"
    );
    assert_eq!(
        centroid_rms_init(&p, &room(0.5, 0.5)).unwrap_err().to_string(),
        "cloud alignment is undefined: a cloud has all its points at one place"
    );
}

#[test]
fn knn_survives_many_duplicates() {
    // Depth maps and voxel grids produce many identical coordinates; the tree must cope.
    let mut pts = vec![[1.0, 1.0, 1.0]; 5000];
    pts.extend((0..100).map(|i| [i as f64, 0.0, 0.0]));
    let t = Knn::new(&pts);
    let (i, d) = t.nearest(&[1.0, 1.0, 1.1]);
    assert!(i < 5000 && (d - 0.1).abs() < 1e-12);
    assert_eq!(t.k_nearest(&[50.2, 0.0, 0.0], 2).iter().map(|x| x.0).collect::<Vec<_>>(), vec![5050, 5051]);
}
