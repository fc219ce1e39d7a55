//! Camera-pose metrics as upstream's `pose_evaluation/evo_utils.py::eval_metrics` computes them
//! with evo:
//! * the predicted trajectory is aligned to the ground truth by Umeyama Sim(3) on camera centres
//!   (`align=True, correct_scale=True`): centres become `s·R·c + t`, orientations `R·R_i`;
//! * ATE: RMSE of the camera-centre differences after alignment (evo APE, translation part);
//! * RPE: for consecutive frames (`delta = 1` frame), `E = (Q_i⁻¹ Q_{i+1})⁻¹ (P_i⁻¹ P_{i+1})` with
//!   `Q` ground truth and `P` aligned prediction; `rpe_trans` is the RMSE of |translation(E)|,
//!   `rpe_rot` the RMSE of the rotation angle of E in degrees (evo RPE, translation part and
//!   rotation angle in degrees).
//!
//! Poses are world-from-camera. Frames are paired by order (upstream overwrites predicted
//! timestamps with the ground truth's when counts match); different counts are an error.

use crate::align::{arr, mat, rotation_angle_deg, umeyama, Sim3};
use crate::error::{read_bytes, EvalError};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::Serialize;
use std::path::Path;

/// A rigid world-from-camera pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub r: [[f64; 3]; 3],
    pub t: [f64; 3],
}

impl Pose {
    fn inv(&self) -> Pose {
        let rt = mat(&self.r).transpose();
        let t = -(rt * Vector3::from(self.t));
        Pose { r: arr(&rt), t: [t[0], t[1], t[2]] }
    }
    fn mul(&self, o: &Pose) -> Pose {
        let ra = mat(&self.r);
        let t = ra * Vector3::from(o.t) + Vector3::from(self.t);
        Pose { r: arr(&(ra * mat(&o.r))), t: [t[0], t[1], t[2]] }
    }
}

/// Rotation matrix of a quaternion `(qx, qy, qz, qw)`, normalised; `None` if it has no length.
pub fn quat_to_matrix(qx: f64, qy: f64, qz: f64, qw: f64) -> Option<[[f64; 3]; 3]> {
    let q = Quaternion::new(qw, qx, qy, qz);
    let n = q.norm();
    if !(n > 1e-12) || !n.is_finite() {
        return None;
    }
    Some(arr(&UnitQuaternion::from_quaternion(q).to_rotation_matrix().into_inner()))
}

/// Reads a TUM trajectory: `timestamp tx ty tz qx qy qz qw` per line, `#` comments allowed.
pub fn read_tum(path: &Path) -> Result<Vec<Pose>, EvalError> {
    let bytes = read_bytes(path)?;
    let text = String::from_utf8_lossy(&bytes);
    let mut out = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let v: Vec<f64> = l
            .split(|c: char| c.is_whitespace() || c == ',')
            .filter(|t| !t.is_empty())
            .map(|t| t.parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| EvalError::format(path, format!("line {}: not all values are numbers", ln + 1)))?;
        if v.len() != 8 {
            return Err(EvalError::format(
                path,
                format!("line {}: expected 8 values (timestamp tx ty tz qx qy qz qw), got {}", ln + 1, v.len()),
            ));
        }
        if !v.iter().all(|x| x.is_finite()) {
            return Err(EvalError::format(path, format!("line {}: non-finite value", ln + 1)));
        }
        let r = quat_to_matrix(v[4], v[5], v[6], v[7])
            .ok_or_else(|| EvalError::format(path, format!("line {}: quaternion has zero length", ln + 1)))?;
        out.push(Pose { r, t: [v[1], v[2], v[3]] });
    }
    if out.is_empty() {
        return Err(EvalError::format(path, "trajectory has no poses"));
    }
    Ok(out)
}

/// World-from-camera pose from a camera-from-world `[R | t]`, as in `cameras.jsonl`.
pub fn pose_from_extrinsic(e: &[[f64; 4]; 3]) -> Pose {
    let cfw = Pose { r: [[e[0][0], e[0][1], e[0][2]], [e[1][0], e[1][1], e[1][2]], [e[2][0], e[2][1], e[2][2]]], t: [e[0][3], e[1][3], e[2][3]] };
    cfw.inv()
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PoseMetrics {
    pub ate: f64,
    pub rpe_trans: f64,
    pub rpe_rot: f64,
    pub frames: usize,
    pub alignment: Sim3,
}

/// ATE and RPE of `pred` against `gt` (see the module documentation).
pub fn pose_metrics(pred: &[Pose], gt: &[Pose], pred_name: &str, gt_name: &str) -> Result<PoseMetrics, EvalError> {
    if pred.len() != gt.len() {
        return Err(EvalError::input(format!(
            "frame count mismatch: {pred_name} has {} poses but {gt_name} has {}",
            pred.len(),
            gt.len()
        )));
    }
    if pred.len() < 3 {
        return Err(EvalError::input(format!("pose evaluation needs at least 3 frames, got {}", pred.len())));
    }
    let pc: Vec<[f64; 3]> = pred.iter().map(|p| p.t).collect();
    let gc: Vec<[f64; 3]> = gt.iter().map(|p| p.t).collect();
    let sim = umeyama(&pc, &gc, true).map_err(|e| EvalError::input(format!("pose evaluation: {e} (predicted camera centres)")))?;
    let ra = mat(&sim.rotation);
    let aligned: Vec<Pose> = pred
        .iter()
        .map(|p| Pose { r: arr(&(ra * mat(&p.r))), t: sim.apply(&p.t) })
        .collect();
    let n = pred.len() as f64;
    let ate = (aligned.iter().zip(gt).map(|(a, g)| dist2(&a.t, &g.t)).sum::<f64>() / n).sqrt();
    let (mut st, mut sr) = (0.0, 0.0);
    for i in 0..pred.len() - 1 {
        let rq = gt[i].inv().mul(&gt[i + 1]);
        let rp = aligned[i].inv().mul(&aligned[i + 1]);
        let e = rq.inv().mul(&rp);
        st += e.t.iter().map(|x| x * x).sum::<f64>();
        sr += rotation_angle_deg(&e.r).powi(2);
    }
    let m = (pred.len() - 1) as f64;
    Ok(PoseMetrics { ate, rpe_trans: (st / m).sqrt(), rpe_rot: (sr / m).sqrt(), frames: pred.len(), alignment: sim })
}

fn dist2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum()
}

