//! Similarity transforms, Umeyama's closed-form Sim(3) fit and ICP that can also refine scale.
//!
//! * [`umeyama`] is Umeyama (1991), "Least-squares estimation of transformation parameters
//!   between two point patterns": centre both sets, SVD of the cross-covariance, a sign fix so
//!   the rotation is proper, scale = trace(D S) / source variance. Upstream uses the same
//!   algorithm (numpy) for the 7-Scenes per-pixel fit and evo's for trajectories.
//! * [`icp`] pairs every source point (under the current transform) with its nearest target
//!   point, keeps pairs closer than `max_dist`, and updates the transform, in one of two ways:
//!   - [`IcpMethod::PointToPoint`]: re-solve the whole transform from the original source points
//!     with [`umeyama`]. This is Open3D's `TransformationEstimationPointToPoint` (upstream
//!     7-Scenes).
//!   - [`IcpMethod::PointToPlane`]: minimise `Σ (n_q · (T(p) − q))²` with `n_q` the target's PCA
//!     normal, linearised in a small rotation and translation about the target centroid, solved
//!     as a 6x6 least-squares system and composed onto the current transform. This is Open3D's
//!     `TransformationEstimationPointToPlane` (upstream Long3D). Tangential sliding along flat
//!     surfaces costs nothing, so differently sampled clouds do not bias it the way they bias
//!     point-to-point matching (whose nearest neighbours snap to the other grid).
//!
//!   Rigid ICP stops after `max_iter` iterations, or for point-to-point when both the inlier
//!   fraction ("fitness") and the inlier RMSE change by less than `rel_tol` (relative), Open3D's
//!   convergence test (defaults 30 iterations, 1e-6); for point-to-plane when the update of
//!   the iteration is below `rel_tol` (see `one_sided_icp`'s code comment for why).
//!   Scale-refining ICP (used by `--align cloud`) never lets a one-sided error choose the
//!   scale, which collapses it; see [`icp`] for its stages. Upstream's Long3D eval multiplies
//!   its initial scale guess by a hard-coded 0.75 and never refines scale; here scale is
//!   estimated instead, with no fudge factor.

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

    /// Rotation angle of `R` in radians, accurate also for tiny angles (atan2 of sin and cos).
    pub fn rotation_angle_rad(&self) -> f64 {
        let r = &self.rotation;
        let s = ((r[2][1] - r[1][2]).powi(2) + (r[0][2] - r[2][0]).powi(2) + (r[1][0] - r[0][1]).powi(2)).sqrt() / 2.0;
        s.atan2((r[0][0] + r[1][1] + r[2][2] - 1.0) / 2.0)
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

/// The ICP error metric; see the module documentation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum IcpMethod {
    PointToPoint,
    PointToPlane,
}

/// ICP settings; see the module documentation.
#[derive(Debug, Clone, Copy)]
pub struct IcpParams {
    /// Pairs farther apart than this (in target units) are ignored.
    pub max_dist: f64,
    /// Iterations of each stage (scale-refining ICP has up to two; see [`icp`]).
    pub max_iter: usize,
    pub with_scale: bool,
    pub rel_tol: f64,
    pub method: IcpMethod,
}

impl Default for IcpParams {
    fn default() -> Self {
        IcpParams { max_dist: 0.1, max_iter: 30, with_scale: false, rel_tol: 1e-6, method: IcpMethod::PointToPoint }
    }
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct IcpResult {
    pub transform: Sim3,
    /// Iterations run, over all stages.
    pub iterations: usize,
    /// Fraction of source points with a target neighbour within `max_dist` (Open3D's fitness).
    pub fitness: f64,
    /// RMS distance over those inlier pairs.
    pub inlier_rmse: f64,
    /// Scale-refining ICP only: fraction of target points with a source neighbour within
    /// `max_dist` under the final transform (low when the source covers too little of the target).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_fitness: Option<f64>,
}

/// Inlier pairs under `t`: (source index, target index), fitness and inlier RMSE.
fn pairs(src: &[[f64; 3]], tree: &Knn, t: &Sim3, max_dist: f64) -> (Vec<(usize, usize)>, f64, f64) {
    let mut v = Vec::new();
    let mut se = 0.0;
    for (k, p) in src.iter().enumerate() {
        if let Some((i, d)) = tree.nearest_within(&t.apply(p), max_dist) {
            v.push((k, i));
            se += d * d;
        }
    }
    let n = v.len();
    let fitness = n as f64 / src.len().max(1) as f64;
    let rmse = if n > 0 { (se / n as f64).sqrt() } else { 0.0 };
    (v, fitness, rmse)
}

/// Inlier pairs in both directions, from [`symmetric_pairs`].
pub(crate) struct SymmetricPairs {
    /// (source index, target index).
    pub pairs: Vec<(usize, usize)>,
    /// Inlier fractions of the source and of the target.
    pub source_fitness: f64,
    pub target_fitness: f64,
    /// RMS distance over all kept pairs.
    pub rmse: f64,
}

/// Inlier pairs in both directions under `t`: every source point with its nearest target
/// point, and every target point with its nearest source point (searched in source coordinates
/// at `t⁻¹(q)`, the distance scaled back by `t.scale`), each kept when within `max_dist`.
pub(crate) fn symmetric_pairs(
    src: &[[f64; 3]],
    src_tree: &Knn,
    tgt: &[[f64; 3]],
    tgt_tree: &Knn,
    t: &Sim3,
    max_dist: f64,
) -> SymmetricPairs {
    let (mut v, source_fitness, fwd_rmse) = pairs(src, tgt_tree, t, max_dist);
    let mut se = fwd_rmse * fwd_rmse * v.len() as f64;
    let nf = v.len();
    let inv = t.inverse();
    for (j, q) in tgt.iter().enumerate() {
        if let Some((i, d)) = src_tree.nearest_within(&inv.apply(q), max_dist / t.scale) {
            v.push((i, j));
            se += (d * t.scale).powi(2);
        }
    }
    let target_fitness = (v.len() - nf) as f64 / tgt.len().max(1) as f64;
    let rmse = if v.is_empty() { 0.0 } else { (se / v.len() as f64).sqrt() };
    SymmetricPairs { pairs: v, source_fitness, target_fitness, rmse }
}

/// Umeyama on the paired original points.
fn umeyama_on_pairs(src: &[[f64; 3]], tgt: &[[f64; 3]], prs: &[(usize, usize)], with_scale: bool) -> Result<Sim3, EvalError> {
    let a: Vec<[f64; 3]> = prs.iter().map(|&(i, _)| src[i]).collect();
    let b: Vec<[f64; 3]> = prs.iter().map(|&(_, j)| tgt[j]).collect();
    umeyama(&a, &b, with_scale)
}

/// One rigid point-to-plane Gauss–Newton step from `t`; `None` if the system is singular.
fn point_to_plane_step(
    src: &[[f64; 3]],
    tgt: &[[f64; 3]],
    normals: &[[f64; 3]],
    centre: &Vector3<f64>,
    prs: &[(usize, usize)],
    t: &Sim3,
) -> Option<Sim3> {
    let mut ata = nalgebra::Matrix6::<f64>::zeros();
    let mut atb = nalgebra::Vector6::<f64>::zeros();
    for &(i, j) in prs {
        let n = Vector3::from(normals[j]);
        if n.norm_squared() < 0.5 {
            continue; // undefined normal
        }
        // Work about the target centroid so that rotation and translation decouple.
        let p = Vector3::from(t.apply(&src[i])) - centre;
        let q = Vector3::from(tgt[j]) - centre;
        let pxn = p.cross(&n);
        let row = nalgebra::Vector6::new(pxn[0], pxn[1], pxn[2], n[0], n[1], n[2]);
        let r = n.dot(&(q - p));
        atb += row * r;
        ata += row * row.transpose();
    }
    let x = ata.cholesky()?.solve(&atb);
    if !x.iter().all(|v| v.is_finite()) {
        return None;
    }
    let w = Vector3::new(x[0], x[1], x[2]);
    let dr = nalgebra::Rotation3::new(w).into_inner();
    // Δ(x) = c + dR·(x − c) + dt, applied after `t`.
    let dt = Vector3::new(x[3], x[4], x[5]);
    let tr = centre - dr * centre + dt;
    let delta = Sim3 { scale: 1.0, rotation: arr(&dr), translation: [tr[0], tr[1], tr[2]] };
    Some(delta.compose(t))
}

/// Refines `init` so that `T(src)` fits `tgt`; `tgt_tree` must index `tgt`. `tgt_normals`
/// (one per target point) are needed for point-to-plane and scale-refining ICP; pass `None` to
/// have them estimated. If no pair is within `max_dist` from the start, `init` is returned with fitness 0.
///
/// Rigid ICP (`with_scale == false`) is Open3D's, one-sided: source points paired with their
/// nearest target points. Scale-refining ICP never lets the error metric choose the scale
/// alone, because one-sided pairs reward shrinking: a shrunken source still finds target
/// points close by (in a corner of the target), and point-to-plane distances even vanish when
/// it slides into the corner (the box corner collapsed to scale 0.233 for 0.588). So:
/// 1. Sim(3) point-to-point ICP on *symmetric* pairs (see [`symmetric_pairs`]): target points
///    left uncovered by a shrunken source pull it back out; scale, rotation and translation
///    come from Umeyama on all pairs, until fitness and RMSE settle (`rel_tol`);
///    then a line search along the scale direction those pairs are slow to follow (see
///    [`scale_line_search`]).
/// 2. For point-to-plane only: rigid point-to-plane ICP from there, scale fixed by stage 1,
///    which removes the in-plane sampling bias of nearest-neighbour pairs.
pub fn icp(
    src: &[[f64; 3]],
    tgt: &[[f64; 3]],
    tgt_tree: &Knn,
    tgt_normals: Option<&[[f64; 3]]>,
    init: Sim3,
    p: &IcpParams,
) -> Result<IcpResult, EvalError> {
    let est;
    // Point-to-plane steps and the scale search of scale-refining ICP need target normals.
    let normals = match tgt_normals {
        None if p.method == IcpMethod::PointToPlane || p.with_scale => {
            est = crate::normals::estimate_normals(tgt, tgt_tree, crate::normals::DEFAULT_K);
            Some(est.as_slice())
        }
        n => n,
    };
    if let Some(n) = normals {
        if n.len() != tgt.len() {
            return Err(EvalError::input(format!("ICP: {} target normals for {} target points", n.len(), tgt.len())));
        }
    }
    if !p.with_scale {
        return one_sided_icp(src, tgt, tgt_tree, normals, init, p);
    }
    let src_tree = Knn::new(src);
    let mut sim = symmetric_similarity_icp(src, &src_tree, tgt, tgt_tree, init, p);
    if sim.iterations > 0 {
        if let Some(n) = normals {
            sim.transform = scale_line_search(src, &src_tree, tgt, tgt_tree, n, &sim.transform, p.max_dist);
        }
    }
    let mut r = match (p.method, normals) {
        (IcpMethod::PointToPlane, Some(_)) if sim.iterations > 0 || sim.fitness > 0.0 => {
            let rigid = IcpParams { with_scale: false, ..*p };
            let mut r = one_sided_icp(src, tgt, tgt_tree, normals, sim.transform, &rigid)?;
            r.iterations += sim.iterations;
            r
        }
        _ => {
            let (_, fitness, rmse) = pairs(src, tgt_tree, &sim.transform, p.max_dist);
            IcpResult { fitness, inlier_rmse: rmse, ..sim }
        }
    };
    r.target_fitness = Some(symmetric_pairs(src, &src_tree, tgt, tgt_tree, &r.transform, p.max_dist).target_fitness);
    Ok(r)
}

/// Mean over both directions (source → target and target → source) of the squared
/// nearest-neighbour distance under `t`, each capped at `gate²`: the symmetric, truncated
/// chamfer cost that symmetric Sim(3) ICP decreases.
fn symmetric_truncated_cost(src: &[[f64; 3]], src_tree: &Knn, tgt: &[[f64; 3]], tgt_tree: &Knn, t: &Sim3, gate: f64) -> f64 {
    let cap = gate * gate;
    let mut c = 0.0;
    for p in src {
        c += tgt_tree.nearest_within(&t.apply(p), gate).map_or(cap, |(_, d)| d * d);
    }
    let inv = t.inverse();
    for q in tgt {
        c += src_tree.nearest_within(&inv.apply(q), gate / t.scale).map_or(cap, |(_, d)| (d * t.scale).powi(2));
    }
    c / (src.len() + tgt.len()) as f64
}

/// Stage 1b of scale-refining ICP: a golden-section search for the scale factor `k` in
/// [0.97, 1.03], applied about [`scale_pivot`], that minimises [`symmetric_truncated_cost`].
/// Where the surfaces' extent rather than their normals fixes the scale (a corner of three
/// planes: scaling about its vertex moves no plane), nearest-neighbour pairs "stick" to the
/// other cloud's samples and point-to-point ICP only creeps along that direction; re-pairing
/// at every trial scale does not stick. Measured on the box corner, 50k independent samples
/// each: scale error −0.86 % after 30 ICP iterations, −0.24 % after 300 (see eval/README.md
/// for the figure with this search). Returns `t` if nothing is better.
fn scale_line_search(
    src: &[[f64; 3]],
    src_tree: &Knn,
    tgt: &[[f64; 3]],
    tgt_tree: &Knn,
    tgt_normals: &[[f64; 3]],
    t: &Sim3,
    gate: f64,
) -> Sim3 {
    let c = scale_pivot(src, tgt_tree, tgt_normals, t, gate);
    let at = |k: f64| Sim3 { scale: k, rotation: Sim3::identity().rotation, translation: c.map(|x| x - k * x) }.compose(t);
    let cost = |k: f64| symmetric_truncated_cost(src, src_tree, tgt, tgt_tree, &at(k), gate);
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let (mut a, mut b) = (0.97, 1.03);
    let (mut x1, mut x2) = (b - g * (b - a), a + g * (b - a));
    let (mut f1, mut f2) = (cost(x1), cost(x2));
    for _ in 0..SCALE_SEARCH_STEPS {
        if f1 <= f2 {
            b = x2;
            (x2, f2) = (x1, f1);
            x1 = b - g * (b - a);
            f1 = cost(x1);
        } else {
            a = x1;
            (x1, f1) = (x2, f2);
            x2 = a + g * (b - a);
            f2 = cost(x2);
        }
    }
    let (k, fk) = if f1 <= f2 { (x1, f1) } else { (x2, f2) };
    if fk < cost(1.0) {
        at(k)
    } else {
        *t
    }
}

/// The point about which scaling moves the surfaces least along their normals: the least-
/// squares solution of `n_i · (p_i − c) = 0` over the source inliers `p_i` (transformed by `t`)
/// and their targets' normals `n_i` (the vertex of a corner, the middle of a room). Scaling
/// about it is the direction point-to-plane distances cannot see, so the search along it is
/// decoupled from what the rigid point-to-plane stage fixes. Falls back to the inliers'
/// centroid along directions no normal constrains (e.g. in the plane of a single wall).
fn scale_pivot(src: &[[f64; 3]], tgt_tree: &Knn, tgt_normals: &[[f64; 3]], t: &Sim3, gate: f64) -> [f64; 3] {
    let (mut a, mut b, mut sum, mut n) = (Matrix3::zeros(), Vector3::zeros(), Vector3::zeros(), 0usize);
    for p in src {
        let q = Vector3::from(t.apply(p));
        if let Some((j, _)) = tgt_tree.nearest_within(&[q[0], q[1], q[2]], gate) {
            let nn = Vector3::from(tgt_normals[j]);
            let m = nn * nn.transpose();
            a += m;
            b += m * q;
            sum += q;
            n += 1;
        }
    }
    if n == 0 {
        return [0.0; 3];
    }
    let centroid = sum / n as f64;
    // Solve for the offset from the centroid, dropping directions with negligible normal weight.
    let eig = nalgebra::SymmetricEigen::new(a);
    let rhs = b - a * centroid;
    let top = eig.eigenvalues.max().max(1e-300);
    let mut d = Vector3::zeros();
    for k in 0..3 {
        if eig.eigenvalues[k] > 1e-6 * top {
            let v = eig.eigenvectors.column(k);
            d += v * (v.dot(&rhs) / eig.eigenvalues[k]);
        }
    }
    let c = centroid + d;
    [c[0], c[1], c[2]]
}

/// Golden-section steps: the bracket shrinks to 0.06 · 0.618^18 ≈ 1e-5.
const SCALE_SEARCH_STEPS: usize = 18;

/// Stage 1 of scale-refining ICP; see [`icp`]. Fitness and RMSE reported are one-sided
/// (source → target), as Open3D's.
pub(crate) fn symmetric_similarity_icp(
    src: &[[f64; 3]],
    src_tree: &Knn,
    tgt: &[[f64; 3]],
    tgt_tree: &Knn,
    init: Sim3,
    p: &IcpParams,
) -> IcpResult {
    let mut t = init;
    let mut sp = symmetric_pairs(src, src_tree, tgt, tgt_tree, &t, p.max_dist);
    let mut it = 0;
    while it < p.max_iter && sp.pairs.len() >= 3 {
        let Ok(next) = umeyama_on_pairs(src, tgt, &sp.pairs, true) else {
            break; // degenerate inlier set: keep the last good transform
        };
        it += 1;
        let np = symmetric_pairs(src, src_tree, tgt, tgt_tree, &next, p.max_dist);
        if np.pairs.is_empty() {
            break;
        }
        let fit = |s: &SymmetricPairs| s.source_fitness + s.target_fitness;
        let df = (fit(&np) - fit(&sp)).abs() / fit(&np).max(1e-300);
        let dr = (np.rmse - sp.rmse).abs() / np.rmse.max(1e-300);
        t = next;
        sp = np;
        if df < p.rel_tol && dr < p.rel_tol {
            break;
        }
    }
    let (_, fitness, rmse) = pairs(src, tgt_tree, &t, p.max_dist);
    IcpResult { transform: t, iterations: it, fitness, inlier_rmse: rmse, target_fitness: None }
}

/// Rigid, one-sided ICP (Open3D's); see the module documentation.
fn one_sided_icp(
    src: &[[f64; 3]],
    tgt: &[[f64; 3]],
    tgt_tree: &Knn,
    normals: Option<&[[f64; 3]]>,
    init: Sim3,
    p: &IcpParams,
) -> Result<IcpResult, EvalError> {
    let (centre, radius) = centroid_rms(tgt);
    let centre = Vector3::from(centre);
    let mut t = init;
    let (mut prs, mut fitness, mut rmse) = pairs(src, tgt_tree, &t, p.max_dist);
    let mut it = 0;
    while it < p.max_iter && prs.len() >= 3 {
        let next = match (p.method, normals) {
            (IcpMethod::PointToPlane, Some(n)) => match point_to_plane_step(src, tgt, n, &centre, &prs, &t) {
                Some(n) => n,
                None => break,
            },
            _ => match umeyama_on_pairs(src, tgt, &prs, false) {
                Ok(n) => n,
                Err(_) => break, // degenerate inlier set: keep the last good transform
            },
        };
        it += 1;
        let (np, nf, nr) = pairs(src, tgt_tree, &next, p.max_dist);
        if nf == 0.0 {
            break;
        }
        // Size of this iteration's update, for the point-to-plane stopping rule.
        let step = next.compose(&t.inverse());
        let moved = step.rotation_angle_rad().max(Vector3::from(step.translation).norm() / radius.max(1e-300));
        t = next;
        let df = (nf - fitness).abs() / nf.max(1e-300);
        let dr = (nr - rmse).abs() / nr.max(1e-300);
        prs = np;
        fitness = nf;
        rmse = nr;
        let converged = match p.method {
            IcpMethod::PointToPoint => df < p.rel_tol && dr < p.rel_tol,
            // Sliding along surfaces barely changes nearest-neighbour distances, so Open3D's
            // fitness/RMSE test stops point-to-plane early on differently sampled clouds; stop
            // instead when the update itself is negligible (rotation in radians, translation
            // relative to the target's RMS radius both below `rel_tol`).
            IcpMethod::PointToPlane => moved < p.rel_tol,
        };
        if converged {
            break;
        }
    }
    Ok(IcpResult { transform: t, iterations: it, fitness, inlier_rmse: rmse, target_fitness: None })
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
