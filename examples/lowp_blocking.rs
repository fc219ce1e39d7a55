//! The low-precision driver's blockings compared in one process: K in 512-byte chunks (the
//! accumulators pass through the driver's buffer between chunks) against the whole K per call
//! with 1 MB or 512 kB of weights kept in L2, for this CPU's bf16 and int8 kernels on the ViT-L
//! shapes (1041 rows). The variants alternate call by call, so a shared machine's drift (a
//! third within the hour on these boxes) hits them alike, which separate criterion runs cannot
//! promise; each figure is the median GFLOP/s (GOPS) over `reps` calls, by CPU time (the
//! thread's for 1 thread, the process's / threads otherwise, as `benches/support/cpu_time.rs`).
//! Results are bit-identical under every blocking, so only the time is compared.
//!
//! `cargo run --release --example lowp_blocking -- [threads] [reps]` (Linux)

#[path = "../benches/support/cpu_time.rs"]
#[allow(dead_code)] // only `cpu_time` and (through `operands`) `rand_vec` are used here
mod support;
#[path = "../benches/support/operands.rs"]
mod operands;

use ivggt_core::kernels::lowp::{matmul_bf16, matmul_i8, pack_bf16_for, pack_i8_for, Bf16Isa, I8Isa};
use operands::{LowpBuffers, Operands, VIT_L_SHAPES};
use support::cpu_time;

/// (name, K bytes per call (0: whole K), weight bytes per group in L2).
const BLOCKINGS: [(&str, usize, usize); 3] =
    [("chunk 512 B", 512, 1 << 20), ("whole K, 1 MB", 0, 1 << 20), ("whole K, 512 kB", 0, 512 << 10)];

/// Median of `reps` timings of each blocking, interleaved call by call: GFLOP/s.
fn compare(reps: usize, threads: usize, flop: f64, mut call: impl FnMut(usize, usize)) -> [f64; 3] {
    let mut rates = [(); 3].map(|_| Vec::with_capacity(reps));
    for _ in 0..reps {
        for (i, &(_, kc, group)) in BLOCKINGS.iter().enumerate() {
            let t0 = cpu_time(threads);
            call(kc, group);
            rates[i].push(flop / (cpu_time(threads) - t0).as_secs_f64() / 1e9);
        }
    }
    rates.map(|mut r| {
        r.sort_by(f64::total_cmp);
        r[reps / 2]
    })
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let threads: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(1);
    let reps: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(9).max(1);
    let cpu = ivggt_cli::cpu::detect();
    let par = ivggt_cli::exec::executor(threads).expect("thread pool");
    const M: usize = 1041;
    println!("{threads} thread(s), {reps} calls each; L2 {} KiB; columns: {:?}", cpu.l2_kib, BLOCKINGS.map(|b| b.0));
    for (k, n) in VIT_L_SHAPES {
        let ops = Operands::new(M, k, n);
        let (a, bias, fmat, qmat) = (&ops.a[..], &ops.bias[..], ops.f32_weights(), ops.i8_weights());
        let mut buf = LowpBuffers::new(M, k, n);
        let flop = 2.0 * (M * n * k) as f64;
        let show = |name: &str, r: [f64; 3]| {
            println!("{name:12} {M}x{k}x{n}: {:6.0} {:6.0} {:6.0}  ({:.2}x)", r[0], r[1], r[2], r[2] / r[0])
        };
        for kern in Bf16Isa::ALL[1..].iter().filter_map(|isa| isa.kernel(&cpu)) {
            let pb = pack_bf16_for(&kern, &fmat, &mut buf.wb).expect("pack");
            let r = compare(reps, threads, flop, |kc, group| {
                let kv = kern.with_blocking(kc, group).expect("blocking");
                matmul_bf16(par.as_ref(), &kv, a, M, &pb, Some(bias), &mut buf.y, n, &mut buf.scratch).expect("matmul");
            });
            show(kern.name(), r);
        }
        for kern in I8Isa::ALL[1..].iter().filter_map(|isa| isa.kernel(&cpu)) {
            let pq = pack_i8_for(&kern, &qmat, &mut buf.q, &mut buf.sums).expect("pack");
            let r = compare(reps, threads, flop, |kc, group| {
                let kv = kern.with_blocking(kc, group).expect("blocking");
                matmul_i8(par.as_ref(), &kv, a, M, &pq, Some(bias), &mut buf.y, n, &mut buf.scratch).expect("matmul");
            });
            show(kern.name(), r);
        }
    }
}
