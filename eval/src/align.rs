//! Similarity transforms, Umeyama's closed-form Sim(3) fit and ICP that can also refine scale.
//!
//! * [`umeyama`] is Umeyama (1991), "Least-squares estimation of transformation parameters
//!   between two point patterns": centre both sets, SVD of the cross-covariance, a sign fix so
//!   the rotation is proper, scale = trace(D S) / source variance. Upstream uses the same
//!   algorithm (numpy) for the 7-Scenes per-pixel fit and evo's for trajectories.
//! * [`icp`] is point-to-point ICP: each iteration pairs every source point (under the current
//!   transform) with its nearest target point, keeps pairs closer than `max_dist`, and re-solves
//!   the whole transform from the original source points with [`umeyama`] (rigid, or with scale).
//!   It stops after `max_iter` iterations or when both the inlier fraction ("fitness") and the
//!   inlier RMSE change by less than `rel_tol` (relative), which is Open3D's convergence test
//!   (defaults 30 iterations, 1e-6). Upstream's 7-Scenes eval calls Open3D's point-to-point ICP
//!   (rigid); its Long3D eval calls Open3D's point-to-plane ICP (rigid), after a scale guess that
//!   it multiplies by a hard-coded 0.75. Here scale is estimated inside ICP instead, with no fudge
//!   factor; point-to-plane is not implemented.

use crate::error::EvalError;
use crate::knn::Knn;
use nalgebra::{Matrix3, Vector3};
use serde::Serialize;

/// `x ↦ s·R·x + t`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Sim3 {
    pub scale: f64,
    /// Row-major rotation matrix.
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
}

impl Default for Sim3 {
    fn default() -> Self {
        Sim3::identity()
    }
}

impl Sim3 {
    pub fn identity() -> Self {
        Sim3 { scale: 1.0, rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], translation: [0.0; 3] }
    }

    pub fn apply(&self, p: &[f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        let mut o = [0.0; 3];
        for (i, oi) in o.iter_mut().enumerate() {
            *oi = self.scale * (r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2]) + self.translation[i];
        }
        o
    }

    pub fn apply_all(&self, pts: &[[f64; 3]]) -> Vec<[f64; 3]> {
        pts.iter().map(|p| self.apply(p)).collect()
    }

    /// `self ∘ other`: first `other`, then `self`.
    pub fn compose(&self, other: &Sim3) -> Sim3 {
        let ra = mat(&self.rotation);
        let rb = mat(&other.rotation);
        let t = ra * Vector3::from(other.translation) * self.scale + Vector3::from(self.translation);
        Sim3 { scale: self.scale * other.scale, rotation: arr(&(ra * rb)), translation: [t[0], t[1], t[2]] }
    }

    pub fn inverse(&self) -> Sim3 {
        let rt = mat(&self.rotation).transpose();
        let t = -(rt * Vector3::from(self.translation)) / self.scale;
        Sim3 { scale: 1.0 / self.scale, rotation: arr(&rt), translation: [t[0], t[1], t[2]] }
    }

    /// Rotation angle of `R` in degrees.
    pub fn rotation_angle_deg(&self) -> f64 {
        rotation_angle_deg(&self.rotation)
    }
}

pub(crate) fn mat(r: &[[f64; 3]; 3]) -> Matrix3<f64> {
    Matrix3::new(r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2], r[2][0], r[2][1], r[2][2])
}

pub(crate) fn arr(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    [[m[(0, 0)], m[(0, 1)], m[(0, 2)]], [m[(1, 0)], m[(1, 1)], m[(1, 2)]], [m[(2, 0)], m[(2, 1)], m[(2, 2)]]]
}

/// Angle of a rotation matrix, degrees, from its trace (clamped against rounding).
pub fn rotation_angle_deg(r: &[[f64; 3]; 3]) -> f64 {
    let c = ((r[0][0] + r[1][1] + r[2][2] - 1.0) / 2.0).clamp(-1.0, 1.0);
    c.acos().to_degrees()
}

/// Least-squares `T` minimising `Σ |dst_i − T(src_i)|²` over similarities (`with_scale`) or
/// rigid motions. Needs at least 3 pairs and a source set that is not a single point.
pub fn umeyama(src: &[[f64; 3]], dst: &[[f64; 3]], with_scale: bool) -> Result<Sim3, EvalError> {
    if src.len() != dst.len() {
        return Err(EvalError::input(format!(
            "alignment needs paired points, got {} source and {} target points",
            src.len(),
            dst.len()
        )));
    }
    let n = src.len();
    if n < 3 {
        return Err(EvalError::input(format!("alignment needs at least 3 point pairs, got {n}")));
    }
    let nf = n as f64;
    let mut ms = Vector3::zeros();
    let mut md = Vector3::zeros();
    for (s, d) in src.iter().zip(dst) {
        ms += Vector3::from(*s);
        md += Vector3::from(*d);
    }
    ms /= nf;
    md /= nf;
    let mut cov = Matrix3::zeros();
    let mut var_s = 0.0;
    for (s, d) in src.iter().zip(dst) {
        let a = Vector3::from(*s) - ms;
        let b = Vector3::from(*d) - md;
        cov += b * a.transpose();
        var_s += a.norm_squared();
    }
    cov /= nf;
    var_s /= nf;
    if !(var_s > 1e-300) || !var_s.is_finite() {
        return Err(EvalError::input("alignment is undefined: all source points coincide"));
    }
    let svd = cov.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Err(EvalError::input("alignment failed: SVD did not converge"));
    };
    let mut sdiag = Vector3::new(1.0, 1.0, 1.0);
    if u.determinant() * vt.determinant() < 0.0 {
        // nalgebra sorts singular values in descending order: flip the smallest.
        let (imin, _) = svd.singular_values.argmin();
        sdiag[imin] = -1.0;
    }
    let r = u * Matrix3::from_diagonal(&sdiag) * vt;
    let s = if with_scale { svd.singular_values.dot(&sdiag) / var_s } else { 1.0 };
    if !(s > 0.0) || !s.is_finite() {
        return Err(EvalError::input("alignment is degenerate: estimated scale is not positive"));
    }
    let t = md - r * ms * s;
    Ok(Sim3 { scale: s, rotation: arr(&r), translation: [t[0], t[1], t[2]] })
}

/// ICP settings; see the module documentation.
#[derive(Debug, Clone, Copy)]
pub struct IcpParams {
    /// Pairs farther apart than this (in target units) are ignored.
    pub max_dist: f64,
    pub max_iter: usize,
    pub with_scale: bool,
    pub rel_tol: f64,
}

impl Default for IcpParams {
    fn default() -> Self {
        IcpParams { max_dist: 0.1, max_iter: 30, with_scale: false, rel_tol: 1e-6 }
    }
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct IcpResult {
    pub transform: Sim3,
    pub iterations: usize,
    /// Fraction of source points with a target neighbour within `max_dist`.
    pub fitness: f64,
    /// RMS distance over those inlier pairs.
    pub inlier_rmse: f64,
}

fn pairs(src: &[[f64; 3]], tgt: &[[f64; 3]], tree: &Knn, t: &Sim3, max_dist: f64) -> (Vec<[f64; 3]>, Vec<[f64; 3]>, f64, f64) {
    let mut a = Vec::new();
    let mut b = Vec::new();
    let mut se = 0.0;
    for p in src {
        let q = t.apply(p);
        let (i, d) = tree.nearest(&q);
        if d <= max_dist {
            a.push(*p);
            b.push(tgt[i]);
            se += d * d;
        }
    }
    let n = a.len();
    let fitness = n as f64 / src.len().max(1) as f64;
    let rmse = if n > 0 { (se / n as f64).sqrt() } else { 0.0 };
    (a, b, fitness, rmse)
}

/// Refines `init` so that `T(src)` fits `tgt`; `tgt_tree` must index `tgt`.
/// If no pair is within `max_dist` from the start, `init` is returned with fitness 0.
pub fn icp(src: &[[f64; 3]], tgt: &[[f64; 3]], tgt_tree: &Knn, init: Sim3, p: &IcpParams) -> Result<IcpResult, EvalError> {
    let mut t = init;
    let (mut a, mut b, mut fitness, mut rmse) = pairs(src, tgt, tgt_tree, &t, p.max_dist);
    let mut it = 0;
    while it < p.max_iter && a.len() >= 3 {
        let next = match umeyama(&a, &b, p.with_scale) {
            Ok(n) => n,
            Err(_) => break, // degenerate inlier set: keep the last good transform
        };
        it += 1;
        let (na, nb, nf, nr) = pairs(src, tgt, tgt_tree, &next, p.max_dist);
        if nf == 0.0 {
            break;
        }
        t = next;
        let df = (nf - fitness).abs() / nf.max(1e-300);
        let dr = (nr - rmse).abs() / nr.max(1e-300);
        a = na;
        b = nb;
        fitness = nf;
        rmse = nr;
        if df < p.rel_tol && dr < p.rel_tol {
            break;
        }
    }
    Ok(IcpResult { transform: t, iterations: it, fitness, inlier_rmse: rmse })
}

/// Centroid and RMS-radius initialisation for cloud-only alignment: translates the source
/// centroid onto the target centroid and scales the source RMS radius to the target's, with
/// identity rotation (upstream's Long3D initial guess without its 0.75 factor). The source
/// must already be roughly oriented like the target (see `--init-transform`).
pub fn centroid_rms_init(src: &[[f64; 3]], tgt: &[[f64; 3]]) -> Result<Sim3, EvalError> {
    let (cs, rs) = centroid_rms(src);
    let (ct, rt) = centroid_rms(tgt);
    if !(rs > 0.0) || !(rt > 0.0) {
        return Err(EvalError::input("cloud alignment is undefined: a cloud has all its points at one place"));
    }
    let s = rt / rs;
    Ok(Sim3 {
        scale: s,
        rotation: Sim3::identity().rotation,
        translation: [ct[0] - s * cs[0], ct[1] - s * cs[1], ct[2] - s * cs[2]],
    })
}

/// Centroid and RMS distance to it.
pub fn centroid_rms(p: &[[f64; 3]]) -> ([f64; 3], f64) {
    let n = p.len().max(1) as f64;
    let mut c = [0.0; 3];
    for q in p {
        for k in 0..3 {
            c[k] += q[k];
        }
    }
    for v in &mut c {
        *v /= n;
    }
    let ss: f64 = p.iter().map(|q| (0..3).map(|k| (q[k] - c[k]).powi(2)).sum::<f64>()).sum();
    (c, (ss / n).sqrt())
}
