//! A transformer MLP (fc1 1024 -> 4096, GELU, fc2 4096 -> 1024 with the LayerScale residual) at
//! 1041 tokens in int8, the two data flows between the GEMMs: fc1 into f32 rows that fc2's
//! driver quantises with a pass for each row's maximum and one for its values (`two-pass`),
//! and fc1's write-out recording the row maxima so that fc2's operand is one quantising pass
//! (`row-max`, what `model::block` runs). Both include fc1's operand (quantised rows of the
//! input) and give bit-identical results (`tests/lowp_operand.rs`).
//!
//! `cargo bench --bench mlp_lowp`; `IVGGT_BENCH_CPU=1` times by thread CPU time.

#[path = "support/cpu_time.rs"]
mod support;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use ivggt_core::kernels::cpu::Cpu;
use ivggt_core::kernels::epilogue::Epilogue;
use ivggt_core::kernels::lowp::operand::row_max_scratch_len;
use ivggt_core::kernels::lowp::{pack_i8_for, packed_i8_len, I8Isa, PackedGemm};
use ivggt_core::weights::{Matrix, WeightData};
use std::time::Duration;
use support::{rand_vec, timed};

fn bench(c: &mut Criterion) {
    let use_cpu = std::env::var_os("IVGGT_BENCH_CPU").is_some_and(|v| v != "0");
    let cpu: Cpu = ivggt_cli::cpu::detect();
    const M: usize = 1041;
    let (d, h) = (1024, 4096);
    let mut g = c.benchmark_group("mlp_lowp");
    g.sample_size(10).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(3));
    let x = rand_vec(M * d, 1);
    let (w1, w2) = (rand_vec(h * d, 2), rand_vec(d * h, 3));
    let (q1, q2): (Vec<i8>, Vec<i8>) = (w1.iter().map(|&v| (v * 254.0) as i8).collect(), w2.iter().map(|&v| (v * 254.0) as i8).collect());
    let (s1, s2) = (vec![1.0 / 254.0; h], vec![1.0 / 254.0; d]);
    let (b1, b2, gamma) = (rand_vec(h, 4), rand_vec(d, 5), rand_vec(d, 6));
    let (m1, m2) = (
        Matrix { data: WeightData::I8 { q: &q1, scale: &s1 }, rows: h, cols: d, k_major: false },
        Matrix { data: WeightData::I8 { q: &q2, scale: &s2 }, rows: d, cols: h, k_major: false },
    );
    for isa in &I8Isa::ALL[1..] {
        let Some(kern) = isa.kernel(&cpu) else { continue };
        let ((l1, n1), (l2, n2)) = (packed_i8_len(h, d), packed_i8_len(d, h));
        let (mut pq1, mut ps1, mut pq2, mut ps2) = (vec![0i8; l1], vec![0i32; n1], vec![0i8; l2], vec![0i32; n2]);
        let p1 = PackedGemm::I8(pack_i8_for(&kern, &m1, &mut pq1, &mut ps1).unwrap(), kern);
        let p2 = PackedGemm::I8(pack_i8_for(&kern, &m2, &mut pq2, &mut ps2).unwrap(), kern);
        let mut scratch = vec![0f32; p1.operand_scratch_len(M).max(p2.operand_scratch_len(M))];
        let (mut mid, mut res, mut y, mut amax) = (vec![0f32; M * h], x.clone(), vec![0f32; M * d], vec![0f32; row_max_scratch_len(M, h)]);
        let rows = |r: usize, emit: &mut dyn FnMut(usize, &[f32])| {
            for (j, seg) in x[r * d..(r + 1) * d].chunks(64).enumerate() {
                emit(64 * j, seg);
            }
        };
        for threads in [1, 2] {
            let par = ivggt_cli::exec::executor(threads).unwrap();
            let par = par.as_ref();
            let id = |flow: &str| BenchmarkId::new(format!("{}/{flow}/t{threads}", kern.name()), format!("{M}x{d}x{h}"));
            let mut two_pass = || {
                let a = p1.pack_operand(par, M, d, &rows, &mut scratch).unwrap();
                p1.matmul_operand_then(par, &a, Some(&b1), &Epilogue::GeluRounded, &mut mid, h).unwrap();
                p2.matmul_then(par, &mid, M, Some(&b2), &Epilogue::residual_only(&mut res, d, &gamma), &mut y, d, &mut scratch).unwrap();
            };
            g.bench_function(id("two-pass"), |b| timed(b, use_cpu, threads, &mut two_pass));
            let mut row_max = || {
                let a = p1.pack_operand(par, M, d, &rows, &mut scratch).unwrap();
                p1.matmul_operand_then_amax(par, &a, Some(&b1), &Epilogue::GeluRounded, &mut mid, h, &mut amax).unwrap();
                let a2 = p2.pack_rows_with_max(par, &mid, M, &amax, &mut scratch).unwrap();
                p2.matmul_operand_then(par, &a2, Some(&b2), &Epilogue::residual_only(&mut res, d, &gamma), &mut y, d).unwrap();
            };
            g.bench_function(id("row-max"), |b| timed(b, use_cpu, threads, &mut row_max));
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
