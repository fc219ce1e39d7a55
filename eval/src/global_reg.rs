//! Global registration for cloud-only alignment (`--align cloud`): finds a similarity from the
//! prediction to the ground truth with no pose, however the prediction is turned, as the
//! starting point of the final ICP.
//!
//! Multi-hypothesis initialisation, deterministic for a given seed:
//! 1. Scale and centre from the clouds' centroids and RMS radii; rotation hypotheses from their
//!    principal axes (eigenvectors of each cloud's covariance, largest first): every proper
//!    signed permutation matching the source axes to the target axes (24; permutations too,
//!    because noise or a partial view may reorder close eigenvalues), plus the identity
//!    rotation (for clouds that are already roughly oriented, e.g. by `--init-transform`).
//! 2. Each hypothesis is refined by Sim(3) ICP on symmetric pairs (the stage that cannot
//!    collapse, [`crate::align::icp`]) on seeded subsamples of both clouds (1000 points), with
//!    gates of 25 % then 10 % of the target's RMS radius, and scored by its symmetric overlap:
//!    the harmonic mean of the source and target inlier fractions within 5 % of that radius. A
//!    one-sided score would prefer a shrunken prediction that sits inside the target; the
//!    harmonic mean does not.
//! 3. The best 8 are refined again on denser subsamples (4000 points, gate 5 %) and scored
//!    within 3 %; the best of them wins.
//!
//! Every gate is at least 3 (ICP) or 2 (score) times the subsample's median point spacing, so
//! that sparse samples of large scenes are not scored by sampling luck.
//!
//! Why not FPFH + RANSAC (Open3D's `registration_ransac_based_on_feature_matching`): it needs
//! a feature radius in the prediction's unknown units and is unreliable on the planar scenes
//! (rooms, walls) that dominate reconstruction benchmarks, where almost every point has the
//! same flat-surface feature. PCA hypotheses need neither. Hypotheses run in parallel (rayon);
//! the choice does not depend on the thread count.

use crate::align::{arr, centroid_rms, mat, symmetric_pairs, symmetric_similarity_icp, IcpMethod, IcpParams, Sim3};
use crate::error::EvalError;
use crate::filter::random_subsample;
use crate::knn::Knn;
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rayon::prelude::*;
use serde::Serialize;

/// A refinement round: points per cloud, ICP gates (in target RMS radii, `ITERS` iterations
/// each) and the scoring gate. Round 1 refines every hypothesis on sparse samples; round 2 the
/// best [`FINALISTS`] of them on denser ones, where the score can separate near-misses.
struct Round {
    points: usize,
    gates: &'static [f64],
    score_gate: f64,
}
const ROUNDS: [Round; 2] = [
    Round { points: 1000, gates: &[0.25, 0.1], score_gate: 0.05 },
    Round { points: 4000, gates: &[0.05], score_gate: 0.03 },
];
const ITERS: usize = 10;
const FINALISTS: usize = 8;

/// What global registration found (reported in the JSON as `cloud.global_registration`).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct GlobalRegistration {
    /// The chosen, refined hypothesis (prediction → ground truth).
    pub transform: Sim3,
    pub hypotheses: usize,
    /// Index of the chosen one: 0 = identity rotation, 1.. = principal-axis matches.
    pub chosen: usize,
    /// Its final score: harmonic mean of `source_fitness` and `target_fitness`.
    pub score: f64,
    /// Fractions of the (subsampled) prediction and ground truth within the scoring gate.
    pub source_fitness: f64,
    pub target_fitness: f64,
    /// The final scoring gate in ground-truth units (3 % of its RMS radius, at least twice the
    /// subsample's point spacing).
    pub gate: f64,
}

/// Principal axes as the columns of a proper rotation, largest variance first.
fn principal_axes(p: &[[f64; 3]], c: &[f64; 3]) -> Matrix3<f64> {
    let mut cov = Matrix3::zeros();
    for q in p {
        let d = Vector3::new(q[0] - c[0], q[1] - c[1], q[2] - c[2]);
        cov += d * d.transpose();
    }
    let eig = SymmetricEigen::new(cov / p.len().max(1) as f64);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let mut m = Matrix3::from_columns(&order.map(|k| eig.eigenvectors.column(k).into_owned()));
    if m.determinant() < 0.0 {
        m.set_column(2, &(-m.column(2)));
    }
    m
}

/// The 24 rotations that permute and flip the coordinate axes.
fn signed_permutations() -> Vec<Matrix3<f64>> {
    let perms = [[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]];
    let mut v = Vec::with_capacity(24);
    for p in perms {
        for signs in 0..8u32 {
            let mut m = Matrix3::zeros();
            for (row, &col) in p.iter().enumerate() {
                m[(row, col)] = if signs >> row & 1 == 1 { -1.0 } else { 1.0 };
            }
            if m.determinant() > 0.0 {
                v.push(m);
            }
        }
    }
    v
}

/// Median distance from a point to its nearest other point, over up to 500 points of `p`
/// (which `tree` indexes).
fn point_spacing(p: &[[f64; 3]], tree: &Knn) -> f64 {
    let step = (p.len() / 500).max(1);
    let d: Vec<f64> = p.iter().step_by(step).filter_map(|q| tree.k_nearest(q, 2).get(1).map(|n| n.1)).collect();
    let m = crate::metrics::median(&d);
    if m.is_finite() {
        m
    } else {
        0.0
    }
}

/// Finds the similarity taking `src` onto `tgt`; see the module documentation. Both clouds must
/// be finite with at least 3 points that are not all at one place.
pub fn global_registration(src: &[[f64; 3]], tgt: &[[f64; 3]], seed: u64) -> Result<GlobalRegistration, EvalError> {
    let (cs, rs) = centroid_rms(src);
    let (ct, rt) = centroid_rms(tgt);
    if !(rs > 0.0) || !(rt > 0.0) {
        return Err(EvalError::input("cloud alignment is undefined: a cloud has all its points at one place"));
    }
    let scale = rt / rs;
    let (es, et) = (principal_axes(src, &cs), principal_axes(tgt, &ct));
    let mut rotations = vec![Matrix3::identity()];
    rotations.extend(signed_permutations().into_iter().map(|p| et * p * es.transpose()));
    let hypothesis = |r: &Matrix3<f64>| {
        let t = Vector3::from(ct) - r * Vector3::from(cs) * scale;
        Sim3 { scale, rotation: arr(r), translation: [t[0], t[1], t[2]] }
    };

    let mut candidates: Vec<(Sim3, f64, f64, f64)> = rotations.iter().map(|r| (hypothesis(r), 0.0, 0.0, 0.0)).collect();
    let mut ids: Vec<usize> = (0..candidates.len()).collect();
    let mut score_gate = 0.0;
    for (k, round) in ROUNDS.iter().enumerate() {
        if k > 0 {
            // Best first; the sort is stable, so ties keep hypothesis order.
            let mut order: Vec<usize> = (0..candidates.len()).collect();
            order.sort_by(|&a, &b| candidates[b].1.total_cmp(&candidates[a].1));
            order.truncate(FINALISTS);
            ids = order.iter().map(|&i| ids[i]).collect();
            candidates = order.iter().map(|&i| candidates[i]).collect();
        }
        let src_s = random_subsample(src, round.points, seed.wrapping_add(2 * k as u64));
        let tgt_s = random_subsample(tgt, round.points, seed.wrapping_add(2 * k as u64 + 1));
        let (src_tree, tgt_tree) = (Knn::new(&src_s), Knn::new(&tgt_s));
        // A gate below the subsample's own point spacing would score sampling luck (a 64 m²
        // room in 4000 points is ~6 cm apart, 3 % of its radius), so gates are floored.
        let spacing = point_spacing(&tgt_s, &tgt_tree);
        score_gate = (round.score_gate * rt).max(2.0 * spacing);
        let refine = |init: Sim3| {
            let mut t = init;
            for g in round.gates {
                let max_dist = (g * rt).max(3.0 * spacing);
                let p = IcpParams { max_dist, max_iter: ITERS, with_scale: true, rel_tol: 1e-5, method: IcpMethod::PointToPoint };
                t = symmetric_similarity_icp(&src_s, &src_tree, &tgt_s, &tgt_tree, t, &p).transform;
            }
            let sp = symmetric_pairs(&src_s, &src_tree, &tgt_s, &tgt_tree, &t, score_gate);
            let (a, b) = (sp.source_fitness, sp.target_fitness);
            let score = if a + b > 0.0 { 2.0 * a * b / (a + b) } else { 0.0 };
            (t, score, a, b)
        };
        candidates = candidates.par_iter().map(|c| refine(c.0)).collect();
    }
    // Highest score; the first such on ties, so the result is independent of scheduling.
    let mut best = 0;
    for (k, c) in candidates.iter().enumerate() {
        if c.1 > candidates[best].1 {
            best = k;
        }
    }
    let (transform, score, source_fitness, target_fitness) = candidates[best];
    let chosen = ids[best];
    debug_assert!(mat(&transform.rotation).determinant() > 0.0);
    Ok(GlobalRegistration {
        transform,
        hypotheses: rotations.len(),
        chosen,
        score,
        source_fitness,
        target_fitness,
        gate: score_gate,
    })
}
