//! Few-row products (`gemm::gemv`, taken by `matmul` for at most 4 rows of row-major weights):
//! every path and thread count against an f64 reference, on row counts 1-5 (5 takes the packed
//! GEMM, so both sides of the switch are checked), K with and without a tail of the 32
//! accumulator lanes, outputs split over tasks, and f32, f16 and int8 weights (the reference
//! multiplies their widened values: f16 exactly, int8 as `q · scale` in f32).
//!
//! Tolerance as in `kernels_gemm.rs`: 1e-5·sqrt(K)·max|a|·max|w| plus 1e-6·|bias|, ~100x the
//! f32 rounding of a K-term sum and far below one misplaced product.

use half::f16;
use ivggt_core::kernels::gemm::{gemm_scratch_len, matmul_with, Dense, GemmPath};
use ivggt_core::weights::{Matrix, WeightData};
use ivggt_core::Parallel;
use ivggt_suite::rng::Rng;

#[test]
fn few_row_products_match_reference_on_every_path() {
    let mut rng = Rng(0xdeadbeefcafef00d);
    let pools: Vec<Box<dyn Parallel>> = [1, 2, 3].into_iter().map(|t| ivggt_cli::exec::executor(t).unwrap()).collect();
    let mut checked = 0;
    for &(k, n) in &[(1usize, 7usize), (31, 5), (64, 33), (1030, 300), (2053, 129)] {
        let wf = rng.vec(n * k, 0.5);
        let wh: Vec<f16> = wf.iter().map(|&x| f16::from_f32(x)).collect();
        let scale: Vec<f32> = (0..n).map(|j| 0.5 / 127.0 * (1.0 + j as f32 / n as f32)).collect();
        let q: Vec<i8> = wf.iter().enumerate().map(|(i, &x)| (x / scale[i / k]).round().clamp(-127.0, 127.0) as i8).collect();
        // Each weight type with the values the reference multiplies.
        let kinds = [
            (WeightData::F32(&wf), wf.clone()),
            (WeightData::F16(&wh), wh.iter().map(|x| x.to_f32()).collect()),
            (WeightData::I8 { q: &q, scale: &scale }, q.iter().enumerate().map(|(i, &v)| v as f32 * scale[i / k]).collect()),
        ];
        for (data, wv) in kinds {
            let w = Matrix { data, rows: n, cols: k, k_major: false };
            checked += check(&mut rng, &pools, &w, &wv);
        }
    }
    assert!(checked >= 3 * 5 * 5 * 2 * 2 * 3);
}

/// Every row count, bias, output stride, path and pool on `w` (`wv`: its values as f32);
/// returns the products checked.
fn check(rng: &mut Rng, pools: &[Box<dyn Parallel>], w: &Matrix<'_>, wv: &[f32]) -> usize {
    let (n, k, dtype) = (w.rows, w.cols, w.dtype());
    let mut checked = 0;
    let wmax = wv.iter().fold(0.0f32, |m, x| m.max(x.abs()));
    for m in 1..=5 {
        let lda = k + 2;
        let a = rng.vec(m * lda, 1.5);
        let b = rng.vec(n, 2.0);
        let amax = a.iter().fold(0.0f32, |mx, x| mx.max(x.abs()));
        for bias in [None, Some(&b[..])] {
            let tol = 1e-5 * (k as f32).sqrt() * amax * wmax + 1e-6 * bias.map_or(0.0, |b| b.iter().fold(0.0f32, |mx, x| mx.max(x.abs())));
            for ldy in [n, n + 2] {
                for path in GemmPath::ALL.into_iter().filter(|p| p.is_available()) {
                    for par in pools {
                        let mut y = vec![f32::NAN; (m - 1) * ldy + n];
                        let mut scratch = vec![0.0f32; gemm_scratch_len(par.threads())];
                        let src = Dense { data: &a, rows: m, cols: k, stride: lda };
                        matmul_with(path, par.as_ref(), &src, w, bias, &mut y, ldy, &mut scratch).unwrap();
                        for r in 0..m {
                            for j in 0..ldy.min(y.len() - r * ldy) {
                                let got = y[r * ldy + j];
                                if j >= n {
                                    assert!(got.is_nan(), "{path:?} m={m} wrote padding ({r},{j})");
                                    continue;
                                }
                                let mut want = bias.map_or(0.0, |b| b[j] as f64);
                                for q in 0..k {
                                    want += a[r * lda + q] as f64 * wv[j * k + q] as f64;
                                }
                                assert!(
                                    (got as f64 - want).abs() <= tol as f64,
                                    "{dtype:?} {path:?} threads={} m={m} k={k} n={n} ldy={ldy}: y[{r},{j}] = {got}, want {want} (tol {tol})",
                                    par.threads()
                                );
                            }
                        }
                        checked += 1;
                    }
                }
            }
        }
    }
    checked
}
