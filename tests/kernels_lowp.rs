//! Low-precision GEMM (`kernels::lowp`): every micro-kernel this CPU runs against a naive
//! reference written here from the definitions, on ragged shapes (M, N, K not multiples of
//! the 32 × 32 block or of the 32 / 64 K granularity), on 1 and 2 real threads.
//!
//! - bf16, scalar and AVX512-BF16: bit-identical to the reference, which adds each K pair's
//!   odd product then its even one, rounding each sum to f32 and flushing subnormals, as
//!   Intel specifies `vdpbf16ps`.
//! - bf16, AMX: Intel does not specify the order of the tile unit's internal sums, so it is
//!   held to the exact-arithmetic bound `|y − Σ a·b| ≤ γ_kp · Σ|a·b|` (`γ_n = n·u / (1 − n·u)`,
//!   `u = 2⁻²⁴`: any order of `kp` rounded additions of exact products stays within it; an
//!   indexing or tail bug is off by a whole product), and bit-identical on small integers,
//!   whose sums are exact in any order.
//! - int8, every kernel: i32 sums are exact, so bit-identical to the reference, including the
//!   extreme ±127 values where `vpdpbusd`'s unsigned offset wraps.
//!
//! The tests print the paths this CPU could not run (the CPUs of CI machines vary).

use half::bf16;
use ivggt_core::kernels::cpu::Cpu;
use ivggt_core::kernels::dispatch::ComputeContext;
use ivggt_core::kernels::lowp::{
    bf16_scratch_len, i8_scratch_len, matmul_bf16, matmul_i8, pack_bf16, pack_i8, packed_bf16_len,
    packed_i8_len, Bf16Isa, Bf16Kernel, I8Isa, I8Kernel,
};
use ivggt_core::weights::{Matrix, WeightData};
use ivggt_core::{Error, Parallel, Sequential};

/// Runs each task on its own OS thread, so per-thread state (the AMX tile configuration) is
/// exercised as under a real pool.
struct Threads(usize);
impl Parallel for Threads {
    fn threads(&self) -> usize {
        self.0
    }
    fn run(&self, tasks: usize, job: &(dyn Fn(usize) + Sync)) {
        std::thread::scope(|s| {
            for t in 0..tasks {
                s.spawn(move || job(t));
            }
        });
    }
}

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    fn vec(&mut self, n: usize, amp: f32) -> Vec<f32> {
        (0..n).map(|_| self.next() * amp).collect()
    }
    fn ints(&mut self, n: usize, max: i32) -> Vec<f32> {
        (0..n).map(|_| (self.next() * (max as f32 + 0.5)).round()).collect()
    }
}

/// The CPU with the AMX permission requested as `ivggt` does.
fn cpu() -> Cpu {
    Cpu::detect(ivggt_cli::cpu::request_amx_tiles())
}

/// (M, K, N): ragged everywhere, plus whole blocks and K = 0; K above one 512-byte chunk, N
/// above one group of 4 column blocks per task, and (K = 4100) M above one row block.
const SHAPES: [(usize, usize, usize); 11] = [
    (1, 1, 1),
    (3, 5, 7),
    (7, 33, 17),
    (33, 70, 65),
    (45, 31, 100),
    (64, 64, 64),
    (70, 130, 33),
    (5, 0, 9),
    (100, 257, 40),
    (37, 600, 300),
    (100, 4100, 40),
];

fn bf16_kernels(cpu: &Cpu) -> Vec<(Bf16Isa, Bf16Kernel)> {
    let mut out = vec![];
    for isa in Bf16Isa::ALL {
        match isa.kernel(cpu) {
            Some(k) => out.push((isa, k)),
            None => eprintln!("lowp: bf16 path `{}` not available on this CPU: not run", isa.name()),
        }
    }
    out
}

fn i8_kernels(cpu: &Cpu) -> Vec<I8Kernel> {
    let mut out = vec![];
    for isa in I8Isa::ALL {
        match isa.kernel(cpu) {
            Some(k) => out.push(k),
            None => eprintln!("lowp: int8 path `{}` not available on this CPU: not run", isa.name()),
        }
    }
    out
}

fn bf(x: f32) -> f32 {
    bf16::from_f32(x).to_f32()
}

/// Flush to zero keeping the sign (the bf16 instructions' FTZ).
fn ftz(x: f32) -> f32 {
    if x.is_subnormal() {
        0.0f32.copysign(x)
    } else {
        x
    }
}

/// `vdpbf16ps` order: per K pair (zero-padded to 32), odd product first, each sum rounded.
fn bf16_reference(x: &[f32], w: &[f32], m: usize, k: usize, n: usize, b: Option<&[f32]>) -> Vec<f32> {
    let kp = k.div_ceil(32) * 32;
    let at = |v: &[f32], row: usize, i: usize| if i < k { bf(v[row * k + i]) } else { 0.0 };
    let mut y = vec![0.0; m * n];
    for r in 0..m {
        for c in 0..n {
            let mut acc = 0.0f32;
            for p in (0..kp).step_by(2) {
                acc = ftz(acc + at(x, r, p + 1) * at(w, c, p + 1));
                acc = ftz(acc + at(x, r, p) * at(w, c, p));
            }
            y[r * n + c] = acc + b.map_or(0.0, |b| b[c]);
        }
    }
    y
}

/// Exact (f64) sums of the bf16 products and of their magnitudes.
fn bf16_exact(x: &[f32], w: &[f32], m: usize, k: usize, n: usize) -> (Vec<f64>, Vec<f64>) {
    let (mut s, mut a) = (vec![0.0; m * n], vec![0.0; m * n]);
    for r in 0..m {
        for c in 0..n {
            for i in 0..k {
                let p = bf(x[r * k + i]) as f64 * bf(w[c * k + i]) as f64;
                s[r * n + c] += p;
                a[r * n + c] += p.abs();
            }
        }
    }
    (s, a)
}

fn run_bf16(
    par: &dyn Parallel,
    kern: &Bf16Kernel,
    x: &[f32],
    w: &[f32],
    (m, k, n): (usize, usize, usize),
    bias: Option<&[f32]>,
) -> Vec<f32> {
    let mat = Matrix { data: WeightData::F32(w), rows: n, cols: k, k_major: false };
    let mut packed = vec![0u16; packed_bf16_len(n, k)];
    let pw = pack_bf16(&mat, &mut packed).unwrap();
    let mut scratch = vec![f32::NAN; bf16_scratch_len(m, k)];
    // Stride above N: the columns past N must stay untouched.
    let ldy = n + 3;
    let mut y = vec![-7.0f32; m * ldy];
    matmul_bf16(par, kern, x, m, &pw, bias, &mut y, ldy, &mut scratch).unwrap();
    for r in 0..m {
        assert!(y[r * ldy + n..(r + 1) * ldy].iter().all(|&v| v == -7.0), "{}: wrote past N", kern.name());
    }
    (0..m).flat_map(|r| y[r * ldy..r * ldy + n].to_vec()).collect()
}

#[test]
fn bf16_scalar_and_avx512_are_bit_identical_to_the_reference() {
    let cpu = cpu();
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    let mut checked = 0;
    for shape @ (m, k, n) in SHAPES {
        let (x, w, b) = (rng.vec(m * k, 2.0), rng.vec(n * k, 0.5), rng.vec(n, 1.0));
        for bias in [None, Some(&b[..])] {
            let want = bf16_reference(&x, &w, m, k, n, bias);
            for (isa, kern) in bf16_kernels(&cpu) {
                if isa == Bf16Isa::AmxBf16 {
                    continue;
                }
                for par in [&Sequential as &dyn Parallel, &Threads(2)] {
                    let got = run_bf16(par, &kern, &x, &w, shape, bias);
                    for (i, (g, e)) in got.iter().zip(&want).enumerate() {
                        assert_eq!(g.to_bits(), e.to_bits(), "{} {shape:?} at {i}: {g} vs {e}", kern.name());
                    }
                    checked += 1;
                }
            }
        }
    }
    assert!(checked >= SHAPES.len() * 4, "the scalar path must always run");
}

#[test]
fn bf16_amx_is_within_the_exact_sum_bound_and_exact_on_integers() {
    let cpu = cpu();
    let Some(kern) = Bf16Isa::AmxBf16.kernel(&cpu) else {
        eprintln!("lowp: bf16 path `amx-bf16` not available on this CPU (amx hardware: {}): not run", cpu.amx_hardware);
        return;
    };
    let mut rng = Rng(0x2545_f491_4f6c_dd1d);
    let u = 2f64.powi(-24);
    let mut same_as_sequential = true;
    let mut worst = 0.0f64;
    for shape @ (m, k, n) in SHAPES.into_iter().chain([(130, 1030, 70)]) {
        let (x, w) = (rng.vec(m * k, 2.0), rng.vec(n * k, 0.5));
        let kp = k.div_ceil(32) * 32;
        let gamma = kp as f64 * u / (1.0 - kp as f64 * u);
        let (exact, mag) = bf16_exact(&x, &w, m, k, n);
        let seq = bf16_reference(&x, &w, m, k, n, None);
        for par in [&Sequential as &dyn Parallel, &Threads(2)] {
            let got = run_bf16(par, &kern, &x, &w, shape, None);
            for i in 0..m * n {
                let err = (got[i] as f64 - exact[i]).abs();
                assert!(err <= gamma * mag[i], "amx-bf16 {shape:?} at {i}: {} vs exact {} (bound {})", got[i], exact[i], gamma * mag[i]);
                same_as_sequential &= got[i].to_bits() == seq[i].to_bits();
                if mag[i] > 0.0 {
                    worst = worst.max(err / (gamma * mag[i]));
                }
            }
        }
        // Integers in [-8, 8]: every partial sum is an integer below 2^24, exact in any order.
        let (xi, wi) = (rng.ints(m * k, 8), rng.ints(n * k, 8));
        let want = bf16_reference(&xi, &wi, m, k, n, None);
        for par in [&Sequential as &dyn Parallel, &Threads(2)] {
            let got = run_bf16(par, &kern, &xi, &wi, shape, None);
            for (i, (g, e)) in got.iter().zip(&want).enumerate() {
                assert_eq!(g.to_bits(), e.to_bits(), "amx-bf16 integers {shape:?} at {i}: {g} vs {e}");
            }
        }
    }
    eprintln!("lowp: amx-bf16 on random data: bit-identical to vdpbf16ps order: {same_as_sequential}; worst error {worst:.3} of the bound");
}

/// The int8 path's definition: per-row symmetric quantisation, exact i32 sums.
fn i8_reference(x: &[f32], q: &[i8], sw: &[f32], m: usize, k: usize, n: usize, b: Option<&[f32]>) -> Vec<f32> {
    let mut y = vec![0.0; m * n];
    for r in 0..m {
        let row = &x[r * k..(r + 1) * k];
        let amax = row.iter().fold(0.0f32, |a, v| a.max(v.abs()));
        let (s, inv) = if amax > 0.0 { (amax / 127.0, 127.0 / amax) } else { (0.0, 0.0) };
        let qa: Vec<i32> = row.iter().map(|v| ((v * inv).round_ties_even() as i32).clamp(-127, 127)).collect();
        for c in 0..n {
            let acc: i32 = (0..k).map(|i| qa[i] * q[c * k + i] as i32).sum();
            y[r * n + c] = acc as f32 * (s * sw[c]) + b.map_or(0.0, |b| b[c]);
        }
    }
    y
}

fn run_i8(
    par: &dyn Parallel,
    kern: &I8Kernel,
    x: &[f32],
    mat: &Matrix<'_>,
    m: usize,
    bias: Option<&[f32]>,
) -> Vec<f32> {
    let (n, k) = (mat.rows, mat.cols);
    let (ql, sl) = packed_i8_len(n, k);
    let (mut q, mut sums) = (vec![0i8; ql], vec![0i32; sl]);
    let pw = pack_i8(mat, &mut q, &mut sums).unwrap();
    let mut scratch = vec![f32::NAN; i8_scratch_len(m, k)];
    let mut y = vec![0.0f32; m * n];
    matmul_i8(par, kern, x, m, &pw, bias, &mut y, n, &mut scratch).unwrap();
    y
}

#[test]
fn int8_paths_are_bit_identical_to_the_reference() {
    let cpu = cpu();
    let kernels = i8_kernels(&cpu);
    let mut rng = Rng(0x1234_5678_9abc_def1);
    let extremes = [(40, 4096, 33)];
    for shape @ (m, k, n) in SHAPES.into_iter().chain(extremes) {
        let extreme = k == 4096;
        // Extremes: every activation quantises to ±127 and every weight is ±127, the largest
        // sums `vpdpbusd`'s offset form must wrap back from.
        let x: Vec<f32> = if extreme { rng.vec(m * k, 1.0).iter().map(|v| v.signum()).collect() } else { rng.vec(m * k, 3.0) };
        let q: Vec<i8> = (0..n * k)
            .map(|_| if extreme { (rng.next().signum() * 127.0) as i8 } else { (rng.next() * 127.4).round() as i8 })
            .collect();
        let sw = rng.vec(n, 0.01);
        let b = rng.vec(n, 1.0);
        let want = i8_reference(&x, &q, &sw, m, k, n, Some(&b));
        // Both storage orientations pack to the same thing.
        let qt: Vec<i8> = (0..k * n).map(|i| q[(i % n) * k + i / n]).collect();
        let rows = Matrix { data: WeightData::I8 { q: &q, scale: &sw }, rows: n, cols: k, k_major: false };
        let cols = Matrix { data: WeightData::I8 { q: &qt, scale: &sw }, rows: n, cols: k, k_major: true };
        for kern in &kernels {
            for (mat, par) in [(&rows, &Sequential as &dyn Parallel), (&cols, &Threads(2))] {
                let got = run_i8(par, kern, &x, mat, m, Some(&b));
                for (i, (g, e)) in got.iter().zip(&want).enumerate() {
                    assert_eq!(g.to_bits(), e.to_bits(), "{} {shape:?} at {i}: {g} vs {e}", kern.name());
                }
            }
        }
    }
}

#[test]
fn the_context_names_the_fastest_kernel_this_cpu_runs() {
    let cpu = cpu();
    let ctx = ComputeContext::new(cpu);
    let bf16 = if cpu.amx_bf16 {
        "amx-bf16"
    } else if cpu.avx512_bf16 {
        "avx512-bf16"
    } else {
        "scalar"
    };
    let i8 = if cpu.amx_int8 {
        "amx-int8"
    } else if cpu.avx512_vnni {
        "avx512-vnni"
    } else {
        "scalar"
    };
    assert_eq!((ctx.gemm_bf16().name(), ctx.gemm_i8().name()), (bf16, i8));
    let scalar = ComputeContext::scalar();
    assert_eq!((scalar.gemm_bf16().name(), scalar.gemm_i8().name()), ("scalar", "scalar"));
    // Without the tile permission, no AMX kernel is offered.
    let ungranted = ComputeContext::new(Cpu::detect(false));
    assert!(!ungranted.gemm_bf16().name().starts_with("amx") && !ungranted.gemm_i8().name().starts_with("amx"));
    eprintln!("lowp: this CPU: {cpu:?}; context: gemm bf16 `{bf16}`, gemm int8 `{i8}`");
}

#[test]
fn bad_buffers_and_weights_are_refused_with_clear_errors() {
    let kern = Bf16Isa::Scalar.kernel(&Cpu::SCALAR).unwrap();
    let w = vec![0.5f32; 8 * 10];
    let mat = Matrix { data: WeightData::F32(&w), rows: 8, cols: 10, k_major: false };
    let mut small = vec![0u16; packed_bf16_len(8, 10) - 1];
    let e = pack_bf16(&mat, &mut small).unwrap_err();
    assert_eq!(e.to_string(), "lowp::pack_bf16: destination too small: needs 1024, got 1023");
    let mut packed = vec![0u16; packed_bf16_len(8, 10)];
    let pw = pack_bf16(&mat, &mut packed).unwrap();
    let x = vec![1.0f32; 3 * 10];
    let mut y = vec![0.0f32; 3 * 8];
    let mut scratch = vec![0.0f32; bf16_scratch_len(3, 10) - 1];
    let e = matmul_bf16(&Sequential, &kern, &x, 3, &pw, None, &mut y, 8, &mut scratch).unwrap_err();
    assert_eq!(e, Error::BufferTooSmall { what: "lowp::matmul_bf16: scratch", needed: 512, got: 511 });
    let mut scratch = vec![0.0f32; bf16_scratch_len(3, 10)];
    let e = matmul_bf16(&Sequential, &kern, &x, 3, &pw, None, &mut y, 7, &mut scratch).unwrap_err();
    assert_eq!(e.to_string(), "bad input: lowp: output stride below the output width");
    let e = matmul_bf16(&Sequential, &kern, &x[..29], 3, &pw, None, &mut y, 8, &mut scratch).unwrap_err();
    assert_eq!(e.to_string(), "lowp: input rows too small: needs 30, got 29");
    let e = matmul_bf16(&Sequential, &kern, &x, 3, &pw, Some(&[0.0; 7]), &mut y, 8, &mut scratch).unwrap_err();
    assert_eq!(e.to_string(), "lowp: bias too small: needs 8, got 7");
    let e = matmul_bf16(&Sequential, &kern, &x, 3, &pw, None, &mut y[..23], 8, &mut scratch).unwrap_err();
    assert_eq!(e.to_string(), "lowp: output too small: needs 24, got 23");

    // Each precision takes only its own weights.
    let (q, s) = (vec![1i8; 80], vec![1.0f32; 8]);
    let qmat = Matrix { data: WeightData::I8 { q: &q, scale: &s }, rows: 8, cols: 10, k_major: false };
    let e = pack_bf16(&qmat, &mut packed).unwrap_err();
    assert_eq!(e.to_string(), "bad input: lowp::pack_bf16: int8 weights run on the int8 path");
    let (ql, sl) = packed_i8_len(8, 10);
    let (mut pq, mut ps) = (vec![0i8; ql], vec![0i32; sl]);
    let e = pack_i8(&mat, &mut pq, &mut ps).unwrap_err();
    assert_eq!(e.to_string(), "bad input: lowp::pack_i8: weights must be int8");
    let e = pack_i8(&qmat, &mut pq[..ql - 1], &mut ps).unwrap_err();
    assert_eq!(e.to_string(), "lowp::pack_i8: destination too small: needs 2048, got 2047");
    let short = Matrix { data: WeightData::I8 { q: &q, scale: &s[..7] }, ..qmat };
    let e = pack_i8(&short, &mut pq, &mut ps).unwrap_err();
    assert_eq!(e.to_string(), "lowp::pack_i8: weight scales too small: needs 8, got 7");
    let pw = pack_i8(&qmat, &mut pq, &mut ps).unwrap();
    let ik = I8Isa::Scalar.kernel(&Cpu::SCALAR).unwrap();
    let mut scratch = vec![0.0f32; i8_scratch_len(3, 10) - 1];
    let e = matmul_i8(&Sequential, &ik, &x, 3, &pw, None, &mut y, 8, &mut scratch).unwrap_err();
    assert_eq!(e.to_string(), "lowp::matmul_i8: scratch too small: needs 515, got 514");
}

/// Convolutions on packed weights (`conv2d` / `conv_transpose` with `Linear::packed`, as the
/// packed model's DPT heads and patch embedding run): the driver reads the im2col rows (tap-major
/// for `cin ≥ k`, torch's order below) in row blocks as large as the scratch allows, and the
/// weights' K is permuted to match at packing. int8: i32 sums and the row maximum do not depend
/// on K's order, so the result is bit-identical to a reference on torch-order im2col rows; bf16:
/// within the exact-sum bound of `bf16(x) · bf16(w)` (every kernel, any order).
#[test]
fn convolutions_on_packed_weights_match_the_reference() {
    use ivggt_core::kernels::conv::{conv2d, conv_taps, conv_transpose, ConvShape};
    use ivggt_core::kernels::lowp::{pack_bf16_taps, pack_i8_taps, PackedGemm};
    use ivggt_core::weights::Linear;
    let cpu = cpu();
    let mut rng = Rng(0xc0de);
    let rb = |v: f32| bf16::from_f32(v).to_f32() as f64;
    // (h, w, cin, cout, k, stride, pad): tap-major 3x3 (stride 1 and 2), 1x1, a torch-order
    // 14x14 patch embedding on 3 channels.
    for &(h, w, cin, cout, k, stride, pad) in &[(9, 7, 5, 6, 3, 1, 1), (10, 11, 8, 33, 3, 2, 1), (6, 5, 40, 17, 1, 1, 0), (28, 42, 3, 20, 14, 14, 0)] {
        let s = ConvShape { h, w, cin, k, stride, pad };
        let (oh, ow) = s.out_hw();
        let kk = cin * k * k;
        let x = rng.vec(h * w * cin, 1.0);
        let wf = rng.vec(cout * kk, 0.5);
        let bias = rng.vec(cout, 1.0);
        // torch-order im2col row of output pixel r: (ci, ky, kx).
        let row = |r: usize| -> Vec<f32> {
            let (oy, ox) = (r / ow, r % ow);
            let mut v = vec![0f32; kk];
            for ci in 0..cin {
                for ky in 0..k {
                    for kx in 0..k {
                        let (iy, ix) = ((oy * stride + ky) as isize - pad as isize, (ox * stride + kx) as isize - pad as isize);
                        if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                            v[(ci * k + ky) * k + kx] = x[(iy as usize * w + ix as usize) * cin + ci];
                        }
                    }
                }
            }
            v
        };
        let taps = conv_taps(cin, k);
        // Scratch for a few 32-row blocks only, so the row blocking is exercised.
        let scratch_len = |per: usize| per * 2 + 7;
        // int8.
        let sw: Vec<f32> = (0..cout).map(|c| wf[c * kk..(c + 1) * kk].iter().fold(0f32, |m, v| m.max(v.abs())) / 127.0).collect();
        let q: Vec<i8> = wf.iter().enumerate().map(|(i, v)| (v / sw[i / kk]).round() as i8).collect();
        let wq = Matrix { data: WeightData::I8 { q: &q, scale: &sw }, rows: cout, cols: kk, k_major: false };
        let mut want = vec![0f32; oh * ow * cout];
        for r in 0..oh * ow {
            let v = row(r);
            let amax = v.iter().fold(0f32, |m, x| m.max(x.abs()));
            let (sa, inv) = if amax > 0.0 { (amax / 127.0, 127.0 / amax) } else { (0.0, 0.0) };
            let qa: Vec<i32> = v.iter().map(|x| ((x * inv).round_ties_even() as i32).clamp(-127, 127)).collect();
            for c in 0..cout {
                let acc: i32 = qa.iter().zip(&q[c * kk..(c + 1) * kk]).map(|(a, w)| a * *w as i32).sum();
                want[r * cout + c] = acc as f32 * (sa * sw[c]) + bias[c];
            }
        }
        for kernel in i8_kernels(&cpu) {
            let (ql, sl) = packed_i8_len(cout, kk);
            let (mut qp, mut sums) = (vec![0i8; ql], vec![0i32; sl]);
            let packed = pack_i8_taps(&wq, taps, &mut qp, &mut sums).unwrap();
            let lin = Linear { w: wq, b: Some(&bias), packed: Some(PackedGemm::I8(packed, kernel)) };
            for par in [&Threads(1) as &dyn Parallel, &Threads(2)] {
                let mut out = vec![f32::NAN; oh * ow * cout];
                let mut scratch = vec![0f32; scratch_len(i8_scratch_len(32, kk))];
                conv2d(par, &x, s, &lin, &mut out, &mut scratch).unwrap();
                for (i, (g, e)) in out.iter().zip(&want).enumerate() {
                    assert_eq!(g.to_bits(), e.to_bits(), "int8 {} conv {h}x{w} cin {cin} k {k} s {stride} at {i}: {g} vs {e}", kernel.name());
                }
            }
        }
        // bf16.
        let wm = Matrix { data: WeightData::F32(&wf), rows: cout, cols: kk, k_major: false };
        for (_, kernel) in bf16_kernels(&cpu) {
            let mut wp = vec![0u16; packed_bf16_len(cout, kk)];
            let packed = pack_bf16_taps(&wm, taps, &mut wp).unwrap();
            let lin = Linear { w: wm, b: Some(&bias), packed: Some(PackedGemm::Bf16(packed, kernel)) };
            let mut out = vec![f32::NAN; oh * ow * cout];
            let mut scratch = vec![0f32; scratch_len(bf16_scratch_len(32, kk))];
            conv2d(&Threads(2), &x, s, &lin, &mut out, &mut scratch).unwrap();
            let gamma = {
                let nu = kk.div_ceil(32) as f64 * 32.0 * 2f64.powi(-24);
                nu / (1.0 - nu)
            };
            for r in 0..oh * ow {
                let v = row(r);
                for c in 0..cout {
                    let terms = v.iter().zip(&wf[c * kk..(c + 1) * kk]).map(|(a, w)| rb(*a) * rb(*w));
                    let (exact, abs) = terms.fold((0f64, 0f64), |(e, a), t| (e + t, a + t.abs()));
                    let got = (out[r * cout + c] - bias[c]) as f64;
                    // The bias add rounds once more: half an ulp of the output.
                    let tol = gamma * abs + (out[r * cout + c].abs() as f64) * 2f64.powi(-23);
                    assert!((got - exact).abs() <= tol, "bf16 {} conv {h}x{w} cin {cin} k {k} at ({r},{c}): {got} vs {exact} (tol {tol:.2e})", kernel.name());
                }
            }
        }
    }
    // A transposed convolution (k = 2, f16 weights as files store them) on bf16.
    let (h, w, cin, cout, k) = (5, 6, 12, 7, 2);
    let x = rng.vec(h * w * cin, 1.0);
    let wt: Vec<half::f16> = rng.vec(cin * cout * k * k, 0.5).iter().map(|v| half::f16::from_f32(*v)).collect();
    let bias = rng.vec(cout, 1.0);
    let wm = Matrix { data: WeightData::F16(&wt), rows: cout * k * k, cols: cin, k_major: true };
    let mut plain = vec![0f32; h * k * w * k * cout];
    let lin = Linear::new(wm, Some(&bias));
    let mut scratch = vec![0f32; ivggt_core::kernels::conv::conv_transpose_scratch_len(2, h, w, cout, k)];
    conv_transpose(&Threads(2), &x, h, w, &lin, k, &mut plain, &mut scratch).unwrap();
    for (_, kernel) in bf16_kernels(&cpu) {
        let mut wp = vec![0u16; packed_bf16_len(cout * k * k, cin)];
        let packed = pack_bf16_taps(&wm, 1, &mut wp).unwrap();
        let lin = Linear { w: wm, b: Some(&bias), packed: Some(PackedGemm::Bf16(packed, kernel)) };
        let mut out = vec![f32::NAN; plain.len()];
        conv_transpose(&Threads(2), &x, h, w, &lin, k, &mut out, &mut scratch).unwrap();
        // Every output is one input pixel's product with one weight column: within bf16's
        // rounding of the f32 result (relative 2^-8 per operand, K = 12 terms).
        for iy in 0..h * k {
            for ix in 0..w * k {
                for co in 0..cout {
                    let i = (iy * w * k + ix) * cout + co;
                    let (pix, a, b) = ((iy / k) * w + ix / k, iy % k, ix % k);
                    let exact: f64 = (0..cin).map(|ci| rb(x[pix * cin + ci]) * rb(wt[((ci * cout + co) * k + a) * k + b].to_f32())).sum::<f64>() + bias[co] as f64;
                    assert!((out[i] as f64 - exact).abs() <= 1e-5 * (1.0 + exact.abs()), "bf16 {} conv_transpose at {i}: {} vs {exact}", kernel.name(), out[i]);
                    assert!((out[i] - plain[i]).abs() <= 2e-2 * (1.0 + plain[i].abs()), "bf16 conv_transpose far from f32 at {i}");
                }
            }
        }
    }
    // Too little scratch for one block of rows is an error, not a panic.
    let (ql, sl) = packed_i8_len(4, 27);
    let (q, sw) = (vec![1i8; 4 * 27], vec![1f32; 4]);
    let wq = Matrix { data: WeightData::I8 { q: &q, scale: &sw }, rows: 4, cols: 27, k_major: false };
    let (mut qp, mut sums) = (vec![0i8; ql], vec![0i32; sl]);
    let packed = pack_i8_taps(&wq, 9, &mut qp, &mut sums).unwrap();
    let lin = Linear { w: wq, b: None, packed: Some(PackedGemm::I8(packed, I8Isa::Scalar.kernel(&Cpu::SCALAR).unwrap())) };
    let s = ConvShape { h: 5, w: 5, cin: 3, k: 3, stride: 1, pad: 1 };
    let mut out = vec![0f32; 25 * 4];
    let err = conv2d(&Sequential, &vec![0f32; 75], s, &lin, &mut out, &mut [0f32; 3]).unwrap_err();
    assert!(matches!(err, Error::BufferTooSmall { what: "lowp: row-block scratch", .. }), "{err:?}");
}
