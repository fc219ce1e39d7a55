//! Normals by PCA over the k nearest neighbours (the point itself included): the eigenvector of
//! the smallest eigenvalue of the neighbourhood covariance. This is what Open3D's
//! `estimate_normals()` computes with its default search (`KDTreeSearchParamKNN`, k = 30), which
//! upstream calls before normal consistency. Orientation is arbitrary (Open3D's is too when no
//! normals exist), which normal consistency does not see because it takes |n_pred · n_gt|.
//! Differences: Open3D solves the 3x3 eigenproblem in closed form, here nalgebra's symmetric
//! eigen-solver is used; fewer than 3 neighbours, or a neighbourhood with no spread at all,
//! give the zero vector (Open3D returns (0, 0, 1)), which counts as |dot| = 0.

use crate::knn::Knn;
use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// Default neighbourhood size, Open3D's default.
pub const DEFAULT_K: usize = 30;

/// One unit normal per point of `points` (which `tree` must index), or zero where undefined.
pub fn estimate_normals(points: &[[f64; 3]], tree: &Knn, k: usize) -> Vec<[f64; 3]> {
    points.iter().map(|p| normal_at(points, tree, p, k)).collect()
}

fn normal_at(points: &[[f64; 3]], tree: &Knn, p: &[f64; 3], k: usize) -> [f64; 3] {
    let nb = tree.k_nearest(p, k.max(3));
    if nb.len() < 3 {
        return [0.0; 3];
    }
    let mut c = Vector3::zeros();
    for (i, _) in &nb {
        c += Vector3::from(points[*i]);
    }
    c /= nb.len() as f64;
    let mut cov = Matrix3::zeros();
    for (i, _) in &nb {
        let d = Vector3::from(points[*i]) - c;
        cov += d * d.transpose();
    }
    cov /= nb.len() as f64;
    if !(cov.trace() > 0.0) {
        return [0.0; 3];
    }
    let eig = SymmetricEigen::new(cov);
    let (imin, _) = eig.eigenvalues.argmin();
    let n = eig.eigenvectors.column(imin);
    let len = n.norm();
    if !(len > 0.0) {
        return [0.0; 3];
    }
    [n[0] / len, n[1] / len, n[2] / len]
}
