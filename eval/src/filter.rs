//! Cloud preprocessing options: validation, voxel downsampling, statistical outlier removal and
//! deterministic random subsampling. Upstream's Long3D protocol uses Open3D's
//! `voxel_down_sample(0.015)`, `remove_statistical_outlier(nb_neighbors=100, std_ratio=1.0)` and
//! `random_down_sample` to equal point counts; these are the same algorithms.

use crate::error::EvalError;
use crate::knn::Knn;
use std::collections::HashMap;

/// Rejects empty clouds and, unless `drop_nonfinite`, clouds with NaN/inf points (else drops them).
/// `what` names the cloud in messages (normally its file name).
pub fn validate(what: &str, points: Vec<[f64; 3]>, drop_nonfinite: bool) -> Result<Vec<[f64; 3]>, EvalError> {
    if points.is_empty() {
        return Err(EvalError::input(format!("{what}: point cloud is empty")));
    }
    let bad = points.iter().filter(|p| !p.iter().all(|c| c.is_finite())).count();
    if bad > 0 {
        if !drop_nonfinite {
            let first = points.iter().position(|p| !p.iter().all(|c| c.is_finite())).unwrap_or(0);
            return Err(EvalError::input(format!(
                "{what}: {bad} of {} points are not finite (first at index {first}); pass --drop-nonfinite to ignore them",
                points.len()
            )));
        }
        let kept: Vec<[f64; 3]> = points.into_iter().filter(|p| p.iter().all(|c| c.is_finite())).collect();
        if kept.is_empty() {
            return Err(EvalError::input(format!("{what}: no finite points")));
        }
        return Ok(kept);
    }
    Ok(points)
}

/// Replaces the points in each cube of side `voxel` by their mean. Voxels are indexed by
/// `floor((p - min) / voxel)` from the cloud's minimum corner (Open3D shifts that corner by half a
/// voxel, which moves cell boundaries but not the method). Output is ordered by voxel index, so
/// it is deterministic.
pub fn voxel_downsample(points: &[[f64; 3]], voxel: f64) -> Vec<[f64; 3]> {
    if !(voxel > 0.0) || points.is_empty() {
        return points.to_vec();
    }
    let mut min = [f64::INFINITY; 3];
    for p in points {
        for (m, c) in min.iter_mut().zip(p) {
            *m = m.min(*c);
        }
    }
    let mut cells: HashMap<[i64; 3], ([f64; 3], usize)> = HashMap::new();
    for p in points {
        let key = [0, 1, 2].map(|k| ((p[k] - min[k]) / voxel).floor() as i64);
        let e = cells.entry(key).or_insert(([0.0; 3], 0));
        for (acc, c) in e.0.iter_mut().zip(p) {
            *acc += c;
        }
        e.1 += 1;
    }
    let mut v: Vec<([i64; 3], [f64; 3])> =
        cells.into_iter().map(|(k, (s, n))| (k, [s[0] / n as f64, s[1] / n as f64, s[2] / n as f64])).collect();
    v.sort_by_key(|a| a.0);
    v.into_iter().map(|(_, p)| p).collect()
}

/// Statistical outlier removal: for each point, the mean distance to its `nb_neighbors` nearest
/// points (itself included, as in Open3D); points whose mean exceeds
/// `mean + std_ratio · std` of those means (sample std) are removed.
pub fn remove_statistical_outliers(points: &[[f64; 3]], nb_neighbors: usize, std_ratio: f64) -> Vec<[f64; 3]> {
    if points.len() < 2 || nb_neighbors == 0 {
        return points.to_vec();
    }
    let tree = Knn::new(points);
    let avg: Vec<f64> = points
        .iter()
        .map(|p| {
            let nb = tree.k_nearest(p, nb_neighbors);
            nb.iter().map(|(_, d)| d).sum::<f64>() / nb.len().max(1) as f64
        })
        .collect();
    let n = avg.len() as f64;
    let mean = avg.iter().sum::<f64>() / n;
    let var = avg.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / (n - 1.0);
    let thr = mean + std_ratio * var.sqrt();
    points.iter().zip(&avg).filter(|(_, &a)| a <= thr).map(|(p, _)| *p).collect()
}

/// SplitMix64: a tiny, well-known deterministic generator, so results do not depend on a crate's
/// stream changing between versions.
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in `0..n` (`n > 0`), by rejection so there is no modulo bias.
    pub fn below(&mut self, n: u64) -> u64 {
        let zone = u64::MAX - u64::MAX % n;
        loop {
            let v = self.next_u64();
            if v < zone {
                return v % n;
            }
        }
    }
}

/// A uniformly random subset of `max` points (all if there are fewer), order preserved,
/// reproducible for a given `seed` (partial Fisher–Yates over indices).
pub fn random_subsample(points: &[[f64; 3]], max: usize, seed: u64) -> Vec<[f64; 3]> {
    if max == 0 || points.len() <= max {
        return points.to_vec();
    }
    let mut idx: Vec<usize> = (0..points.len()).collect();
    let mut rng = SplitMix64(seed);
    for i in 0..max {
        let j = i + rng.below((idx.len() - i) as u64) as usize;
        idx.swap(i, j);
    }
    let mut sel = idx[..max].to_vec();
    sel.sort_unstable();
    sel.into_iter().map(|i| points[i]).collect()
}
