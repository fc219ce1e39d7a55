//! Low-precision GEMM throughput (`kernels::lowp`) on the transformer's shapes (1041 tokens =
//! one 518x392 frame plus special tokens): K=1024 -> N=3072 / 1024 / 4096 and K=4096 -> N=1024
//! (ViT-L's qkv, proj, fc1, fc2), every bf16 and int8 micro-kernel this CPU runs except the
//! scalar reference, on 1 and 2 threads.
//! Criterion's "elem/s" is FLOP/s (2·M·N·K per call); weights are packed once, outside the
//! timing, as a loaded model would; activation conversion / quantisation is inside.
//!
//! `cargo bench --bench gemm_lowp`; `-- amx-bf16/t1` filters. With `IVGGT_BENCH_CPU=1` (Linux)
//! each call is timed by CPU time (see `support/cpu_time.rs`), for shared machines.

#[path = "support/cpu_time.rs"]
mod support;
#[path = "support/operands.rs"]
mod operands;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use ivggt_core::kernels::cpu::Cpu;
use ivggt_core::kernels::lowp::{matmul_bf16, matmul_i8, pack_bf16_for, pack_i8_for, Bf16Isa, I8Isa};
use operands::{LowpBuffers, Operands, VIT_L_SHAPES};
use std::time::Duration;
use support::timed;

fn bench(c: &mut Criterion) {
    let use_cpu = std::env::var_os("IVGGT_BENCH_CPU").is_some_and(|v| v != "0");
    let cpu: Cpu = ivggt_cli::cpu::detect();
    println!("gemm_lowp: {cpu:?}");
    const M: usize = 1041;
    let mut g = c.benchmark_group("gemm_lowp");
    g.sample_size(10).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(2));
    for (k, n) in VIT_L_SHAPES {
        let ops = Operands::new(M, k, n);
        let (a, bias, fmat, qmat) = (&ops.a[..], &ops.bias[..], ops.f32_weights(), ops.i8_weights());
        let mut buf = LowpBuffers::new(M, k, n);
        g.throughput(Throughput::Elements((2 * M * n * k) as u64));
        for threads in [1, 2] {
            let par = ivggt_cli::exec::executor(threads).unwrap();
            let id = |name: &str| BenchmarkId::new(format!("{name}/t{threads}"), format!("{M}x{k}x{n}"));
            for isa in &Bf16Isa::ALL[1..] {
                let Some(kern) = isa.kernel(&cpu) else { continue };
                // Each kernel's own layout, packed outside the timing.
                let pb = pack_bf16_for(&kern, &fmat, &mut buf.wb).unwrap();
                let mut call =
                    || matmul_bf16(par.as_ref(), &kern, a, M, &pb, Some(bias), &mut buf.y, n, &mut buf.scratch).unwrap();
                g.bench_function(id(kern.name()), |b| timed(b, use_cpu, threads, &mut call));
            }
            for isa in &I8Isa::ALL[1..] {
                let Some(kern) = isa.kernel(&cpu) else { continue };
                let pq = pack_i8_for(&kern, &qmat, &mut buf.q, &mut buf.sums).unwrap();
                let mut call =
                    || matmul_i8(par.as_ref(), &kern, a, M, &pq, Some(bias), &mut buf.y, n, &mut buf.scratch).unwrap();
                g.bench_function(id(kern.name()), |b| timed(b, use_cpu, threads, &mut call));
            }
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
