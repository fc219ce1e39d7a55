//! ATE / RPE on synthetic trajectories with closed-form answers, TUM parsing, errors.
#![allow(clippy::needless_range_loop, clippy::manual_is_multiple_of)]

mod common;
use common::*;
use ivggt_eval::align::Sim3;
use ivggt_eval::pose::{pose_from_extrinsic, pose_metrics, read_tum, Pose};
use nalgebra::{Rotation3, UnitQuaternion, Vector3};

fn rz(deg: f64) -> [[f64; 3]; 3] {
    let m = Rotation3::from_axis_angle(&Vector3::z_axis(), deg.to_radians());
    let m = m.matrix();
    [[m[(0, 0)], m[(0, 1)], m[(0, 2)]], [m[(1, 0)], m[(1, 1)], m[(1, 2)]], [m[(2, 0)], m[(2, 1)], m[(2, 2)]]]
}

fn mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let m = mat(a) * mat(b);
    [[m[(0, 0)], m[(0, 1)], m[(0, 2)]], [m[(1, 0)], m[(1, 1)], m[(1, 2)]], [m[(2, 0)], m[(2, 1)], m[(2, 2)]]]
}

/// Camera centres on a circle of radius 2 (z = 1), yaw following the circle.
fn circle(n: usize) -> Vec<Pose> {
    (0..n)
        .map(|i| {
            let a = i as f64 * 360.0 / n as f64;
            let r = a.to_radians();
            Pose { r: rz(a + 90.0), t: [2.0 * r.cos(), 2.0 * r.sin(), 1.0] }
        })
        .collect()
}

/// The prediction expressed in another world frame: `P'_i = S⁻¹ ∘ P_i`.
fn to_other_frame(p: &[Pose], s: &Sim3) -> Vec<Pose> {
    let inv = s.inverse();
    p.iter().map(|q| Pose { r: mul(&inv.rotation, &q.r), t: inv.apply(&q.t) }).collect()
}

#[test]
fn exact_trajectory_in_another_frame_has_zero_error() {
    let gt = circle(20);
    let s = sim3(0.3, [1.0, 0.5, -0.2], 75.0, [4.0, -1.0, 2.0]);
    let m = pose_metrics(&to_other_frame(&gt, &s), &gt, "pred", "gt").unwrap();
    assert!(m.ate < 1e-9 && m.rpe_trans < 1e-9 && m.rpe_rot < 1e-6, "{m:?}");
    assert!((m.alignment.scale - 0.3).abs() < 1e-9);
    assert!(rot_diff_deg(&m.alignment.rotation, &s.rotation) < 1e-7);
}

#[test]
fn ate_with_noise_orthogonal_to_the_trajectory_has_closed_form() {
    // Centre noise n_i whose every coordinate column is orthogonal to 1, c_x, c_y, c_z over the
    // frames. Then the cross-covariance of (pred, gt) equals gt's own covariance, so the fitted
    // rotation is the identity, the fitted scale is s = var_c / (var_c + var_n), the
    // translation puts centroids together, and ATE² = (1 − s)²·var_c + s²·var_n exactly.
    let n = 40;
    let mut gt = circle(n);
    for (i, p) in gt.iter_mut().enumerate() {
        p.t[2] = 1.0 + 0.3 * (i as f64 * 0.7).sin(); // not planar, so c_z is informative
    }
    let mut rng = Rng::new(9);
    let basis: Vec<Vec<f64>> = {
        let mut b: Vec<Vec<f64>> = vec![vec![1.0; n], (0..n).map(|i| gt[i].t[0]).collect(), (0..n).map(|i| gt[i].t[1]).collect(), (0..n).map(|i| gt[i].t[2]).collect()];
        // Gram–Schmidt.
        for k in 0..b.len() {
            for j in 0..k {
                let d: f64 = (0..n).map(|i| b[k][i] * b[j][i]).sum();
                for i in 0..n {
                    b[k][i] -= d * b[j][i];
                }
            }
            let norm = (0..n).map(|i| b[k][i] * b[k][i]).sum::<f64>().sqrt();
            for i in 0..n {
                b[k][i] /= norm;
            }
        }
        b
    };
    let mut noise = vec![[0.0; 3]; n];
    for c in 0..3 {
        let mut col: Vec<f64> = (0..n).map(|_| 0.05 * rng.normal()).collect();
        for b in &basis {
            let d: f64 = (0..n).map(|i| col[i] * b[i]).sum();
            for i in 0..n {
                col[i] -= d * b[i];
            }
        }
        for i in 0..n {
            noise[i][c] = col[i];
        }
    }
    let pred: Vec<Pose> = gt.iter().zip(&noise).map(|(p, e)| Pose { r: p.r, t: [0, 1, 2].map(|k| p.t[k] + e[k]) }).collect();
    let cbar = [0, 1, 2].map(|k| gt.iter().map(|p| p.t[k]).sum::<f64>() / n as f64);
    let var_c = gt.iter().map(|p| (0..3).map(|k| (p.t[k] - cbar[k]).powi(2)).sum::<f64>()).sum::<f64>() / n as f64;
    let var_n = noise.iter().map(|e| e.iter().map(|x| x * x).sum::<f64>()).sum::<f64>() / n as f64;
    let s = var_c / (var_c + var_n);
    let want = ((1.0 - s).powi(2) * var_c + s * s * var_n).sqrt();

    let other = sim3(2.0, [0.0, 1.0, 1.0], -40.0, [0.5, 0.5, -3.0]);
    let m = pose_metrics(&to_other_frame(&pred, &other), &gt, "pred", "gt").unwrap();
    assert!((m.ate - want).abs() < 1e-9, "ate {} vs {want}", m.ate);
    assert!(m.ate > 0.02, "the noise must matter: {}", m.ate);
}

#[test]
fn rpe_with_known_rotation_errors_has_closed_form() {
    // Same centres as ground truth, orientations perturbed by yaw θ_i (about the axis the
    // ground-truth yaws are about, so everything commutes). Then the relative rotation error
    // is |θ_{i+1} − θ_i| and the relative translation error is 2·sin(|θ_i|/2)·|Δc_i|.
    let n = 25;
    let gt = circle(n);
    let theta: Vec<f64> = (0..n).map(|i| 0.5 + 1.5 * ((i * 7) % 5) as f64 - 2.0).collect();
    let pred: Vec<Pose> = gt.iter().zip(&theta).map(|(p, &t)| Pose { r: mul(&p.r, &rz(t)), t: p.t }).collect();
    let mut sr = 0.0;
    let mut st = 0.0;
    for i in 0..n - 1 {
        sr += (theta[i + 1] - theta[i]).powi(2);
        st += (2.0 * (theta[i].abs().to_radians() / 2.0).sin() * dist(&gt[i + 1].t, &gt[i].t)).powi(2);
    }
    let want_rot = (sr / (n - 1) as f64).sqrt();
    let want_trans = (st / (n - 1) as f64).sqrt();
    let other = sim3(0.5, [1.0, -1.0, 0.0], 120.0, [3.0, 0.0, 1.0]);
    let m = pose_metrics(&to_other_frame(&pred, &other), &gt, "pred", "gt").unwrap();
    assert!((m.rpe_rot - want_rot).abs() < 1e-6, "rot {} vs {want_rot}", m.rpe_rot);
    assert!((m.rpe_trans - want_trans).abs() < 1e-9, "trans {} vs {want_trans}", m.rpe_trans);
    assert!(m.ate < 1e-9, "centres are exact: ate {}", m.ate);
}

#[test]
fn tum_and_extrinsic_conventions() {
    let d = tmpdir("tum");
    let p = d.join("traj.txt");
    let gt = circle(5);
    let mut text = String::from("# timestamp tx ty tz qx qy qz qw\n\n");
    for (i, q) in gt.iter().enumerate() {
        let uq = UnitQuaternion::from_matrix(&mat(&q.r));
        let c = uq.coords; // (x, y, z, w)
        text.push_str(&format!("{}.5 {} {} {} {} {} {} {}\n", i, q.t[0], q.t[1], q.t[2], c[0], c[1], c[2], c[3]));
    }
    std::fs::write(&p, text).unwrap();
    let read = read_tum(&p).unwrap();
    assert_eq!(read.len(), 5);
    for (a, b) in read.iter().zip(&gt) {
        assert!(rot_diff_deg(&a.r, &b.r) < 1e-9 && dist(&a.t, &b.t) < 1e-12);
    }
    // cameras.jsonl stores camera-from-world; its inverse is the world-from-camera pose.
    let q = &gt[2];
    let rt = mat(&q.r).transpose();
    let t = -(rt * Vector3::from(q.t));
    let e = [[rt[(0, 0)], rt[(0, 1)], rt[(0, 2)], t[0]], [rt[(1, 0)], rt[(1, 1)], rt[(1, 2)], t[1]], [rt[(2, 0)], rt[(2, 1)], rt[(2, 2)], t[2]]];
    let back = pose_from_extrinsic(&e);
    assert!(rot_diff_deg(&back.r, &q.r) < 1e-9 && dist(&back.t, &q.t) < 1e-12);

    std::fs::write(&p, "0 1 2 3 0 0 0 1\n1 1 2 3 0 0 0\n").unwrap();
    assert_eq!(
        read_tum(&p).unwrap_err().to_string(),
        format!("{}: line 2: expected 8 values (timestamp tx ty tz qx qy qz qw), got 7", p.display())
    );
    std::fs::write(&p, "0 1 2 3 0 0 0 0\n").unwrap();
    assert_eq!(read_tum(&p).unwrap_err().to_string(), format!("{}: line 1: quaternion has zero length", p.display()));
    std::fs::write(&p, "# nothing\n").unwrap();
    assert_eq!(read_tum(&p).unwrap_err().to_string(), format!("{}: trajectory has no poses", p.display()));
}

#[test]
fn pose_errors() {
    let gt = circle(6);
    assert_eq!(
        pose_metrics(&gt[..5], &gt, "run/cameras.jsonl", "traj.txt").unwrap_err().to_string(),
        "frame count mismatch: run/cameras.jsonl has 5 poses but traj.txt has 6"
    );
    assert_eq!(
        pose_metrics(&gt[..2], &gt[..2], "a", "b").unwrap_err().to_string(),
        "pose evaluation needs at least 3 frames, got 2"
    );
    let still = vec![gt[0]; 4];
    assert_eq!(
        pose_metrics(&still, &gt[..4], "a", "b").unwrap_err().to_string(),
        "pose evaluation: alignment is undefined: all source points coincide (predicted camera centres)"
    );
}

#[test]
fn extrinsics_taken_as_poses_give_large_errors() {
    // Upstream's `pose_evaluation/launch.py` hands the predicted camera-from-world extrinsics
    // to evo as if they were world-from-camera poses. On an exact prediction (in another world
    // frame, so only the Sim(3) alignment is needed) our inversion gives zero error; taking the
    // extrinsics as poses does not, by a large margin.
    let mut gt = circle(30);
    for (i, p) in gt.iter_mut().enumerate() {
        p.t[2] = 1.0 + 0.3 * (i as f64 * 0.7).sin();
    }
    let pred = to_other_frame(&gt, &sim3(0.3, [1.0, 0.5, -0.2], 75.0, [4.0, -1.0, 2.0]));
    let extrinsics: Vec<[[f64; 4]; 3]> = pred
        .iter()
        .map(|q| {
            let rt = mat(&q.r).transpose();
            let t = -(rt * Vector3::from(q.t));
            [0, 1, 2].map(|i| [rt[(i, 0)], rt[(i, 1)], rt[(i, 2)], t[i]])
        })
        .collect();
    let ours: Vec<Pose> = extrinsics.iter().map(pose_from_extrinsic).collect();
    let m = pose_metrics(&ours, &gt, "pred", "gt").unwrap();
    assert!(m.ate < 1e-9 && m.rpe_trans < 1e-9, "{m:?}");
    let as_poses: Vec<Pose> = extrinsics
        .iter()
        .map(|e| Pose { r: [0, 1, 2].map(|i| [e[i][0], e[i][1], e[i][2]]), t: [e[0][3], e[1][3], e[2][3]] })
        .collect();
    let w = pose_metrics(&as_poses, &gt, "pred", "gt").unwrap();
    eprintln!("extrinsics as poses: ATE {:.4}, RPE {:.4} / {:.3}° (trajectory radius 2)", w.ate, w.rpe_trans, w.rpe_rot);
    // Observed: ATE 0.108 (the Sim(3) fit shrinks the scrambled centres, scale 0.15), RPE
    // 0.73 / 19.2°, for a circle of radius 2 that ours reproduces to 1e-9.
    assert!(w.ate > 0.05 && w.rpe_trans > 0.3 && w.rpe_rot > 5.0, "{w:?}");
}
