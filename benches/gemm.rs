//! GEMM throughput on the transformer's shapes (1041 tokens = one 518x392 frame plus special
//! tokens): qkv/fc1 (K=1024 -> N=3072/4096) and fc2 (K=4096 -> N=1024), with f32, f16 and
//! int8 weights, on 1 and 2 threads. Criterion's "elem/s" is FLOP/s (2·M·N·K per call).
//!
//! `cargo bench --bench gemm` (all, < 3 min); `cargo bench --bench gemm -- f32/t1` filters.
//!
//! On a shared machine wall time mostly measures the other tenants. With `IVGGT_BENCH_CPU=1`
//! (Linux) each call is timed by CPU time instead: the calling thread's for 1 thread, the
//! process's divided by the thread count for 2 (an estimate of uncontended wall time, which
//! counts any pool spinning as work).

#[path = "support/cpu_time.rs"]
mod support;
#[path = "support/operands.rs"]
#[allow(dead_code)] // only `Operands` is used here
mod operands;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use half::f16;
use ivggt_core::kernels::gemm::{gemm_scratch_len, matmul, Dense};
use ivggt_core::weights::{Matrix, WeightData};
use operands::Operands;
use std::time::Duration;
use support::timed;

fn bench(c: &mut Criterion) {
    let use_cpu = std::env::var_os("IVGGT_BENCH_CPU").is_some_and(|v| v != "0");
    const M: usize = 1041;
    let mut g = c.benchmark_group("gemm");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2));
    for (k, n) in [(1024, 3072), (1024, 4096), (4096, 1024)] {
        let Operands { a, w: wf, q: wq, scale: sc, bias, .. } = Operands::new(M, k, n);
        let wh: Vec<f16> = wf.iter().map(|&x| f16::from_f32(x)).collect();
        let mut y = vec![0.0f32; M * n];
        for threads in [1, 2] {
            let par = ivggt_cli::exec::executor(threads).unwrap();
            let mut scratch = vec![0.0f32; gemm_scratch_len(threads)];
            for (name, data) in [
                ("f32", WeightData::F32(&wf)),
                ("f16", WeightData::F16(&wh)),
                ("i8", WeightData::I8 { q: &wq, scale: &sc }),
            ] {
                let w = Matrix {
                    data,
                    rows: n,
                    cols: k,
                    k_major: false,
                };
                g.throughput(Throughput::Elements((2 * M * n * k) as u64));
                let src = Dense::new(&a, M, k);
                let mut call = || {
                    matmul(par.as_ref(), &src, &w, Some(&bias), &mut y, n, &mut scratch).unwrap()
                };
                g.bench_function(
                    BenchmarkId::new(format!("{name}/t{threads}"), format!("{M}x{k}x{n}")),
                    |b| {
                        timed(b, use_cpu, threads, &mut call)
                    },
                );
            }
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
