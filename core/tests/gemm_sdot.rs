//! The int8 GEMM (`matmul_i8`): every path this build has against an independent i64 reference
//! of the documented quantisation, bit for bit, and the paths against each other. On aarch64
//! CI builds these tests twice under qemu (`QEMU_CPU=max`): plain (the portable path) and with
//! `-C target-feature=+dotprod` (the SDOT kernel too).

use ivggt_core::kernels::gemm_sdot::{i8_scratch_len, matmul_i8, I8Path, MAX_K};
use ivggt_core::weights::{Matrix, WeightData};
use ivggt_core::{Error, Parallel, Sequential};

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// The module's formula, written out: round-half-even quantisation, exact integer sums.
fn reference(a: &[f32], m: usize, k: usize, q: &[i8], sw: &[f32], n: usize, b: Option<&[f32]>) -> Vec<f32> {
    let mut y = vec![0.0f32; m * n];
    for r in 0..m {
        let row = &a[r * k..(r + 1) * k];
        let amax = row.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        let (s, inv) = if amax > 0.0 { (amax / 127.0, 127.0 / amax) } else { (0.0, 0.0) };
        let qa: Vec<i64> = row.iter().map(|x| ((x * inv).round_ties_even() as i64).clamp(-127, 127)).collect();
        for c in 0..n {
            let acc: i64 = qa.iter().zip(&q[c * k..(c + 1) * k]).map(|(x, &w)| x * w as i64).sum();
            y[r * n + c] = acc as i32 as f32 * (s * sw[c]) + b.map_or(0.0, |b| b[c]);
        }
    }
    y
}

/// Runs the tasks on this thread in reverse order: no result may depend on task order.
struct Reverse(usize);
impl Parallel for Reverse {
    fn threads(&self) -> usize {
        self.0
    }
    fn run(&self, tasks: usize, job: &(dyn Fn(usize) + Sync)) {
        for t in (0..tasks).rev() {
            job(t);
        }
    }
}

fn paths() -> Vec<I8Path> {
    I8Path::ALL.into_iter().filter(|p| p.is_available()).collect()
}

#[test]
fn sdot_is_there_exactly_when_built_with_dotprod() {
    let want = cfg!(all(target_arch = "aarch64", target_feature = "dotprod"));
    assert_eq!(I8Path::Sdot.is_available(), want);
    assert_eq!(I8Path::best(), if want { I8Path::Sdot } else { I8Path::Portable });
    assert!(I8Path::Portable.is_available());
}

#[test]
fn every_path_matches_the_reference_bit_for_bit() {
    let mut rng = Rng(0x5d07);
    // Tiles of 4x4 and their edges, k below, at and past one 16-byte SDOT operand, a model width.
    for &(m, n, k) in &[(1, 1, 1), (4, 4, 16), (5, 7, 17), (8, 12, 33), (3, 9, 15), (9, 5, 64), (6, 10, 1024), (2, 3, 1030)] {
        let a: Vec<f32> = (0..m * k).map(|_| rng.next() * 3.0).collect();
        // Full int8 range, -128 included (a quantiser never makes it, a model file may hold it).
        let q: Vec<i8> = (0..n * k).map(|_| (rng.next() * 128.0).clamp(-128.0, 127.0) as i8).collect();
        let sw: Vec<f32> = (0..n).map(|_| 0.01 * (1.0 + rng.next().abs())).collect();
        let b: Vec<f32> = (0..n).map(|_| rng.next()).collect();
        let w = Matrix { data: WeightData::I8 { q: &q, scale: &sw }, rows: n, cols: k, k_major: false };
        let want = reference(&a, m, k, &q, &sw, n, Some(&b));
        let mut outs = Vec::new();
        for (p, threads) in paths().into_iter().flat_map(|p| [(p, 1), (p, 3)]) {
            let ldy = n + 3;
            let mut y = vec![f32::NAN; (m - 1) * ldy + n];
            let mut s = vec![0.0f32; i8_scratch_len(m, k)];
            matmul_i8(p, &Reverse(threads), &a, m, k, &w, Some(&b), &mut y, ldy, &mut s).unwrap();
            for r in 0..m {
                for c in 0..n {
                    let (g, e) = (y[r * ldy + c], want[r * n + c]);
                    assert_eq!(g.to_bits(), e.to_bits(), "{p:?} m{m} n{n} k{k} at ({r},{c}): {g} vs {e}");
                }
                // The gap between rows is never written.
                for g in &y[r * ldy + n..((r + 1) * ldy).min(y.len())] {
                    assert!(g.is_nan(), "{p:?} wrote the row gap");
                }
            }
            outs.push(y);
        }
        assert!(outs.windows(2).all(|w| w[0].iter().zip(&w[1]).all(|(a, b)| a.to_bits() == b.to_bits())));
    }
}

#[test]
fn quantisation_error_is_small_against_f32() {
    // Not a parity claim, a sanity bound: per-row int8 activations and weights keep the
    // product within a few percent of the f32 one on random data.
    let mut rng = Rng(99);
    let (m, n, k) = (6, 8, 512);
    let a: Vec<f32> = (0..m * k).map(|_| rng.next()).collect();
    let wf: Vec<f32> = (0..n * k).map(|_| rng.next() * 0.5).collect();
    let sw: Vec<f32> = (0..n).map(|c| wf[c * k..(c + 1) * k].iter().fold(0.0f32, |m, x| m.max(x.abs())) / 127.0).collect();
    let q: Vec<i8> = wf.iter().enumerate().map(|(i, x)| (x / sw[i / k]).round_ties_even() as i8).collect();
    let w = Matrix { data: WeightData::I8 { q: &q, scale: &sw }, rows: n, cols: k, k_major: false };
    for p in paths() {
        let mut y = vec![0.0f32; m * n];
        let mut s = vec![0.0f32; i8_scratch_len(m, k)];
        matmul_i8(p, &Sequential, &a, m, k, &w, None, &mut y, n, &mut s).unwrap();
        let mut err = 0.0f64;
        let mut mag = 0.0f64;
        for r in 0..m {
            for c in 0..n {
                let exact: f64 = (0..k).map(|i| a[r * k + i] as f64 * wf[c * k + i] as f64).sum();
                err = err.max((y[r * n + c] as f64 - exact).abs());
                mag = mag.max(exact.abs());
            }
        }
        assert!(err < 0.05 * mag.max(1.0), "{p:?}: error {err} vs magnitude {mag}");
    }
}

#[test]
fn zero_and_non_finite_rows_do_not_panic() {
    let (m, n, k) = (3, 4, 20);
    let mut a = vec![0.0f32; m * k];
    a[k] = f32::NAN;
    a[2 * k + 1] = f32::INFINITY;
    let q = vec![3i8; n * k];
    let sw = vec![0.5f32; n];
    let w = Matrix { data: WeightData::I8 { q: &q, scale: &sw }, rows: n, cols: k, k_major: false };
    for p in paths() {
        let mut y = vec![1.0f32; m * n];
        let mut s = vec![0.0f32; i8_scratch_len(m, k)];
        matmul_i8(p, &Sequential, &a, m, k, &w, None, &mut y, n, &mut s).unwrap();
        // An all-zero row gives exact zeros.
        assert!(y[..n].iter().all(|v| *v == 0.0));
    }
}

#[test]
fn bad_operands_are_errors() {
    let (m, n, k) = (2, 3, 8);
    let a = vec![0.5f32; m * k];
    let q = vec![1i8; n * k];
    let sw = vec![1.0f32; n];
    let w = Matrix { data: WeightData::I8 { q: &q, scale: &sw }, rows: n, cols: k, k_major: false };
    let mut y = vec![0.0f32; m * n];
    let mut s = vec![0.0f32; i8_scratch_len(m, k)];
    let p = I8Path::Portable;
    assert!(matches!(matmul_i8(p, &Sequential, &a, m, k + 1, &w, None, &mut y, n, &mut s), Err(Error::BadInput { .. })));
    assert!(matches!(matmul_i8(p, &Sequential, &a, m, k, &w, Some(&[0.0; 2]), &mut y, n, &mut s), Err(Error::BadInput { .. })));
    assert!(matches!(matmul_i8(p, &Sequential, &a, m, k, &w, None, &mut y[..5], n, &mut s), Err(Error::BufferTooSmall { .. })));
    assert!(matches!(matmul_i8(p, &Sequential, &a, m, k, &w, None, &mut y, n, &mut s[..1]), Err(Error::BufferTooSmall { .. })));
    let wf = vec![0.0f32; n * k];
    let dense = Matrix { data: WeightData::F32(&wf), rows: n, cols: k, k_major: false };
    assert!(matches!(matmul_i8(p, &Sequential, &a, m, k, &dense, None, &mut y, n, &mut s), Err(Error::BadInput { .. })));
    // Sums that could overflow i32.
    let big = MAX_K + 1;
    let (ab, qb, one) = (vec![1.0f32; big], vec![1i8; big], [1.0f32]);
    let wb = Matrix { data: WeightData::I8 { q: &qb, scale: &one }, rows: 1, cols: big, k_major: false };
    let mut sb = vec![0.0f32; i8_scratch_len(1, big)];
    assert!(matches!(matmul_i8(p, &Sequential, &ab, 1, big, &wb, None, &mut [0.0], 1, &mut sb), Err(Error::BadInput { .. })));
    // A path this build lacks is refused, not run.
    if !I8Path::Sdot.is_available() {
        assert!(matches!(matmul_i8(I8Path::Sdot, &Sequential, &a, m, k, &w, None, &mut y, n, &mut s), Err(Error::Config { .. })));
    }
}
