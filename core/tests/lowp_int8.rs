//! The int8 GEMM (`lowp::matmul_i8`): every micro-kernel this build and CPU have against an
//! independent i64 reference of the documented quantisation, bit for bit, and the kernels
//! against each other. On aarch64 CI builds these tests twice under qemu (`QEMU_CPU=max`):
//! plain (the scalar kernel) and with `-C target-feature=+dotprod` (the SDOT kernel too).
//! (AMX is not requested here: tests/kernels_lowp.rs runs it.)

use ivggt_core::kernels::cpu::Cpu;
use ivggt_core::kernels::lowp::{i8_scratch_len, matmul_i8, pack_i8, pack_i8_for, packed_i8_len, I8Isa, I8Kernel, MAX_K};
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

fn paths() -> Vec<I8Kernel> {
    let cpu = Cpu::detect(false);
    I8Isa::ALL.into_iter().filter_map(|i| i.kernel(&cpu)).collect()
}

/// `y = quant(a) · Wᵀ + b` through packing, as the model's packed layers run it.
#[allow(clippy::too_many_arguments, clippy::result_large_err)] // the core's own (large, no_std) error
fn run(kernel: &I8Kernel, par: &dyn Parallel, a: &[f32], m: usize, w: &Matrix<'_>, b: Option<&[f32]>, y: &mut [f32], ldy: usize) -> ivggt_core::Result<()> {
    let (ql, sl) = packed_i8_len(w.rows, w.cols);
    let (mut q, mut sums) = (vec![0i8; ql], vec![0i32; sl]);
    let packed = pack_i8_for(kernel, w, &mut q, &mut sums)?;
    let mut s = vec![0.0f32; i8_scratch_len(m, w.cols)];
    matmul_i8(par, kernel, a, m, &packed, b, y, ldy, &mut s)
}

#[test]
fn sdot_is_there_exactly_when_built_with_dotprod() {
    let want = cfg!(all(target_arch = "aarch64", target_feature = "dotprod"));
    let cpu = Cpu::detect(false);
    assert_eq!(cpu.dotprod, want);
    assert_eq!(I8Isa::NeonSdot.kernel(&cpu).is_some(), want);
    assert!(I8Isa::NeonSdot.kernel(&Cpu::SCALAR).is_none());
    assert!(I8Isa::Scalar.kernel(&Cpu::SCALAR).is_some());
    if want {
        // The context names the fastest: I8MM's `smmla` where the build has it too.
        let fastest = if cpu.i8mm { "neon-i8mm" } else { "neon-sdot" };
        assert_eq!(ivggt_core::kernels::dispatch::ComputeContext::new(cpu).gemm_i8().name(), fastest);
    }
    let names: Vec<_> = paths().iter().map(|k| k.name()).collect();
    eprintln!("int8 kernels run here: {names:?}");
}

#[test]
fn every_path_matches_the_reference_bit_for_bit() {
    let mut rng = Rng(0x5d07);
    // Ragged rows and outputs around the 2/8/32-row blocks and 32-output calls; K below, at and
    // past one 64-byte group and several 512-byte chunks; a model width.
    for &(m, n, k) in &[(1, 1, 1), (4, 4, 16), (5, 7, 17), (8, 12, 33), (3, 9, 15), (9, 5, 64), (33, 40, 65), (6, 10, 1024), (2, 3, 1030), (35, 70, 1100)] {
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
            run(&p, &Reverse(threads), &a, m, &w, Some(&b), &mut y, ldy).unwrap();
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
        run(&p, &Sequential, &a, m, &w, None, &mut y, n).unwrap();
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
        run(&p, &Sequential, &a, m, &w, None, &mut y, n).unwrap();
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
    let p = I8Isa::Scalar.kernel(&Cpu::SCALAR).unwrap();
    assert!(matches!(run(&p, &Sequential, &a[..m * k - 1], m, &w, None, &mut y, n), Err(Error::BufferTooSmall { .. })));
    assert!(matches!(run(&p, &Sequential, &a, m, &w, Some(&[0.0; 2]), &mut y, n), Err(Error::BufferTooSmall { .. })));
    assert!(matches!(run(&p, &Sequential, &a, m, &w, None, &mut y[..5], n), Err(Error::BufferTooSmall { .. })));
    let wf = vec![0.0f32; n * k];
    let dense = Matrix { data: WeightData::F32(&wf), rows: n, cols: k, k_major: false };
    assert!(matches!(run(&p, &Sequential, &a, m, &dense, None, &mut y, n), Err(Error::BadInput { .. })));
    // Sums that could overflow i32.
    let big = MAX_K + 1;
    let (qb, one) = (vec![1i8; big], [1.0f32]);
    let wb = Matrix { data: WeightData::I8 { q: &qb, scale: &one }, rows: 1, cols: big, k_major: false };
    let (ql, sl) = packed_i8_len(1, big);
    let (mut qp, mut sums) = (vec![0i8; ql], vec![0i32; sl]);
    assert!(matches!(pack_i8(&wb, &mut qp, &mut sums), Err(Error::BadInput { .. })));
}
