//! Point-cloud metrics as upstream's `mv_recon/utils.py` defines them, on an already aligned
//! prediction:
//! * accuracy: distance from each predicted point to its nearest ground-truth point; mean, median;
//! * completeness ("completion" upstream): distance from each ground-truth point to its nearest
//!   predicted point; mean, median;
//! * normal consistency: |n_pred · n_gt| at those same nearest-neighbour pairs, in each
//!   direction; upstream reports `nc = (nc_acc + nc_comp) / 2` and
//!   `nc_med = (median_acc + median_comp) / 2`, and so does this module;
//! * chamfer: `(acc_mean + comp_mean) / 2` (upstream's launch scripts print no chamfer; this is
//!   the usual symmetric definition on the same distances).
//!
//! Medians follow numpy: the mean of the two middle values for an even count.

use crate::knn::{nearest_all, Knn};
use crate::normals::estimate_normals;
use serde::Serialize;

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CloudMetrics {
    pub acc_mean: f64,
    pub acc_median: f64,
    pub comp_mean: f64,
    pub comp_median: f64,
    pub nc_mean: f64,
    pub nc_median: f64,
    pub chamfer: f64,
    /// Normal consistency in the accuracy direction (pred → gt), upstream's `nc1`.
    pub nc_acc_mean: f64,
    pub nc_acc_median: f64,
    /// Normal consistency in the completeness direction (gt → pred), upstream's `nc2`.
    pub nc_comp_mean: f64,
    pub nc_comp_median: f64,
}

/// Mean of a non-empty slice.
pub fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// Median with numpy's convention (mean of the middle pair for even lengths); NaN if empty.
pub fn median(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    let n = s.len();
    let mid = n / 2;
    let (_, m, _) = s.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    let hi = *m;
    if n % 2 == 1 {
        hi
    } else {
        let lo = s[..mid].iter().copied().fold(f64::NEG_INFINITY, f64::max);
        (lo + hi) / 2.0
    }
}

fn abs_dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).abs()
}

/// All metrics for `pred` (aligned) against `gt`; both non-empty and finite. Normals are
/// estimated with `normal_k` neighbours in each cloud.
pub fn cloud_metrics(pred: &[[f64; 3]], gt: &[[f64; 3]], normal_k: usize) -> CloudMetrics {
    let gt_tree = Knn::new(gt);
    let n_gt = estimate_normals(gt, &gt_tree, normal_k);
    cloud_metrics_with(pred, gt, &gt_tree, &n_gt, normal_k)
}

/// [`cloud_metrics`] reusing a k-d tree over `gt` and its normals (estimated with `normal_k`
/// neighbours), e.g. those point-to-plane ICP already computed.
pub fn cloud_metrics_with(pred: &[[f64; 3]], gt: &[[f64; 3]], gt_tree: &Knn, n_gt: &[[f64; 3]], normal_k: usize) -> CloudMetrics {
    let pred_tree = Knn::new(pred);
    let (acc_d, acc_i) = nearest_all(gt_tree, pred);
    let (comp_d, comp_i) = nearest_all(&pred_tree, gt);
    let n_pred = estimate_normals(pred, &pred_tree, normal_k);
    let nc_acc: Vec<f64> = n_pred.iter().zip(&acc_i).map(|(n, &j)| abs_dot(n, &n_gt[j])).collect();
    let nc_comp: Vec<f64> = n_gt.iter().zip(&comp_i).map(|(n, &j)| abs_dot(n, &n_pred[j])).collect();
    let acc_mean = mean(&acc_d);
    let comp_mean = mean(&comp_d);
    let (nam, nad) = (mean(&nc_acc), median(&nc_acc));
    let (ncm, ncd) = (mean(&nc_comp), median(&nc_comp));
    CloudMetrics {
        acc_mean,
        acc_median: median(&acc_d),
        comp_mean,
        comp_median: median(&comp_d),
        nc_mean: (nam + ncm) / 2.0,
        nc_median: (nad + ncd) / 2.0,
        chamfer: (acc_mean + comp_mean) / 2.0,
        nc_acc_mean: nam,
        nc_acc_median: nad,
        nc_comp_mean: ncm,
        nc_comp_median: ncd,
    }
}
