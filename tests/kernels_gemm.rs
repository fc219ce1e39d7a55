//! GEMM parity: every available kernel path x weight dtype x thread count x shape against a
//! naive f64 reference, plus the error returns.
//!
//! Tolerance: the kernels accumulate K products in f32 (the reference in f64 from the same
//! dequantised weights, `Matrix::at`, so f16/int8 rounding is not part of the error). With
//! random signs a length-K sum has magnitude ~sqrt(K)·max|a|·max|w|, and f32 summation keeps
//! the error a small multiple of 2^-24·sqrt(K) times that for the K <= 1030 used here. A
//! bound of 1e-5 · sqrt(K)·max|a|·max|w| (plus 1e-6·|bias|) is thus ~100x the expected
//! rounding yet orders of magnitude below what any indexing, packing or tail bug produces
//! (an error of one whole product, ~max|a|·max|w|/4).

use half::f16;
use ivggt_core::kernels::gemm::{
    gemm_scratch_len, matmul, matmul_with, Dense, GemmPath, RowSource,
};
use ivggt_core::weights::{Matrix, WeightData};
use ivggt_core::{Error, Parallel, Sequential};
use std::sync::atomic::{AtomicUsize, Ordering};
use ivggt_suite::rng::Rng;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Dt {
    F32,
    F16,
    I8,
}

/// Owned weight storage, viewed as a `Matrix`.
struct W {
    f32: Vec<f32>,
    f16: Vec<f16>,
    q: Vec<i8>,
    scale: Vec<f32>,
    dt: Dt,
    rows: usize,
    cols: usize,
    k_major: bool,
}

impl W {
    fn new(rng: &mut Rng, dt: Dt, n: usize, k: usize, k_major: bool) -> W {
        let f32 = rng.vec(n * k, 0.5);
        let f16 = f32.iter().map(|&x| f16::from_f32(x)).collect();
        let q = (0..n * k).map(|_| (rng.next() * 127.0) as i8).collect();
        let scale = (0..n)
            .map(|_| 0.5 / 127.0 * (0.5 + rng.next().abs()))
            .collect();
        W {
            f32,
            f16,
            q,
            scale,
            dt,
            rows: n,
            cols: k,
            k_major,
        }
    }
    fn m(&self) -> Matrix<'_> {
        let data = match self.dt {
            Dt::F32 => WeightData::F32(&self.f32),
            Dt::F16 => WeightData::F16(&self.f16),
            Dt::I8 => WeightData::I8 {
                q: &self.q,
                scale: &self.scale,
            },
        };
        Matrix {
            data,
            rows: self.rows,
            cols: self.cols,
            k_major: self.k_major,
        }
    }
}

fn reference(a: &[f32], lda: usize, m: usize, w: &Matrix<'_>, bias: Option<&[f32]>) -> Vec<f64> {
    let (n, k) = (w.rows, w.cols);
    let mut y = vec![0.0f64; m * n];
    for r in 0..m {
        for j in 0..n {
            let mut s = bias.map_or(0.0, |b| b[j] as f64);
            for q in 0..k {
                s += a[r * lda + q] as f64 * w.at(j, q) as f64;
            }
            y[r * n + j] = s;
        }
    }
    y
}

fn max_abs(v: impl IntoIterator<Item = f32>) -> f32 {
    v.into_iter().fold(0.0, |m, x| m.max(x.abs()))
}

/// Runs tasks sequentially in reverse order (so no result may depend on task order) and
/// records how many tasks each call created.
struct Recorder {
    threads: usize,
    max_tasks: AtomicUsize,
}
impl Parallel for Recorder {
    fn threads(&self) -> usize {
        self.threads
    }
    fn run(&self, tasks: usize, job: &(dyn Fn(usize) + Sync)) {
        self.max_tasks.fetch_max(tasks, Ordering::Relaxed);
        for t in (0..tasks).rev() {
            job(t);
        }
    }
}

fn paths() -> Vec<GemmPath> {
    let p: Vec<_> = GemmPath::ALL
        .into_iter()
        .filter(|p| p.is_available())
        .collect();
    assert!(p.contains(&GemmPath::Scalar));
    p
}

/// A left operand that only implements `row_segment` (like the im2col view), with its own
/// row stride, to exercise the default `pack_rows`.
struct Gather<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    lda: usize,
}
impl RowSource for Gather<'_> {
    fn rows(&self) -> usize {
        self.rows
    }
    fn cols(&self) -> usize {
        self.cols
    }
    fn row_segment(&self, r: usize, k0: usize, dst: &mut [f32]) {
        for (i, d) in dst.iter_mut().enumerate() {
            *d = self.data[r * self.lda + k0 + i];
        }
    }
}

/// (m, k, n): tiny, odd, tails for every tile size, K > KC (512) and not a multiple of it,
/// N > NC (256), M > MC (1056, two row blocks), and a convolution-like K = Cin*9.
const SHAPES: &[(usize, usize, usize)] = &[
    (1, 9, 9),
    (1, 1, 1),
    (2, 5, 3),
    (7, 17, 33),
    (13, 33, 35),
    (25, 72, 48),
    (37, 1030, 70),
    (12, 800, 32),
    (30, 50, 450),
    (61, 130, 97),
    (1100, 27, 20),
];

#[test]
fn every_path_dtype_thread_count_and_shape_matches_reference() {
    let mut rng = Rng(0x9e3779b97f4a7c15);
    let pools: Vec<(usize, Box<dyn Parallel>)> = [1, 2, 3]
        .into_iter()
        .map(|t| (t, ivggt_cli::exec::executor(t).unwrap()))
        .collect();
    let mut checked = 0;
    for &(m, k, n) in SHAPES {
        for dt in [Dt::F32, Dt::F16, Dt::I8] {
            for k_major in [false, true] {
                let w = W::new(&mut rng, dt, n, k, k_major);
                let wm = w.m();
                let lda = k + (m % 3);
                let a = rng.vec(m * lda, 1.5);
                let b = rng.vec(n, 2.0);
                for bias in [None, Some(&b[..])] {
                    let want = reference(&a, lda, m, &wm, bias);
                    let amax = max_abs(a.iter().copied());
                    let wmax = max_abs(
                        (0..n)
                            .flat_map(|j| (0..k).map(move |q| (j, q)))
                            .map(|(j, q)| wm.at(j, q)),
                    );
                    let tol = 1e-5 * (k as f32).sqrt() * amax * wmax
                        + 1e-6 * bias.map_or(0.0, |b| max_abs(b.iter().copied()));
                    for ldy in [n, n + 3] {
                        for path in paths() {
                            for (threads, par) in &pools {
                                let mut y = vec![f32::NAN; (m - 1) * ldy + n];
                                let mut scratch = vec![0.0f32; gemm_scratch_len(*threads)];
                                let src = Dense {
                                    data: &a,
                                    rows: m,
                                    cols: k,
                                    stride: lda,
                                };
                                matmul_with(
                                    path,
                                    par.as_ref(),
                                    &src,
                                    &wm,
                                    bias,
                                    &mut y,
                                    ldy,
                                    &mut scratch,
                                )
                                .unwrap();
                                for r in 0..m {
                                    for j in 0..ldy.min(y.len() - r * ldy) {
                                        let got = y[r * ldy + j];
                                        if j >= n {
                                            assert!(
                                                got.is_nan(),
                                                "{path:?} wrote padding ({r},{j}) of ldy {ldy}"
                                            );
                                            continue;
                                        }
                                        let e = want[r * n + j];
                                        assert!(
                                            (got as f64 - e).abs() <= tol as f64,
                                            "{path:?} {dt:?} k_major={k_major} bias={} threads={threads} m={m} k={k} n={n} ldy={ldy}: y[{r},{j}] = {got}, want {e} (tol {tol})",
                                            bias.is_some()
                                        );
                                    }
                                }
                                checked += 1;
                            }
                        }
                    }
                }
            }
        }
    }
    assert!(checked >= SHAPES.len() * 3 * 2 * 2 * 2 * 3);
}

#[test]
fn default_pack_rows_and_task_order_independence() {
    let mut rng = Rng(7);
    let (m, k, n) = (301, 200, 130);
    let lda = k + 5;
    let a = rng.vec(m * lda, 1.0);
    let w = W::new(&mut rng, Dt::F32, n, k, false);
    let wm = w.m();
    let want = reference(&a, lda, m, &wm, None);
    let tol = 1e-5 * (k as f32).sqrt() * max_abs(a.iter().copied()) * 0.5;
    for path in paths() {
        for threads in 1..=5 {
            let par = Recorder {
                threads,
                max_tasks: AtomicUsize::new(0),
            };
            let mut y = vec![f32::NAN; m * n];
            let mut scratch = vec![0.0f32; gemm_scratch_len(threads)];
            let src = Gather {
                data: &a,
                rows: m,
                cols: k,
                lda,
            };
            matmul_with(path, &par, &src, &wm, None, &mut y, n, &mut scratch).unwrap();
            let tasks = par.max_tasks.load(Ordering::Relaxed);
            assert!(
                tasks >= 1 && tasks <= threads,
                "{path:?}: {tasks} tasks for {threads} threads"
            );
            for (i, (g, e)) in y.iter().zip(&want).enumerate() {
                assert!(
                    (*g as f64 - e).abs() <= tol as f64,
                    "{path:?} threads={threads} y[{i}] = {g}, want {e}"
                );
            }
        }
    }
}

/// Records how many `run` calls a product made (one per fan-out), running tasks in reverse.
struct Runs {
    threads: usize,
    runs: AtomicUsize,
}
impl Parallel for Runs {
    fn threads(&self) -> usize {
        self.threads
    }
    fn run(&self, tasks: usize, job: &(dyn Fn(usize) + Sync)) {
        self.runs.fetch_add(1, Ordering::Relaxed);
        for t in (0..tasks).rev() {
            job(t);
        }
    }
}

/// Column-split products large enough that the column tasks share one packed copy of each A
/// block (packed by all tasks, a row range each, then read by all): every path and weight
/// dtype, K tails, bit-identical to one thread (whose one task packs its own blocks) and
/// within the reference's tolerance. The run count shows the shared path ran on 2 threads:
/// two fan-outs (pack, then compute) per A block. (With 3 threads the plan may split rows.)
#[test]
fn column_tasks_sharing_a_packed_a_block_match_one_thread_bit_for_bit() {
    let mut rng = Rng(0x5eed);
    for (m, k, n) in [(1000, 1030, 1536), (200, 1030, 1024)] {
        let lda = k + 1;
        let a = rng.vec(m * lda, 1.0);
        let bias = rng.vec(n, 1.0);
        for dt in [Dt::F32, Dt::F16, Dt::I8] {
            let w = W::new(&mut rng, dt, n, k, false);
            let wm = w.m();
            let src = Dense { data: &a, rows: m, cols: k, stride: lda };
            let want = reference(&a, lda, m, &wm, Some(&bias));
            let wmax = max_abs((0..n).flat_map(|j| (0..k).map(move |q| (j, q))).map(|(j, q)| wm.at(j, q)));
            let tol = 1e-5 * (k as f32).sqrt() * max_abs(a.iter().copied()) * wmax + 1e-6;
            for path in paths() {
                let mut one = vec![f32::NAN; m * n];
                let mut scratch = vec![0.0f32; gemm_scratch_len(3)];
                matmul_with(path, &Sequential, &src, &wm, Some(&bias), &mut one, n, &mut scratch).unwrap();
                for (i, (g, e)) in one.iter().zip(&want).enumerate() {
                    assert!((*g as f64 - e).abs() <= tol as f64, "{path:?} {dt:?} m={m} y[{i}] = {g}, want {e}");
                }
                for threads in [2, 3] {
                    let par = Runs { threads, runs: AtomicUsize::new(0) };
                    let mut y = vec![f32::NAN; m * n];
                    matmul_with(path, &par, &src, &wm, Some(&bias), &mut y, n, &mut scratch).unwrap();
                    if threads == 2 {
                        let blocks = m.div_ceil(1056) * k.div_ceil(512);
                        assert_eq!(par.runs.load(Ordering::Relaxed), 2 * blocks, "{path:?} m={m}: not the shared-A plan");
                    }
                    let diff = y.iter().zip(&one).position(|(g, e)| g.to_bits() != e.to_bits());
                    assert_eq!(diff, None, "{path:?} {dt:?} m={m} k={k} n={n} threads={threads}: differs from one thread");
                }
            }
        }
    }
}

#[test]
fn matmul_uses_an_available_path_and_k_zero_gives_bias() {
    let b = [1.0f32, -2.0, 3.0];
    let wd: [f32; 0] = [];
    let w = Matrix {
        data: WeightData::F32(&wd),
        rows: 3,
        cols: 0,
        k_major: false,
    };
    let a: [f32; 0] = [];
    let mut y = [f32::NAN; 6];
    let mut scratch = vec![0.0; gemm_scratch_len(1)];
    matmul(
        &Sequential,
        &Dense::new(&a, 2, 0),
        &w,
        Some(&b),
        &mut y,
        3,
        &mut scratch,
    )
    .unwrap();
    assert_eq!(y, [1.0, -2.0, 3.0, 1.0, -2.0, 3.0]);
    matmul(
        &Sequential,
        &Dense::new(&a, 2, 0),
        &w,
        None,
        &mut y,
        3,
        &mut scratch,
    )
    .unwrap();
    assert_eq!(y, [0.0; 6]);
    assert!(GemmPath::best().is_available());
}

#[cfg(target_arch = "x86_64")]
#[test]
fn runtime_detection_agrees_with_std() {
    let avx2 = is_x86_feature_detected!("avx2")
        && is_x86_feature_detected!("fma")
        && is_x86_feature_detected!("f16c");
    assert_eq!(GemmPath::Avx2.is_available(), avx2);
    assert_eq!(
        GemmPath::Avx512.is_available(),
        avx2 && is_x86_feature_detected!("avx512f")
    );
    assert!(!GemmPath::Neon.is_available());
}

/// So that an aarch64 run (e.g. under qemu) provably exercises the NEON kernel above.
#[cfg(target_arch = "aarch64")]
#[test]
fn neon_is_the_best_path_on_aarch64() {
    assert!(GemmPath::Neon.is_available());
    assert_eq!(GemmPath::best(), GemmPath::Neon);
    assert!(!GemmPath::Avx2.is_available() && !GemmPath::Avx512.is_available());
}

#[test]
fn bad_shapes_and_short_buffers_are_errors() {
    let a = vec![0.5f32; 40 * 64];
    let wd = vec![0.25f32; 96 * 64];
    let w = Matrix {
        data: WeightData::F32(&wd),
        rows: 96,
        cols: 64,
        k_major: false,
    };
    let src = Dense::new(&a, 40, 64);
    let mut y = vec![0.0f32; 40 * 96];
    let b = vec![0.0f32; 96];
    let par2 = ivggt_cli::exec::executor(2).unwrap();
    let mut scratch = vec![0.0f32; gemm_scratch_len(2)];
    let ok = matmul(par2.as_ref(), &src, &w, Some(&b), &mut y, 96, &mut scratch);
    assert_eq!(ok, Ok(()));
    assert!((y[0] - 40.0 * 0.0 - 64.0 * 0.125).abs() < 1e-5);

    let is_bad = |r: ivggt_core::Result<()>| matches!(r, Err(Error::BadInput { .. }));
    let is_small = |r: ivggt_core::Result<()>| matches!(r, Err(Error::BufferTooSmall { .. }));
    // Inner dimensions differ.
    let w63 = Matrix { cols: 63, ..w };
    assert!(is_bad(matmul(
        &Sequential,
        &src,
        &w63,
        None,
        &mut y,
        96,
        &mut scratch
    )));
    // Weight data shorter than rows x cols; int8 scales missing.
    let w97 = Matrix { rows: 97, ..w };
    assert!(is_bad(matmul(
        &Sequential,
        &src,
        &w97,
        None,
        &mut y,
        97,
        &mut scratch
    )));
    let q = vec![1i8; 96 * 64];
    let s = vec![1.0f32; 95];
    let wq = Matrix {
        data: WeightData::I8 { q: &q, scale: &s },
        rows: 96,
        cols: 64,
        k_major: false,
    };
    assert!(is_bad(matmul(
        &Sequential,
        &src,
        &wq,
        None,
        &mut y,
        96,
        &mut scratch
    )));
    // Bias too short.
    assert!(is_bad(matmul(
        &Sequential,
        &src,
        &w,
        Some(&b[..95]),
        &mut y,
        96,
        &mut scratch
    )));
    // Output too short, or a row stride below the width.
    assert!(is_small(matmul(
        &Sequential,
        &src,
        &w,
        None,
        &mut y[..40 * 96 - 1],
        96,
        &mut scratch
    )));
    assert!(is_small(matmul(
        &Sequential,
        &src,
        &w,
        None,
        &mut y,
        95,
        &mut scratch
    )));
    // Dense input shorter than it claims, or with a stride below its width.
    assert!(is_bad(matmul(
        &Sequential,
        &Dense::new(&a[..40 * 64 - 1], 40, 64),
        &w,
        None,
        &mut y,
        96,
        &mut scratch
    )));
    let narrow = Dense {
        data: &a,
        rows: 40,
        cols: 64,
        stride: 63,
    };
    assert!(is_bad(matmul(
        &Sequential,
        &narrow,
        &w,
        None,
        &mut y,
        96,
        &mut scratch
    )));
    // Scratch: one element short of what the call's tasks need (this shape splits over 2).
    let short = gemm_scratch_len(2) - 1;
    assert!(is_small(matmul(
        par2.as_ref(),
        &src,
        &w,
        None,
        &mut y,
        96,
        &mut scratch[..short]
    )));
    assert!(is_small(matmul(
        &Sequential,
        &src,
        &w,
        None,
        &mut y,
        96,
        &mut scratch[..gemm_scratch_len(1) - 1]
    )));
    assert!(is_small(matmul(
        &Sequential,
        &src,
        &w,
        None,
        &mut y,
        96,
        &mut []
    )));
    // A path this CPU cannot run.
    let missing = GemmPath::ALL.into_iter().find(|p| !p.is_available());
    if let Some(p) = missing {
        assert!(matches!(
            matmul_with(p, &Sequential, &src, &w, None, &mut y, 96, &mut scratch),
            Err(Error::Config { .. })
        ));
    }
    // Empty products are fine and touch nothing.
    let mut untouched = [7.0f32; 4];
    assert_eq!(
        matmul(
            &Sequential,
            &Dense::new(&a, 0, 64),
            &w,
            None,
            &mut untouched,
            96,
            &mut []
        ),
        Ok(())
    );
    assert_eq!(untouched, [7.0; 4]);
}
