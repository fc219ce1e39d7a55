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
//! - bf16, aarch64 `bfmmla`: bit-identical to the Arm ARM's definition (round to odd, per K
//!   pair; see `bf16_bfmmla_is_bit_identical_to_the_arm_definition`).
//! - int8, every kernel (scalar, AVX-VNNI, AVX512-VNNI, AMX, SDOT, I8MM): i32 sums are exact,
//!   so bit-identical to the reference, including the extreme ±127 values where `vpdpbusd`'s
//!   unsigned offset wraps.
//!
//! - f16 (`lowp::f16`), scalar and aarch64 `fmlal`: bit-identical to f16 operands whose exact
//!   products are added to an f32 sum in K order.
//! - activation conversion (`lowp::convert`): the SIMD bf16 rounding and int8 quantisation
//!   bit-identical to the scalar ones (`half::bf16::from_f32`, the SDOT quantiser).
//!
//! Each kernel's weights are packed in its own layout (`pack_*_for`). Under qemu-aarch64
//! (`.ci/arm.sh`, `QEMU_CPU=max`) the aarch64 kernels run and must all be detected.
//!
//! The tests print the paths this CPU could not run (the CPUs of CI machines vary).

use half::{bf16, f16};
use ivggt_core::kernels::cpu::Cpu;
use ivggt_core::kernels::lowp::convert::RowConverter;
use ivggt_core::kernels::lowp::f16::{f16_scratch_len, matmul_f16, pack_f16, packed_f16_len, F16Isa};
use ivggt_core::kernels::dispatch::{Compute, ComputeContext};
use ivggt_core::kernels::epilogue::Epilogue;
use ivggt_core::kernels::lowp::{
    bf16_scratch_len, group_bytes_for, i8_scratch_len, matmul_bf16, matmul_bf16_then, matmul_i8, matmul_i8_then, pack_bf16,
    pack_bf16_for, pack_i8, pack_i8_for, packed_bf16_len, packed_i8_len, Bf16Isa, Bf16Kernel, I8Isa, I8Kernel,
};
use ivggt_core::weights::{Matrix, WeightData};
use ivggt_core::{Error, Parallel, Sequential};
use ivggt_suite::threads::OsThreads;
use ivggt_suite::rng::Rng;

/// The CPU as `ivggt` sees it: the AMX permission requested, aarch64 extensions detected.
fn cpu() -> Cpu {
    ivggt_cli::cpu::detect()
}

/// (M, K, N): ragged everywhere, plus whole blocks and K = 0; K above one 512-byte chunk, N
/// above one group of 4 column blocks per task, and (K = 4100) M above one row block. For the
/// AMX tile layout: M = 17 (the second 16-row tile of a block half padding), bf16 K = 96 (a
/// multiple of the 32-value K group but not of the 64-value conversion segment), N = 161; and
/// K = 4100 with N = 300, several groups of column blocks on one and two threads where the
/// whole K is one chunk (AMX and the x86 vector kernels: groups of half the L2 of weights, each
/// block written out at once), against the scalar kernel's 512-byte chunks.
const SHAPES: [(usize, usize, usize); 14] = [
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
    (17, 96, 47),
    (65, 160, 161),
    (40, 4100, 300),
];

/// Every kernel this CPU runs (each converting with the fastest converter it has), and the
/// scalar kernel once more with the scalar converter, which CPUs without AVX-512 use.
fn bf16_kernels(cpu: &Cpu) -> Vec<(Bf16Isa, Bf16Kernel)> {
    let mut out = vec![(Bf16Isa::Scalar, Bf16Isa::Scalar.kernel(&Cpu::SCALAR).unwrap())];
    for isa in Bf16Isa::ALL {
        match isa.kernel(cpu) {
            Some(k) => out.push((isa, k)),
            None => eprintln!("lowp: bf16 path `{}` not available on this CPU: not run", isa.name()),
        }
    }
    out
}

/// As [`bf16_kernels`].
fn i8_kernels(cpu: &Cpu) -> Vec<I8Kernel> {
    let mut out = vec![I8Isa::Scalar.kernel(&Cpu::SCALAR).unwrap()];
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
    let pw = pack_bf16_for(kern, &mat, &mut packed).unwrap();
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
                if matches!(isa, Bf16Isa::AmxBf16 | Bf16Isa::NeonBfmmla) {
                    continue;
                }
                for par in [&Sequential as &dyn Parallel, &OsThreads(2)] {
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
        for par in [&Sequential as &dyn Parallel, &OsThreads(2)] {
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
        for par in [&Sequential as &dyn Parallel, &OsThreads(2)] {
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
    let pw = pack_i8_for(kern, mat, &mut q, &mut sums).unwrap();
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
    let extremes = [(40, 4096, 33), (24, 1000, 40)];
    for shape @ (m, k, n) in SHAPES.into_iter().chain(extremes) {
        let extreme = extremes.contains(&shape);
        // Extremes: every activation quantises to ±127 and every weight is ±127, the largest
        // sums `vpdpbusd`'s offset form must wrap back from; in the second, weights of −128
        // too (the AVX2 kernel's `vpabsb` and the largest pairs its `vpmaddubsw` adds).
        let x: Vec<f32> = if extreme { rng.vec(m * k, 1.0).iter().map(|v| v.signum()).collect() } else { rng.vec(m * k, 3.0) };
        let q: Vec<i8> = (0..n * k)
            .map(|_| match shape {
                (40, ..) => (rng.next().signum() * 127.0) as i8,
                (24, ..) => [-128, -127, 127][(rng.next().abs() * 2.99) as usize],
                _ => (rng.next() * 127.4).round() as i8,
            })
            .collect();
        let sw = rng.vec(n, 0.01);
        let b = rng.vec(n, 1.0);
        let want = i8_reference(&x, &q, &sw, m, k, n, Some(&b));
        // Both storage orientations pack to the same thing.
        let qt: Vec<i8> = (0..k * n).map(|i| q[(i % n) * k + i / n]).collect();
        let rows = Matrix { data: WeightData::I8 { q: &q, scale: &sw }, rows: n, cols: k, k_major: false };
        let cols = Matrix { data: WeightData::I8 { q: &qt, scale: &sw }, rows: n, cols: k, k_major: true };
        for kern in &kernels {
            for (mat, par) in [(&rows, &Sequential as &dyn Parallel), (&cols, &OsThreads(2))] {
                let got = run_i8(par, kern, &x, mat, m, Some(&b));
                for (i, (g, e)) in got.iter().zip(&want).enumerate() {
                    assert_eq!(g.to_bits(), e.to_bits(), "{} {shape:?} at {i}: {g} vs {e}", kern.name());
                }
            }
        }
    }
}

/// `Cpu::dual_imul` is read off the vendor and family: checked against what Linux reads.
#[test]
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn two_integer_multiply_pipes_follow_the_amd_family() {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap();
    let field = |name: &str| {
        let line = info.lines().find(|l| l.split(':').next().is_some_and(|k| k.trim() == name)).unwrap();
        line.split(':').nth(1).unwrap().trim().to_string()
    };
    let amd = field("vendor_id") == "AuthenticAMD";
    let family: u32 = field("cpu family").parse().unwrap();
    let cpu = cpu();
    assert_eq!(cpu.dual_imul, cpu.avx2 && amd && family >= 0x19, "vendor {} family {family:#x}", field("vendor_id"));
    eprintln!("lowp: {} family {family:#x}: dual_imul {}", field("vendor_id"), cpu.dual_imul);
}

/// The driver's blocking reorders its loops, never an output's sum: K in 64- or 512-byte chunks
/// or whole, with groups of one column block up to 1 MB, gives the bits of each kernel's own
/// blocking, on one and two threads; a chunk that is not whole 64 bytes is refused.
#[test]
fn every_blocking_gives_the_same_bits() {
    let cpu = cpu();
    let mut rng = Rng(0x5851_f42d_4c95_7f2d);
    let blockings = [(64, 1 << 20), (512, 1 << 20), (0, 1), (0, 48 << 10), (0, 1 << 20)];
    let pars = [&Sequential as &dyn Parallel, &OsThreads(2)];
    for shape @ (m, k, n) in [(45, 1030, 100), (20, 4100, 70)] {
        let (x, w, b) = (rng.vec(m * k, 2.0), rng.vec(n * k, 0.5), rng.vec(n, 1.0));
        let q: Vec<i8> = w.iter().map(|&v| (v * 254.0) as i8).collect();
        let sc = rng.vec(n, 0.01);
        let qmat = Matrix { data: WeightData::I8 { q: &q, scale: &sc }, rows: n, cols: k, k_major: false };
        for (_, kern) in bf16_kernels(&cpu) {
            let want = run_bf16(&Sequential, &kern, &x, &w, shape, Some(&b));
            for ((kc, group), par) in blockings.into_iter().flat_map(|bl| pars.map(|p| (bl, p))) {
                let got = run_bf16(par, &kern.with_blocking(kc, group).unwrap(), &x, &w, shape, Some(&b));
                let same = got.iter().zip(&want).all(|(g, e)| g.to_bits() == e.to_bits());
                assert!(same, "{} {shape:?}: K chunk {kc} B, group {group} B changed the bits", kern.name());
            }
        }
        for kern in i8_kernels(&cpu) {
            let want = run_i8(&Sequential, &kern, &x, &qmat, m, Some(&b));
            for ((kc, group), par) in blockings.into_iter().flat_map(|bl| pars.map(|p| (bl, p))) {
                let got = run_i8(par, &kern.with_blocking(kc, group).unwrap(), &x, &qmat, m, Some(&b));
                let same = got.iter().zip(&want).all(|(g, e)| g.to_bits() == e.to_bits());
                assert!(same, "{} {shape:?}: K chunk {kc} B, group {group} B changed the bits", kern.name());
            }
        }
    }
    let e = Bf16Isa::Scalar.kernel(&Cpu::SCALAR).unwrap().with_blocking(100, 0).unwrap_err();
    assert_eq!(e.to_string(), "bad input: lowp: K chunk not a multiple of 64 bytes");
}

/// A one-chunk group keeps half the L2 of weights (512 kB when the size is unknown), and the L2
/// size the core reads off CPUID is the one Linux reports (where it reports one).
#[test]
fn one_chunk_groups_are_sized_by_this_cpus_l2() {
    assert_eq!(group_bytes_for(&Cpu::SCALAR), 512 * 1024);
    assert_eq!(group_bytes_for(&Cpu { l2_kib: 2048, ..Cpu::SCALAR }), 1024 * 1024);
    assert_eq!(group_bytes_for(&Cpu { l2_kib: 1024, ..Cpu::SCALAR }), 512 * 1024);
    let known = Cpu { l2_kib: 2048, ..Cpu::SCALAR };
    assert_eq!(known.intersect(Cpu::SCALAR).l2_kib, 2048, "an unknown size keeps the known one");
    assert_eq!(known.intersect(Cpu { l2_kib: 1024, ..Cpu::SCALAR }).l2_kib, 1024);
    let index2 = std::path::Path::new("/sys/devices/system/cpu/cpu0/cache/index2");
    let read = |f: &str| std::fs::read_to_string(index2.join(f)).ok().map(|s| s.trim().to_string());
    match (read("level").as_deref(), read("size")) {
        (Some("2"), Some(size)) => {
            let kib: u32 = size.strip_suffix('K').and_then(|s| s.parse().ok()).expect("sysfs size in K");
            assert_eq!(cpu().l2_kib, kib, "L2 from CPUID / the std side against sysfs");
            assert_eq!(Cpu::detect(false).l2_kib, if cfg!(target_arch = "x86_64") { kib } else { 0 });
        }
        _ => println!("no L2 size in sysfs here: the CPUID size is not cross-checked"),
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
    } else if cpu.bf16 {
        "neon-bfmmla"
    } else {
        "scalar"
    };
    let i8 = if cpu.amx_int8 {
        "amx-int8"
    } else if cpu.avx512_vnni {
        "avx512-vnni"
    } else if cpu.avx_vnni {
        "avx-vnni"
    } else if cpu.avx2 {
        "avx2"
    } else if cpu.i8mm {
        "neon-i8mm"
    } else if cpu.dotprod {
        "neon-sdot"
    } else {
        "scalar"
    };
    assert_eq!((ctx.gemm_bf16().name(), ctx.gemm_i8().name()), (bf16, i8));
    let f16 = if cpu.fhm { "neon-fhm" } else { "scalar" };
    let convert = if cpu.avx512_bf16 {
        "avx512-bf16"
    } else if cpu.avx512f {
        "avx512f"
    } else if cpu.avx2 {
        "avx2"
    } else {
        "scalar"
    };
    assert_eq!((ctx.gemm_f16().name(), ctx.convert().name()), (f16, convert));
    let scalar = ComputeContext::scalar();
    assert_eq!((scalar.gemm_bf16().name(), scalar.gemm_i8().name()), ("scalar", "scalar"));
    // Without the tile permission, no AMX kernel is offered.
    let ungranted = ComputeContext::new(Cpu::detect(false));
    assert!(!ungranted.gemm_bf16().name().starts_with("amx") && !ungranted.gemm_i8().name().starts_with("amx"));
    // A CPU with AVX-VNNI but no AVX-512 (Alder Lake) gets the ymm kernel; ARM without I8MM, SDOT.
    let alder = ComputeContext::new(cpu.intersect(Cpu { avx_vnni: true, dotprod: true, ..Cpu::SCALAR }));
    let want = if cpu.avx_vnni {
        "avx-vnni"
    } else if cpu.dotprod {
        "neon-sdot"
    } else {
        "scalar"
    };
    assert_eq!(alder.gemm_i8().name(), want);
    // A CPU with AVX2 and nothing newer (Zen 1–3, Skylake) gets the AVX2 kernel and converter.
    let zen2 = ComputeContext::new(cpu.intersect(Cpu { avx2: true, ..Cpu::SCALAR }));
    let want = if cpu.avx2 { "avx2" } else { "scalar" };
    assert_eq!((zen2.gemm_i8().name(), zen2.convert().name()), (want, want));
    // ... but `auto` keeps an int8 file in f32 there (no faster on Zen 1, measured), as without
    // SIMD, unless the cores multiply vector integers on two pipes (Zen 3: measured faster).
    assert_eq!(Compute::auto(&zen2, true), Compute::F32);
    let zen3 = ComputeContext::new(cpu.intersect(Cpu { avx2: true, dual_imul: true, ..Cpu::SCALAR }));
    let want = if cpu.avx2 && cpu.dual_imul { Compute::Int8 } else { Compute::F32 };
    assert_eq!(Compute::auto(&zen3, true), want);
    assert_eq!(Compute::auto(&ComputeContext::scalar(), true), Compute::F32);
    if ctx.gemm_i8().name() != "scalar" && (ctx.gemm_i8().name() != "avx2" || cpu.dual_imul) {
        assert_eq!(Compute::auto(&ctx, true), Compute::Int8);
    }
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

/// One rounding to odd of an exact value `hi + lo` (`hi` its nearest-even f32, `lo` the exact
/// remainder): truncate toward zero, then set the last bit if anything was cut off.
fn round_to_odd(hi: f32, lo: f32) -> f32 {
    if lo == 0.0 || !hi.is_finite() {
        return hi;
    }
    // `hi` was rounded away from zero when `lo` has the opposite sign: step back toward zero.
    let bits = if (lo < 0.0) != (hi < 0.0) { hi.to_bits() - 1 } else { hi.to_bits() };
    f32::from_bits(bits | 1)
}

/// `a + b` rounded to odd (Knuth's two-sum gives the exact remainder), flushed to zero when
/// subnormal (exact sums below 2⁻¹²⁶ never round up to it, so flushing before or after rounding
/// is the same).
fn add_odd(a: f32, b: f32) -> f32 {
    let s = a + b;
    let bb = s - a;
    let lo = (a - (s - bb)) + (b - bb);
    ftz(round_to_odd(s, lo))
}

/// A product of two bf16 values: exact in f32 (8 + 8 significant bits) unless it underflows,
/// when BFMul flushes it to zero.
fn mul_bf16(a: f32, b: f32) -> f32 {
    let p = a as f64 * b as f64;
    if p != 0.0 && p.abs() < f32::MIN_POSITIVE as f64 {
        0.0f32.copysign(p as f32)
    } else {
        p as f32
    }
}

/// The Arm ARM's BFMMLA (FEAT_BF16, FPCR.EBF = 0; `BFMatMulAdd` calling `BFDotAdd`), per
/// output: for each K pair in K order (K zero-padded to 32), `sum = R(sum + R(a₀b₀ + a₁b₁))`,
/// products exact, `R` round-to-odd with results flushed to zero (`BFRound`), subnormal
/// inputs flushed to zero (`BFUnpack`). FPCR is ignored.
fn bfmmla_reference(x: &[f32], w: &[f32], m: usize, k: usize, n: usize, b: Option<&[f32]>) -> Vec<f32> {
    let kp = k.div_ceil(32) * 32;
    let at = |v: &[f32], row: usize, i: usize| if i < k { ftz(bf(v[row * k + i])) } else { 0.0 };
    let mut y = vec![0.0; m * n];
    for r in 0..m {
        for c in 0..n {
            let mut acc = 0.0f32;
            for p in (0..kp).step_by(2) {
                let prod = add_odd(mul_bf16(at(x, r, p), at(w, c, p)), mul_bf16(at(x, r, p + 1), at(w, c, p + 1)));
                acc = add_odd(acc, prod);
            }
            y[r * n + c] = acc + b.map_or(0.0, |b| b[c]);
        }
    }
    y
}

#[test]
fn round_to_odd_reference_rounds_to_odd() {
    let u = 2f32.powi(-23);
    // 1 + 2⁻²⁴: nearest-even gives 1, round-to-odd the odd neighbour 1 + 2⁻²³.
    assert_eq!(add_odd(1.0, u / 2.0), 1.0 + u);
    assert_eq!(add_odd(-1.0, -u / 2.0), -1.0 - u);
    // 1 − 2⁻²⁵: below 1, truncated to 1 − 2⁻²⁴ (already odd).
    assert_eq!(add_odd(1.0, -u / 4.0), 1.0 - u / 2.0);
    // (1 + 2⁻²³) + 2⁻²⁴: nearest-even rounds up to 1 + 2⁻²², round-to-odd keeps 1 + 2⁻²³.
    assert_eq!(add_odd(1.0 + u, u / 2.0), 1.0 + u);
    // Exact sums are unchanged; results below 2⁻¹²⁶ flush to zero.
    assert_eq!(add_odd(1.5, 0.25), 1.75);
    assert_eq!(add_odd(f32::MIN_POSITIVE, -f32::MIN_POSITIVE / 2.0).to_bits(), 0);
    assert_eq!(mul_bf16(1e-20, 1e-20), 0.0);
}

#[test]
fn bf16_bfmmla_is_bit_identical_to_the_arm_definition() {
    let cpu = cpu();
    let Some(kern) = Bf16Isa::NeonBfmmla.kernel(&cpu) else {
        eprintln!("lowp: bf16 path `neon-bfmmla` not available on this CPU: not run");
        return;
    };
    let mut rng = Rng(0x5851_f42d_4c95_7f2d);
    let mut differs_from_nearest_even = 0usize;
    for shape @ (m, k, n) in SHAPES {
        let (mut x, w, b) = (rng.vec(m * k, 2.0), rng.vec(n * k, 0.5), rng.vec(n, 1.0));
        // Some tiny activations: their products underflow and must be flushed.
        for v in x.iter_mut().step_by(7) {
            *v *= 1e-36;
        }
        for bias in [None, Some(&b[..])] {
            let want = bfmmla_reference(&x, &w, m, k, n, bias);
            let nearest = bf16_reference(&x, &w, m, k, n, bias);
            for par in [&Sequential as &dyn Parallel, &OsThreads(2)] {
                let got = run_bf16(par, &kern, &x, &w, shape, bias);
                for (i, (g, e)) in got.iter().zip(&want).enumerate() {
                    assert_eq!(g.to_bits(), e.to_bits(), "neon-bfmmla {shape:?} at {i}: {g} vs {e}");
                }
            }
            differs_from_nearest_even += want.iter().zip(&nearest).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
        }
    }
    // The test tells the two roundings apart (else it could not catch a nearest-even kernel).
    assert!(differs_from_nearest_even > 1000, "{differs_from_nearest_even}");
    eprintln!("lowp: neon-bfmmla bit-identical to the Arm definition; {differs_from_nearest_even} outputs differ from vdpbf16ps's");
}

#[test]
fn weights_packed_for_another_layout_are_refused() {
    let cpu = cpu();
    let w = vec![0.5f32; 8 * 10];
    let mat = Matrix { data: WeightData::F32(&w), rows: 8, cols: 10, k_major: false };
    let (x, mut y) = (vec![1.0f32; 3 * 10], vec![0.0f32; 3 * 8]);
    let mut packed = vec![0u16; packed_bf16_len(8, 10)];
    let mut scratch = vec![0.0f32; bf16_scratch_len(3, 10).max(i8_scratch_len(3, 10))];
    let mut checked = 0;
    for (_, kern) in bf16_kernels(&cpu) {
        if kern.kgroup() != 2 {
            let pw = pack_bf16(&mat, &mut packed).unwrap();
            let e = matmul_bf16(&Sequential, &kern, &x, 3, &pw, None, &mut y, 8, &mut scratch).unwrap_err();
            assert_eq!(e.to_string(), "bad input: lowp::matmul_bf16: weights packed for another kernel's layout");
            checked += 1;
        }
    }
    let (q, s) = (vec![1i8; 80], vec![1.0f32; 8]);
    let qmat = Matrix { data: WeightData::I8 { q: &q, scale: &s }, rows: 8, cols: 10, k_major: false };
    let (ql, sl) = packed_i8_len(8, 10);
    let (mut pq, mut ps) = (vec![0i8; ql], vec![0i32; sl]);
    for kern in i8_kernels(&cpu) {
        if kern.kgroup() != 4 {
            let pw = pack_i8(&qmat, &mut pq, &mut ps).unwrap();
            let e = matmul_i8(&Sequential, &kern, &x, 3, &pw, None, &mut y, 8, &mut scratch).unwrap_err();
            assert_eq!(e.to_string(), "bad input: lowp::matmul_i8: weights packed for another kernel's layout");
            checked += 1;
        }
    }
    eprintln!("lowp: {checked} kernels with their own layout refused the pair/quad layout");
}

/// `.ci/arm.sh` runs this binary under `QEMU_CPU=max`, whose CPU has every extension: a
/// detection or registration bug must fail here rather than quietly skip the kernels.
#[test]
fn the_emulated_arm_cpu_runs_every_aarch64_kernel() {
    if !cfg!(target_arch = "aarch64") || std::env::var("QEMU_CPU").as_deref() != Ok("max") {
        eprintln!("lowp: not aarch64 under QEMU_CPU=max: not run");
        return;
    }
    let cpu = cpu();
    assert!(cpu.dotprod && cpu.i8mm && cpu.bf16 && cpu.fhm, "{cpu:?}");
    assert!(I8Isa::NeonSdot.kernel(&cpu).is_some() && I8Isa::NeonI8mm.kernel(&cpu).is_some());
    assert!(Bf16Isa::NeonBfmmla.kernel(&cpu).is_some());
    assert_eq!(F16Isa::best(&cpu).name(), "neon-fhm");
    let ctx = ComputeContext::new(cpu);
    assert_eq!((ctx.gemm_bf16().name(), ctx.gemm_i8().name()), ("neon-bfmmla", "neon-i8mm"));
    assert_eq!(ctx.gemm_f16().name(), "neon-fhm");
}

/// The converters this CPU runs, besides the scalar one (which is the definition).
fn converters(cpu: &Cpu) -> Vec<RowConverter> {
    let all = [
        Cpu { avx2: true, ..Cpu::SCALAR },
        Cpu { avx512f: true, ..Cpu::SCALAR },
        Cpu { avx512f: true, avx512_bf16: true, ..Cpu::SCALAR },
    ];
    let mut out: Vec<RowConverter> = vec![];
    for want in all {
        let c = RowConverter::new(&cpu.intersect(want));
        if c.name() == "scalar" {
            eprintln!("lowp: converter for {want:?} not available on this CPU: not run");
        } else if out.iter().all(|o| o.name() != c.name()) {
            out.push(c);
        }
    }
    out
}

/// Every f32 class: zeros, subnormals (which `vcvtneps2bf16` alone would flush), exact ties
/// (odd and even), overflow to infinity, infinities, quiet and signalling NaNs with payloads,
/// then random bit patterns.
fn conversion_inputs() -> Vec<f32> {
    let mut bits: Vec<u32> = vec![
        0, 0x8000_0000, 1, 0x8000_0001, 0x0000_8000, 0x0000_8001, 0x0001_8000, 0x007f_ffff, 0x807f_ffff,
        0x0080_0000, 0x3f80_8000, 0x3f81_8000, 0x3f80_7fff, 0x7f7f_ffff, 0xff7f_ffff, 0x7f7f_8000, 0x7f80_0000,
        0xff80_0000, 0x7fc0_0000, 0x7f80_0001, 0xff81_2345, 0x7fff_ffff,
    ];
    let mut r = 0x853c_49e6_748f_ea9bu64;
    for _ in 0..20_000 {
        r ^= r << 13;
        r ^= r >> 7;
        r ^= r << 17;
        bits.push((r >> 32) as u32);
    }
    bits.into_iter().map(f32::from_bits).collect()
}

#[test]
fn simd_bf16_conversion_matches_half_bit_for_bit() {
    let x = conversion_inputs();
    let want: Vec<u16> = x.iter().map(|v| bf16::from_f32(*v).to_bits()).collect();
    for conv in [RowConverter::scalar()].into_iter().chain(converters(&cpu())) {
        // Every tail length of a 16-lane block, and the K padding zeroed.
        for len in (x.len() - 17..=x.len()).chain([0, 1, 15, 16, 17]) {
            let mut got = vec![0xdeadu16; len + 9];
            conv.bf16_row(&x[..len], &mut got).unwrap();
            assert!(got[len..].iter().all(|&v| v == 0), "{}: padding not zeroed", conv.name());
            for (i, (g, e)) in got[..len].iter().zip(&want).enumerate() {
                assert_eq!(g, e, "{}: bf16 of {:#010x} at {i}", conv.name(), x[i].to_bits());
            }
        }
    }
}

#[test]
fn simd_int8_quantisation_matches_the_scalar_quantiser() {
    let scalar = RowConverter::scalar();
    let mut rng = Rng(0x6a09_e667_f3bc_c908);
    let mut rows: Vec<Vec<f32>> = vec![
        // amax 127: the scale's inverse is 1, so the halves are exact ties (to even).
        [127.0, -126.5, -125.5, 0.5, 1.5, 2.5, -0.5].into_iter().chain((-120..120).map(|i| i as f32 + 0.5)).collect(),
        vec![0.0; 33],
        vec![-0.0, 1e-40, -1e-40, 3.0],
        vec![1.0, f32::NAN, -2.0, 0.5],
        vec![1.0, f32::INFINITY, -2.0],
        vec![f32::NAN; 5],
        vec![],
    ];
    for len in [1, 15, 16, 17, 31, 1000, 1027] {
        rows.push(rng.vec(len, 50.0));
    }
    for conv in converters(&cpu()) {
        for row in &rows {
            let (mut want, mut got) = (vec![99i8; row.len() + 5], vec![-99i8; row.len() + 5]);
            let (sw, sg) = (scalar.i8_row(row, &mut want).unwrap(), conv.i8_row(row, &mut got).unwrap());
            assert_eq!((sg.to_bits(), &got), (sw.to_bits(), &want), "{} on a row of {}", conv.name(), row.len());
        }
    }
    // The scalar quantiser is the driver's definition (`i8_reference` above): ties to even.
    let mut q = vec![0i8; rows[0].len()];
    assert_eq!(scalar.i8_row(&rows[0], &mut q).unwrap(), 1.0);
    assert_eq!(&q[..7], &[127, -126, -126, 0, 2, 2, 0]);
    // A destination shorter than the row is refused, not overrun.
    for conv in [scalar].into_iter().chain(converters(&cpu())) {
        let e = conv.i8_row(&[1.0; 17], &mut q[..16]).unwrap_err();
        assert_eq!(e.to_string(), "lowp::convert: int8 row too small: needs 17, got 16");
        let e = conv.bf16_row(&[1.0; 17], &mut [0u16; 16]).unwrap_err();
        assert_eq!(e.to_string(), "lowp::convert: bf16 row too small: needs 17, got 16");
    }
}

/// The f16 precision's definition (`fmlal`): f16 operands, each exact product added to an f32
/// sum in K order, one rounding per addition.
fn f16_reference(x: &[f32], w: &[f32], m: usize, k: usize, n: usize, b: Option<&[f32]>) -> Vec<f32> {
    let h = |v: f32| f16::from_f32(v).to_f32();
    let mut y = vec![0.0; m * n];
    for r in 0..m {
        for c in 0..n {
            let mut acc = 0.0f32;
            for i in 0..k {
                acc += h(x[r * k + i]) * h(w[c * k + i]);
            }
            y[r * n + c] = acc + b.map_or(0.0, |b| b[c]);
        }
    }
    y
}

#[test]
fn f16_paths_are_bit_identical_to_the_fmlal_definition() {
    let cpu = cpu();
    let mut kernels = vec![];
    for isa in F16Isa::ALL {
        match isa.kernel(&cpu) {
            Some(k) => kernels.push(k),
            None => eprintln!("lowp: f16 path `{}` not available on this CPU: not run", isa.name()),
        }
    }
    assert_eq!(F16Isa::best(&cpu).name(), kernels.last().unwrap().name());
    let mut rng = Rng(0xbb67_ae85_84ca_a73b);
    for shape @ (m, k, n) in SHAPES {
        // Weights from an f16 file (exact), activations rounded to f16 on the way in; some tiny
        // values, whose f16 forms are subnormal.
        let (mut x, b) = (rng.vec(m * k, 4.0), rng.vec(n, 1.0));
        for v in x.iter_mut().step_by(11) {
            *v *= 1e-5;
        }
        let wh: Vec<f16> = rng.vec(n * k, 0.5).iter().map(|v| f16::from_f32(*v)).collect();
        let wf: Vec<f32> = wh.iter().map(|v| v.to_f32()).collect();
        let mat = Matrix { data: WeightData::F16(&wh), rows: n, cols: k, k_major: false };
        let mut packed = vec![f16::ZERO; packed_f16_len(n, k)];
        let pw = pack_f16(&mat, &mut packed).unwrap();
        for bias in [None, Some(&b[..])] {
            let want = f16_reference(&x, &wf, m, k, n, bias);
            for kern in &kernels {
                for par in [&Sequential as &dyn Parallel, &OsThreads(2)] {
                    let mut scratch = vec![f32::NAN; f16_scratch_len(m, k)];
                    let ldy = n + 3;
                    let mut y = vec![-7.0f32; m * ldy];
                    matmul_f16(par, kern, &x, m, &pw, bias, &mut y, ldy, &mut scratch).unwrap();
                    for r in 0..m {
                        assert!(y[r * ldy + n..(r + 1) * ldy].iter().all(|&v| v == -7.0), "{}: wrote past N", kern.name());
                        for c in 0..n {
                            let (g, e) = (y[r * ldy + c], want[r * n + c]);
                            assert_eq!(g.to_bits(), e.to_bits(), "{} {shape:?} at {r},{c}: {g} vs {e}", kern.name());
                        }
                    }
                }
            }
        }
    }
    let (q, s) = (vec![1i8; 80], vec![1.0f32; 8]);
    let qmat = Matrix { data: WeightData::I8 { q: &q, scale: &s }, rows: 8, cols: 10, k_major: false };
    let mut packed = vec![f16::ZERO; packed_f16_len(8, 10)];
    let e = pack_f16(&qmat, &mut packed).unwrap_err();
    assert_eq!(e.to_string(), "bad input: lowp::pack_f16: int8 weights run on the int8 path");
    let w = vec![0.5f32; 80];
    let mat = Matrix { data: WeightData::F32(&w), rows: 8, cols: 10, k_major: false };
    let e = pack_f16(&mat, &mut packed[..1023]).unwrap_err();
    assert_eq!(e.to_string(), "lowp::pack_f16: destination too small: needs 1024, got 1023");
    let pw = pack_f16(&mat, &mut packed).unwrap();
    let (x, mut y) = (vec![1.0f32; 30], vec![0.0f32; 24]);
    let mut scratch = vec![0.0f32; f16_scratch_len(3, 10) - 1];
    let e = matmul_f16(&Sequential, &kernels[0], &x, 3, &pw, None, &mut y, 8, &mut scratch).unwrap_err();
    assert_eq!(e.to_string(), "lowp::matmul_f16: scratch too small: needs 512, got 511");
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
            let packed = pack_i8_taps(&kernel, &wq, taps, &mut qp, &mut sums).unwrap();
            let lin = Linear { w: wq, b: Some(&bias), packed: Some(PackedGemm::I8(packed, kernel)) };
            for par in [&OsThreads(1) as &dyn Parallel, &OsThreads(2)] {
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
            let packed = pack_bf16_taps(&kernel, &wm, taps, &mut wp).unwrap();
            let lin = Linear { w: wm, b: Some(&bias), packed: Some(PackedGemm::Bf16(packed, kernel)) };
            let mut out = vec![f32::NAN; oh * ow * cout];
            let mut scratch = vec![0f32; scratch_len(bf16_scratch_len(32, kk))];
            conv2d(&OsThreads(2), &x, s, &lin, &mut out, &mut scratch).unwrap();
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
    conv_transpose(&OsThreads(2), &x, h, w, &lin, k, &mut plain, &mut scratch).unwrap();
    for (_, kernel) in bf16_kernels(&cpu) {
        let mut wp = vec![0u16; packed_bf16_len(cout * k * k, cin)];
        let packed = pack_bf16_taps(&kernel, &wm, 1, &mut wp).unwrap();
        let lin = Linear { w: wm, b: Some(&bias), packed: Some(PackedGemm::Bf16(packed, kernel)) };
        let mut out = vec![f32::NAN; plain.len()];
        conv_transpose(&OsThreads(2), &x, h, w, &lin, k, &mut out, &mut scratch).unwrap();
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
    let scalar = I8Isa::Scalar.kernel(&Cpu::SCALAR).unwrap();
    let packed = pack_i8_taps(&scalar, &wq, 9, &mut qp, &mut sums).unwrap();
    let lin = Linear { w: wq, b: None, packed: Some(PackedGemm::I8(packed, scalar)) };
    let s = ConvShape { h: 5, w: 5, cin: 3, k: 3, stride: 1, pad: 1 };
    let mut out = vec![0f32; 25 * 4];
    let err = conv2d(&Sequential, &vec![0f32; 75], s, &lin, &mut out, &mut [0f32; 3]).unwrap_err();
    assert!(matches!(err, Error::BufferTooSmall { what: "lowp: row-block scratch", .. }), "{err:?}");
}

/// The epilogues a packed layer fuses, built fresh for each run (a residual is written to).
#[derive(Clone, Copy, Debug)]
enum Ep {
    Gelu,
    Residual,
}

/// Runs `product(ep, y)` with the epilogue `which` over an `m × n` output at stride `ldy`,
/// returning `y` and the residual stream (stride `n + 5`, started from `x0`).
fn with_epilogue(
    which: Ep,
    m: usize,
    n: usize,
    ldy: usize,
    gamma: &[f32],
    x0: &[f32],
    product: &mut dyn FnMut(&Epilogue<'_>, &mut [f32]),
) -> (Vec<f32>, Vec<f32>) {
    let mut y = vec![-7.0f32; m * ldy];
    let mut x = x0.to_vec();
    match which {
        Ep::Gelu => product(&Epilogue::Gelu, &mut y),
        Ep::Residual => product(&Epilogue::scaled_residual(&mut x, n + 5, gamma), &mut y),
    }
    (y, x)
}

#[test]
fn fused_epilogues_are_bit_identical_to_the_separate_pass() {
    let cpu = cpu();
    let mut rng = Rng(0x0dd_ba11_5eed_cafe);
    let mut runs = 0;
    for shape @ (m, k, n) in [(1, 1, 1), (17, 96, 47), (45, 31, 100), (70, 130, 33), (65, 600, 161)] {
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
        for which in [Ep::Gelu, Ep::Residual] {
            for par in [&Sequential as &dyn Parallel, &OsThreads(2)] {
                for (_, kern) in bf16_kernels(&cpu) {
                    if kern.kgroup() != 2 {
                        continue; // neon-bfmmla: its own layout, same driver
                    }
                    let mut packed = vec![0u16; packed_bf16_len(n, k)];
                    let pw = pack_bf16_for(&kern, &fmat, &mut packed).unwrap();
                    let mut scratch = vec![f32::NAN; bf16_scratch_len(m, k)];
                    let fused = with_epilogue(which, m, n, ldy, &gamma, &x0, &mut |ep, y| {
                        matmul_bf16_then(par, &kern, &x, m, &pw, Some(&b), ep, y, ldy, &mut scratch).unwrap()
                    });
                    let separate = with_epilogue(which, m, n, ldy, &gamma, &x0, &mut |ep, y| {
                        matmul_bf16(par, &kern, &x, m, &pw, Some(&b), y, ldy, &mut scratch).unwrap();
                        ep.apply_rows(par, y, m, n, ldy).unwrap();
                    });
                    assert_same(&fused, &separate, kern.name(), which, shape);
                    runs += 1;
                }
                for kern in i8_kernels(&cpu) {
                    let (ql, sl) = packed_i8_len(n, k);
                    let (mut pq, mut sums) = (vec![0i8; ql], vec![0i32; sl]);
                    let pw = pack_i8_for(&kern, &qmat, &mut pq, &mut sums).unwrap();
                    let mut scratch = vec![f32::NAN; i8_scratch_len(m, k)];
                    let fused = with_epilogue(which, m, n, ldy, &gamma, &x0, &mut |ep, y| {
                        matmul_i8_then(par, &kern, &x, m, &pw, Some(&b), ep, y, ldy, &mut scratch).unwrap()
                    });
                    let separate = with_epilogue(which, m, n, ldy, &gamma, &x0, &mut |ep, y| {
                        matmul_i8(par, &kern, &x, m, &pw, Some(&b), y, ldy, &mut scratch).unwrap();
                        ep.apply_rows(par, y, m, n, ldy).unwrap();
                    });
                    assert_same(&fused, &separate, kern.name(), which, shape);
                    runs += 1;
                }
            }
        }
    }
    assert!(runs >= 5 * 2 * 2 * 2, "the scalar kernels must always run");
}

fn assert_same(got: &(Vec<f32>, Vec<f32>), want: &(Vec<f32>, Vec<f32>), name: &str, which: Ep, shape: (usize, usize, usize)) {
    for (what, g, w) in [("y", &got.0, &want.0), ("residual", &got.1, &want.1)] {
        for (i, (g, w)) in g.iter().zip(w).enumerate() {
            assert_eq!(g.to_bits(), w.to_bits(), "{name} {which:?} {shape:?}: {what}[{i}] {g} vs {w}");
        }
    }
}

#[test]
fn a_fused_epilogue_of_the_wrong_width_is_refused() {
    let kern = Bf16Isa::Scalar.kernel(&cpu()).unwrap();
    let (m, k, n) = (2, 8, 6);
    let w = vec![0.5f32; n * k];
    let mut packed = vec![0u16; packed_bf16_len(n, k)];
    let pw = pack_bf16_for(&kern, &Matrix { data: WeightData::F32(&w), rows: n, cols: k, k_major: false }, &mut packed).unwrap();
    let mut scratch = vec![0f32; bf16_scratch_len(m, k)];
    let (mut y, mut res) = (vec![0f32; m * n], vec![0f32; m * n]);
    let gamma = [1.0f32; 5];
    let ep = Epilogue::scaled_residual(&mut res, n, &gamma);
    let e = matmul_bf16_then(&Sequential, &kern, &[1.0; 16], m, &pw, None, &ep, &mut y, n, &mut scratch).unwrap_err();
    assert_eq!(e, Error::BadInput { what: "epilogue: LayerScale gamma shorter than the output width" });
}

/// Packing reads row-major f32 and f16 weights a row slice at a time (the transformer blocks'
/// layout) and everything else value by value: the same logical matrix stored row-major and
/// K-major, as f32 and as f16, packs to the same bits for every bf16 kernel's layout this CPU
/// has (ragged N and K: padding rows and columns zero).
#[test]
fn bf16_packing_is_the_same_from_every_storage() {
    let cpu = cpu();
    let mut rng = Rng(0x51ed_2701_0a3c_99b1);
    for (n, k) in [(1, 1), (17, 33), (64, 64), (50, 100), (3, 4096)] {
        let w = rng.vec(n * k, 3.0);
        let wt: Vec<f32> = (0..k * n).map(|i| w[(i % n) * k + i / n]).collect();
        let (h, ht): (Vec<f16>, Vec<f16>) = (w.iter().map(|x| f16::from_f32(*x)).collect(), wt.iter().map(|x| f16::from_f32(*x)).collect());
        for (_, kern) in bf16_kernels(&cpu) {
            let pack = |m: Matrix<'_>| {
                let mut p = vec![0xffffu16; packed_bf16_len(n, k)];
                pack_bf16_for(&kern, &m, &mut p).unwrap();
                p
            };
            let rows = pack(Matrix { data: WeightData::F32(&w), rows: n, cols: k, k_major: false });
            let cols = pack(Matrix { data: WeightData::F32(&wt), rows: n, cols: k, k_major: true });
            assert_eq!(rows, cols, "{} f32, {n}x{k}", kern.name());
            let rows16 = pack(Matrix { data: WeightData::F16(&h), rows: n, cols: k, k_major: false });
            let cols16 = pack(Matrix { data: WeightData::F16(&ht), rows: n, cols: k, k_major: true });
            assert_eq!(rows16, cols16, "{} f16, {n}x{k}", kern.name());
            // Every slot written: the real values' bits, the padding zero.
            let nonzero = rows.iter().filter(|&&v| v != 0).count();
            assert!(rows.iter().all(|&v| v != 0xffff) && nonzero <= n * k && nonzero >= n * k * 9 / 10, "{}: {nonzero} of {}", kern.name(), n * k);
        }
    }
}
