//! The low-precision drivers' write-out (`kernels::lowp::writeout`): the write-out a kernel
//! carries for this CPU (AVX-512F where it has it) is bit-identical to the scalar one on every
//! ragged segment length 1..=32 (N = 1..=64: one or two column blocks), with and without a
//! bias, for every epilogue, bf16 and int8, on every micro-kernel this CPU runs; and
//! `Epilogue::residual_only` updates the residual bit-identically to `scaled_residual` while
//! the low-precision drivers never store `y`.

use ivggt_core::kernels::cpu::Cpu;
use ivggt_core::kernels::epilogue::{linear_then, Epilogue};
use ivggt_core::kernels::lowp::{
    bf16_scratch_len, i8_scratch_len, matmul_bf16_then, matmul_i8_then, pack_bf16_for, pack_i8_for, packed_bf16_len,
    packed_i8_len, Bf16Isa, I8Isa,
};
use ivggt_core::weights::{Linear, Matrix, WeightData};
use ivggt_core::{Parallel, Sequential};
use ivggt_suite::threads::OsThreads;
use ivggt_suite::rng::Rng;

fn cpu() -> Cpu {
    ivggt_cli::cpu::detect()
}

#[derive(Clone, Copy, Debug)]
enum Ep {
    None,
    Gelu,
    GeluRounded,
    Residual,
    ResidualOnly,
}
const EPS: [Ep; 5] = [Ep::None, Ep::Gelu, Ep::GeluRounded, Ep::Residual, Ep::ResidualOnly];

/// `product(ep, y)` with epilogue `which` on an `m × n` output at stride `ldy` (`y` started at
/// -7), returning `y` and the residual stream (stride `n + 5`, from `x0`).
fn run(which: Ep, m: usize, n: usize, ldy: usize, gamma: &[f32], x0: &[f32], product: &mut dyn FnMut(&Epilogue<'_>, &mut [f32])) -> (Vec<f32>, Vec<f32>) {
    let mut y = vec![-7.0f32; m * ldy];
    let mut x = x0.to_vec();
    match which {
        Ep::None => product(&Epilogue::None, &mut y),
        Ep::Gelu => product(&Epilogue::Gelu, &mut y),
        Ep::GeluRounded => product(&Epilogue::GeluRounded, &mut y),
        Ep::Residual => product(&Epilogue::scaled_residual(&mut x, n + 5, gamma), &mut y),
        Ep::ResidualOnly => product(&Epilogue::residual_only(&mut x, n + 5, gamma), &mut y),
    }
    (y, x)
}

fn assert_bits(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert_eq!(g.to_bits(), w.to_bits(), "{what}[{i}]: {g} vs {w}");
    }
}

#[test]
fn the_cpus_write_out_is_bit_identical_to_the_scalar_one_on_ragged_segments() {
    let cpu = cpu();
    let mut rng = Rng(0x5eed_0fa1_15e9);
    let (m, k) = (5, 70);
    let mut runs = 0;
    let mut wide = 0;
    for n in 1..=64 {
        let x = rng.vec(m * k, 2.0);
        let wf = rng.vec(n * k, 0.5);
        let b = rng.vec(n, 1.0);
        let gamma = rng.vec(n, 0.3);
        let x0 = rng.vec(m * (n + 5), 1.0);
        let ldy = n + 3;
        let q: Vec<i8> = (0..n * k).map(|_| (rng.next() * 127.4).round() as i8).collect();
        let sw = rng.vec(n, 0.01);
        let fmat = Matrix { data: WeightData::F32(&wf), rows: n, cols: k, k_major: false };
        let qmat = Matrix { data: WeightData::I8 { q: &q, scale: &sw }, rows: n, cols: k, k_major: false };
        let par: &dyn Parallel = if n % 2 == 0 { &OsThreads(2) } else { &Sequential };
        for which in EPS {
            for bias in [Some(&b[..]), None] {
                for kern in Bf16Isa::ALL.iter().filter_map(|i| i.kernel(&cpu)) {
                    let reference = kern.with_scalar_writeout();
                    wide += (kern.writeout().name() != "scalar") as usize;
                    let mut packed = vec![0u16; packed_bf16_len(n, k)];
                    let pw = pack_bf16_for(&kern, &fmat, &mut packed).unwrap();
                    let mut scratch = vec![f32::NAN; bf16_scratch_len(m, k)];
                    let mut out = |kern| run(which, m, n, ldy, &gamma, &x0, &mut |ep, y| matmul_bf16_then(par, kern, &x, m, &pw, bias, ep, y, ldy, &mut scratch).unwrap());
                    let (got, want) = (out(&kern), out(&reference));
                    let what = format!("{} {which:?} n={n} bias={}", kern.name(), bias.is_some());
                    assert_bits(&got.0, &want.0, &format!("{what} y"));
                    assert_bits(&got.1, &want.1, &format!("{what} residual"));
                    runs += 1;
                }
                for kern in I8Isa::ALL.iter().filter_map(|i| i.kernel(&cpu)) {
                    let reference = kern.with_scalar_writeout();
                    let (ql, sl) = packed_i8_len(n, k);
                    let (mut pq, mut sums) = (vec![0i8; ql], vec![0i32; sl]);
                    let pw = pack_i8_for(&kern, &qmat, &mut pq, &mut sums).unwrap();
                    let mut scratch = vec![f32::NAN; i8_scratch_len(m, k)];
                    let mut out = |kern| run(which, m, n, ldy, &gamma, &x0, &mut |ep, y| matmul_i8_then(par, kern, &x, m, &pw, bias, ep, y, ldy, &mut scratch).unwrap());
                    let (got, want) = (out(&kern), out(&reference));
                    let what = format!("{} {which:?} n={n} bias={}", kern.name(), bias.is_some());
                    assert_bits(&got.0, &want.0, &format!("{what} y"));
                    assert_bits(&got.1, &want.1, &format!("{what} residual"));
                    runs += 1;
                }
            }
        }
    }
    assert!(runs >= 64 * 5 * 2 * 2, "the scalar kernels must always run");
    #[cfg(target_arch = "x86_64")]
    if cpu.avx512f {
        assert!(wide > 0, "an AVX-512F CPU must get the AVX-512 write-out");
    }
    let _ = wide;
}

#[test]
fn residual_only_updates_the_residual_as_scaled_residual_and_the_lowp_drivers_leave_y_alone() {
    let cpu = cpu();
    let mut rng = Rng(0xdead_10cc_0b0e);
    for (m, k, n) in [(1, 1, 1), (7, 33, 17), (33, 70, 65), (45, 96, 100)] {
        let x = rng.vec(m * k, 2.0);
        let wf = rng.vec(n * k, 0.5);
        let b = rng.vec(n, 1.0);
        let gamma = rng.vec(n, 0.3);
        let x0 = rng.vec(m * (n + 5), 1.0);
        let ldy = n + 3;
        let fmat = Matrix { data: WeightData::F32(&wf), rows: n, cols: k, k_major: false };
        for kern in Bf16Isa::ALL.iter().filter_map(|i| i.kernel(&cpu)) {
            let mut packed = vec![0u16; packed_bf16_len(n, k)];
            let pw = pack_bf16_for(&kern, &fmat, &mut packed).unwrap();
            let mut scratch = vec![f32::NAN; bf16_scratch_len(m, k)];
            let mut out = |which| run(which, m, n, ldy, &gamma, &x0, &mut |ep, y| matmul_bf16_then(&OsThreads(2), &kern, &x, m, &pw, Some(&b), ep, y, ldy, &mut scratch).unwrap());
            let (only, full) = (out(Ep::ResidualOnly), out(Ep::Residual));
            assert_bits(&only.1, &full.1, &format!("{} ({m}, {k}, {n}) residual", kern.name()));
            assert!(only.0.iter().all(|v| *v == -7.0), "{}: y was stored", kern.name());
        }
        // The f32 GEMM accumulates in `y`; its residual is the same as with `scaled_residual`.
        let lin = Linear { w: fmat, b: Some(&b), packed: None };
        let mut scratch = vec![0f32; 1 << 20];
        let mut out = |which| run(which, m, n, ldy, &gamma, &x0, &mut |ep, y| linear_then(&Sequential, &x, m, &lin, ep, y, ldy, &mut scratch).unwrap());
        let (only, full) = (out(Ep::ResidualOnly), out(Ep::Residual));
        assert_bits(&only.1, &full.1, &format!("f32 ({m}, {k}, {n}) residual"));
    }
}
