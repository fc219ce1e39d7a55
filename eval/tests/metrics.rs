//! Cloud metrics and preprocessing against independent computations: brute-force nearest
//! neighbours and brute-force kNN PCA normals on small clouds, closed-form answers on planes.

mod common;
use common::*;
use ivggt_eval::filter::{random_subsample, remove_statistical_outliers, validate, voxel_downsample};
use ivggt_eval::knn::Knn;
use ivggt_eval::metrics::{cloud_metrics, median};
use ivggt_eval::normals::estimate_normals;
use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// Normal from the `k` nearest points found by sorting all distances.
fn brute_normal(pts: &[[f64; 3]], i: usize, k: usize) -> [f64; 3] {
    let mut d: Vec<(f64, usize)> = pts.iter().enumerate().map(|(j, p)| (dist(p, &pts[i]), j)).collect();
    d.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let nb: Vec<Vector3<f64>> = d[..k].iter().map(|&(_, j)| Vector3::from(pts[j])).collect();
    let c = nb.iter().sum::<Vector3<f64>>() / k as f64;
    let cov = nb.iter().fold(Matrix3::zeros(), |m, p| m + (p - c) * (p - c).transpose());
    let e = SymmetricEigen::new(cov);
    let (imin, _) = e.eigenvalues.argmin();
    let n = e.eigenvectors.column(imin).normalize();
    [n[0], n[1], n[2]]
}

#[test]
fn metrics_match_brute_force_on_random_clouds() {
    let mut rng = Rng::new(11);
    // A wavy surface so normals vary, and two different random samplings of it.
    let surf = |rng: &mut Rng| {
        let (x, y) = (rng.range(0.0, 2.0), rng.range(0.0, 2.0));
        [x, y, 0.2 * (2.0 * x).sin() * (1.5 * y).cos()]
    };
    let gt: Vec<[f64; 3]> = (0..700).map(|_| surf(&mut rng)).collect();
    let mut pred: Vec<[f64; 3]> = (0..500).map(|_| surf(&mut rng)).collect();
    for p in &mut pred {
        for c in p.iter_mut() {
            *c += 0.01 * rng.normal();
        }
    }
    let k = 12;
    let m = cloud_metrics(&pred, &gt, k);

    let acc: Vec<(usize, f64)> = pred.iter().map(|p| brute_nn(&gt, p)).collect();
    let comp: Vec<(usize, f64)> = gt.iter().map(|q| brute_nn(&pred, q)).collect();
    let acc_d: Vec<f64> = acc.iter().map(|x| x.1).collect();
    let comp_d: Vec<f64> = comp.iter().map(|x| x.1).collect();
    let np: Vec<[f64; 3]> = (0..pred.len()).map(|i| brute_normal(&pred, i, k)).collect();
    let ng: Vec<[f64; 3]> = (0..gt.len()).map(|i| brute_normal(&gt, i, k)).collect();
    let dot = |a: &[f64; 3], b: &[f64; 3]| (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).abs();
    let nc1: Vec<f64> = acc.iter().enumerate().map(|(i, &(j, _))| dot(&np[i], &ng[j])).collect();
    let nc2: Vec<f64> = comp.iter().enumerate().map(|(i, &(j, _))| dot(&ng[i], &np[j])).collect();

    let close = |a: f64, b: f64, what: &str| assert!((a - b).abs() < 1e-9, "{what}: {a} vs {b}");
    close(m.acc_mean, mean(&acc_d), "acc_mean");
    close(m.acc_median, sorted_median(&acc_d), "acc_median");
    close(m.comp_mean, mean(&comp_d), "comp_mean");
    close(m.comp_median, sorted_median(&comp_d), "comp_median");
    close(m.chamfer, (mean(&acc_d) + mean(&comp_d)) / 2.0, "chamfer");
    close(m.nc_acc_mean, mean(&nc1), "nc1");
    close(m.nc_comp_mean, mean(&nc2), "nc2");
    close(m.nc_mean, (mean(&nc1) + mean(&nc2)) / 2.0, "nc_mean");
    close(m.nc_median, (sorted_median(&nc1) + sorted_median(&nc2)) / 2.0, "nc_median");
    // Sanity: a noisy copy of a smooth surface has normals close to the truth.
    assert!(m.nc_mean > 0.9 && m.nc_mean <= 1.0, "nc {}", m.nc_mean);
}

#[test]
fn offset_plane_has_closed_form_metrics() {
    // Same 40x40 grid on a tilted plane, shifted by 3 cm along the plane normal: every
    // nearest neighbour is the shifted twin (the grid spacing, 5 cm, exceeds 3 cm), so
    // acc = comp = 0.03 exactly (mean and median), chamfer 0.03, and the PCA normals of both
    // planes are the plane normal, so normal consistency is 1.
    let u = [0.6, 0.8, 0.0];
    let v = [0.0, 0.0, 1.0];
    let n = [0.8, -0.6, 0.0];
    let gt = plane([1.0, 2.0, 3.0], u, v, 40, 0.05);
    let pred: Vec<[f64; 3]> = gt.iter().map(|p| [0, 1, 2].map(|k| p[k] + 0.03 * n[k])).collect();
    let m = cloud_metrics(&pred, &gt, 30);
    for (name, val, want) in [
        ("acc_mean", m.acc_mean, 0.03),
        ("acc_median", m.acc_median, 0.03),
        ("comp_mean", m.comp_mean, 0.03),
        ("comp_median", m.comp_median, 0.03),
        ("chamfer", m.chamfer, 0.03),
        ("nc_mean", m.nc_mean, 1.0),
        ("nc_median", m.nc_median, 1.0),
    ] {
        assert!((val - want).abs() < 1e-9, "{name} = {val}, want {want}");
    }
}

#[test]
fn perpendicular_planes_have_zero_normal_consistency() {
    // Two perpendicular strips far apart: every pairing crosses orientations, |n·n| = 0.
    let a = plane([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], 10, 0.1);
    let b = plane([0.0, 0.0, 5.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], 10, 0.1);
    let m = cloud_metrics(&a, &b, 10);
    assert!(m.nc_mean.abs() < 1e-9 && m.nc_median.abs() < 1e-9, "{m:?}");
}

#[test]
fn pca_normals_of_a_tilted_plane() {
    let u = Vector3::new(1.0, 1.0, 0.0).normalize();
    let v = Vector3::new(-1.0, 1.0, 1.0).normalize();
    let n = u.cross(&v).normalize();
    let pts = plane([0.5, -0.5, 2.0], [u[0], u[1], u[2]], [v[0], v[1], v[2]], 20, 0.03);
    let tree = Knn::new(&pts);
    for e in estimate_normals(&pts, &tree, 30) {
        assert!((Vector3::from(e).dot(&n).abs() - 1.0).abs() < 1e-9, "{e:?}");
    }
}

#[test]
fn median_follows_numpy() {
    assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
    assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
    assert_eq!(median(&[7.0]), 7.0);
    assert!(median(&[]).is_nan());
}

#[test]
fn voxel_downsample_averages_cells() {
    // Cloud minimum is (0,0,0); with voxel 1 the cells are [0,1)^3 and [2,3)x[0,1)^2.
    let pts = vec![[0.0, 0.0, 0.0], [0.5, 0.5, 0.5], [0.9, 0.1, 0.2], [2.2, 0.4, 0.0], [2.4, 0.6, 0.0]];
    let v = voxel_downsample(&pts, 1.0);
    assert_eq!(v.len(), 2);
    let want0 = [1.4 / 3.0, 0.6 / 3.0, 0.7 / 3.0];
    assert!(dist(&v[0], &want0) < 1e-12, "{:?}", v[0]);
    assert!(dist(&v[1], &[2.3, 0.5, 0.0]) < 1e-12, "{:?}", v[1]);
}

#[test]
fn statistical_outliers_are_removed() {
    // A dense grid plus three far-away points: only the far points exceed mean + 1·std.
    let mut pts = plane([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], 30, 0.01);
    let n = pts.len();
    pts.extend([[5.0, 5.0, 5.0], [-4.0, 0.0, 3.0], [0.0, 9.0, -2.0]]);
    let kept = remove_statistical_outliers(&pts, 20, 1.0);
    assert!(!kept.iter().any(|p| p[2] != 0.0), "an outlier survived");
    // Border points of the grid have larger neighbour distances than interior ones; with
    // std_ratio 1 some of them may go too, but most of the grid must remain.
    assert!(kept.len() > n * 8 / 10, "kept {} of {n}", kept.len());
}

#[test]
fn random_subsample_is_deterministic_and_uniform_sized() {
    let pts: Vec<[f64; 3]> = (0..1000).map(|i| [i as f64, 0.0, 0.0]).collect();
    let a = random_subsample(&pts, 100, 42);
    let b = random_subsample(&pts, 100, 42);
    let c = random_subsample(&pts, 100, 43);
    assert_eq!(a.len(), 100);
    assert_eq!(a, b);
    assert_ne!(a, c);
    assert!(a.windows(2).all(|w| w[0][0] < w[1][0]), "order preserved, no repeats");
    assert_eq!(random_subsample(&pts, 2000, 1).len(), 1000);
}

#[test]
fn validate_rejects_empty_and_nan() {
    assert_eq!(validate("gt.ply", vec![], false).unwrap_err().to_string(), "gt.ply: point cloud is empty");
    let pts = vec![[0.0, 0.0, 0.0], [1.0, f64::NAN, 0.0], [2.0, 0.0, f64::INFINITY], [3.0, 0.0, 0.0]];
    assert_eq!(
        validate("pred.ply", pts.clone(), false).unwrap_err().to_string(),
        "pred.ply: 2 of 4 points are not finite (first at index 1); pass --drop-nonfinite to ignore them"
    );
    assert_eq!(validate("pred.ply", pts, true).unwrap().len(), 2);
    assert_eq!(
        validate("x.pcd", vec![[f64::NAN; 3]], true).unwrap_err().to_string(),
        "x.pcd: no finite points"
    );
}
