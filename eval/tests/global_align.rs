//! Cloud-only alignment from any pose: global registration, then scale-refining ICP, recovers
//! the similarity between a prediction and its ground truth at rotations from 0 to π about
//! random axes and scales from 0.2 to 5, and scores accuracy / completeness at the noise floor.

mod common;
use common::*;
use ivggt_eval::align::{icp, IcpMethod, IcpParams, Sim3};
use ivggt_eval::global_reg::global_registration;
use ivggt_eval::knn::Knn;
use ivggt_eval::metrics::cloud_metrics;

/// Rotation angles (degrees, 0 to 180) and scales (0.2 to 5, log-spaced), one case each, with a
/// random axis and translation per case.
const CASES: [(f64, f64); 6] = [(0.0, 1.0), (5.7, 0.2), (22.9, 5.0), (90.0, 0.45), (143.2, 2.2), (180.0, 1.7)];

struct Outcome {
    rot_err_deg: f64,
    scale_err: f64,
    acc: f64,
    comp: f64,
    acc_floor: f64,
    comp_floor: f64,
}

/// `truth` maps the prediction onto the ground truth; aligns with the CLI's defaults for
/// `--align cloud` (0.1 m gate, 30 iterations, point-to-plane with scale) after global registration.
fn align(gt: &[[f64; 3]], pred: &[[f64; 3]], truth: &Sim3, method: IcpMethod) -> Outcome {
    let g = global_registration(pred, gt, 42).unwrap();
    let tree = Knn::new(gt);
    let p = IcpParams { max_dist: 0.1, max_iter: 30, with_scale: true, rel_tol: 1e-6, method };
    let r = icp(pred, gt, &tree, None, g.transform, &p).unwrap();
    let t = r.transform;
    let m = cloud_metrics(&t.apply_all(pred), gt, 30);
    let ideal = cloud_metrics(&truth.apply_all(pred), gt, 30);
    Outcome {
        rot_err_deg: rot_diff_deg(&t.rotation, &truth.rotation),
        scale_err: (t.scale / truth.scale - 1.0).abs(),
        acc: m.acc_mean,
        comp: m.comp_mean,
        acc_floor: ideal.acc_mean,
        comp_floor: ideal.comp_mean,
    }
}

fn check(scene: &str, o: &Outcome, case: (f64, f64)) {
    eprintln!(
        "{scene} {:>5.1}° x{:<4}: rot err {:.4}°, scale err {:.1e}, acc {:.5} comp {:.5} (floor {:.5} {:.5})",
        case.0, case.1, o.rot_err_deg, o.scale_err, o.acc, o.comp, o.acc_floor, o.comp_floor
    );
    assert!(o.rot_err_deg < 0.5, "{scene} {case:?}: rotation off by {}°", o.rot_err_deg);
    assert!(o.scale_err < 5e-3, "{scene} {case:?}: scale off by {:e}", o.scale_err);
    assert!(
        o.acc < 1.05 * o.acc_floor && o.comp < 1.05 * o.comp_floor,
        "{scene} {case:?}: acc {} comp {} above the noise floor {} {}",
        o.acc,
        o.comp,
        o.acc_floor,
        o.comp_floor
    );
}

fn case_truth(rng: &mut Rng, (deg, scale): (f64, f64)) -> Sim3 {
    let axis = random_axis(rng);
    let t = [rng.range(-2.0, 2.0), rng.range(-2.0, 2.0), rng.range(-2.0, 2.0)];
    // `truth` undoes the prediction's scale `1/scale`.
    sim3(scale, axis, deg, t)
}

#[test]
fn box_corner_from_any_pose() {
    let gt = box_corner(8_000, 21);
    let mut rng = Rng::new(22);
    for case in CASES {
        let truth = case_truth(&mut rng, case);
        let pred = predict(&gt, &truth, 0.005, &mut rng);
        check("box", &align(&gt, &pred, &truth, IcpMethod::PointToPlane), case);
    }
}

#[test]
fn room_from_any_pose_with_different_sampling() {
    // Ground truth and prediction sample the room on grids offset by half a cell.
    let gt = room(0.08, 0.5);
    let mut rng = Rng::new(23);
    for case in CASES {
        let truth = case_truth(&mut rng, case);
        let pred = predict(&room(0.08, 0.0), &truth, 0.005, &mut rng);
        check("room", &align(&gt, &pred, &truth, IcpMethod::PointToPlane), case);
    }
}

#[test]
fn point_to_point_from_any_pose() {
    let gt = box_corner(6_000, 24);
    let mut rng = Rng::new(25);
    for case in [(60.0, 3.0), (170.0, 0.3)] {
        let truth = case_truth(&mut rng, case);
        let pred = predict(&gt, &truth, 0.005, &mut rng);
        check("box p2p", &align(&gt, &pred, &truth, IcpMethod::PointToPoint), case);
    }
}

#[test]
fn global_registration_is_deterministic() {
    let gt = box_corner(5_000, 26);
    let mut rng = Rng::new(27);
    let truth = case_truth(&mut rng, (120.0, 2.0));
    let pred = predict(&gt, &truth, 0.005, &mut rng);
    let a = global_registration(&pred, &gt, 42).unwrap();
    let b = global_registration(&pred, &gt, 42).unwrap();
    assert_eq!(a.transform, b.transform);
    assert_eq!((a.chosen, a.hypotheses), (b.chosen, 25));
    assert!(a.score > 0.9 && a.score <= 1.0, "score {}", a.score);
}

#[test]
fn global_registration_rejects_a_cloud_at_one_point() {
    let e = global_registration(&[[1.0, 2.0, 3.0]; 4], &box_corner(100, 1), 42).unwrap_err();
    assert_eq!(e.to_string(), "cloud alignment is undefined: a cloud has all its points at one place");
}

#[test]
fn ivggt_eval_with_only_two_clouds_reports_the_transform_it_found() {
    // The experiment, with default options: box corner, prediction scaled by 1.7,
    // turned 2.5 rad about an oblique axis, shifted, 5 mm noise (the issue measured acc 0.015,
    // comp 1.36 on it with the former centroid start and collapsing ICP).
    use ivggt_eval::cli::{run, AlignMode, EvalArgs};
    let dir = tmpdir("global-cli");
    let gt = f32ify(&box_corner(10_000, 31));
    let truth = sim3(1.0 / 1.7, [1.0, 2.0, 3.0], 2.5f64.to_degrees(), [0.5, -0.2, 1.0]);
    let pred = f32ify(&predict(&gt, &truth, 0.005, &mut Rng::new(32)));
    let (gp, pp, json) = (dir.join("gt.ply"), dir.join("pred.ply"), dir.join("m.json"));
    write(&gp, &ply_bytes(&gt, "binary_little_endian", None));
    write(&pp, &ply_bytes(&pred, "binary_little_endian", None));
    let mut a = EvalArgs::new(&pp, &json);
    a.gt_cloud = Some(gp);
    let rep = run(&a).unwrap();
    let c = rep.cloud.as_ref().unwrap();
    assert_eq!(c.align_mode, AlignMode::Cloud);
    let ideal = cloud_metrics(&truth.apply_all(&pred), &gt, 30);
    let (acc, comp) = (rep.acc_mean.unwrap(), rep.comp_mean.unwrap());
    eprintln!("cli: acc {acc:.5} comp {comp:.5} (floor {:.5} {:.5}), scale {}, angle {}°", ideal.acc_mean, ideal.comp_mean, c.alignment.scale, c.alignment_angle_deg);
    assert!(acc < 1.05 * ideal.acc_mean && comp < 1.05 * ideal.comp_mean, "acc {acc} comp {comp}");
    assert!(rot_diff_deg(&c.alignment.rotation, &truth.rotation) < 0.5);
    assert!((c.alignment.scale * 1.7 - 1.0).abs() < 5e-3, "scale {}", c.alignment.scale);
    // The JSON names the transform (scale, angle, translation), the global registration and
    // the ICP's fitness and RMSE.
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let cl = &v["cloud"];
    assert!((cl["alignment_angle_deg"].as_f64().unwrap() - 2.5f64.to_degrees()).abs() < 0.5, "{}", cl["alignment_angle_deg"]);
    assert!((cl["alignment"]["scale"].as_f64().unwrap() * 1.7 - 1.0).abs() < 5e-3);
    assert_eq!(cl["alignment"]["translation"].as_array().unwrap().len(), 3);
    assert_eq!(cl["global_registration"]["hypotheses"], 25);
    assert!(cl["global_registration"]["score"].as_f64().unwrap() > 0.5);
    assert!(cl["icp"]["fitness"].as_f64().unwrap() > 0.99, "{}", cl["icp"]);
    assert!(cl["icp"]["target_fitness"].as_f64().unwrap() > 0.99, "{}", cl["icp"]);
    assert!(cl["icp"]["inlier_rmse"].as_f64().unwrap() < 0.012, "{}", cl["icp"]);
}
