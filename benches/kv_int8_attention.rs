//! Global attention of one 518x392 frame (1041 queries, 16 heads of 64) against 10k cached
//! keys in 64-token pages stored as f16 and as int8 (the `--kv int8` arena), one thread: f16
//! pages (widened per chunk), int8 pages widened per chunk (the f32 kernel, the fallback), and
//! int8 pages on the int8 dot products (QK int8; P·V int8 or f32 on V widened per chunk), and
//! the bf16 attention (AVX512-BF16 or AMX, where the CPU has one) on f16 and on int8 pages.
//! FLOPs are 4·Nq·Nk·heads·d per call. `IVGGT_BENCH_CPU=1` times each call by
//! the thread's CPU time (for shared machines).

#[path = "support/cpu_time.rs"]
mod support;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, SamplingMode, Throughput};
use half::f16;
use ivggt_core::kernels::attention::{attention_isa, attention_scratch_len, AttentionKernel, Heads, Isa, KvBlock, KvData};
use ivggt_core::kernels::cpu::Cpu;
use ivggt_core::kernels::dispatch::{Compute, ComputeContext};
use ivggt_core::kernels::attention::int8_dot::{attention_i8, DotIsa, Pv};
use ivggt_core::kernels::kv_int8::quantise_row;
use ivggt_core::Sequential;
use std::time::Duration;
use support::rand_vec;

const NQ: usize = 1041;
const HEADS: usize = 16;
const D: usize = 64;
const PAGE: usize = 64;
const KEYS: usize = 10_000;

/// `n` values in [-1, 1), seeded.
fn values(n: usize, seed: u64) -> Vec<f32> {
    rand_vec(n, seed).into_iter().map(|x| 2.0 * x).collect()
}

/// Times `call` by wall clock, or by this thread's CPU time with `IVGGT_BENCH_CPU=1`.
fn timed(b: &mut criterion::Bencher<'_>, call: &mut dyn FnMut()) {
    support::timed(b, std::env::var_os("IVGGT_BENCH_CPU").is_some_and(|v| v != "0"), 1, call)
}

fn int8(x: &[f32]) -> (Vec<i8>, Vec<f32>) {
    let mut q = vec![0i8; x.len()];
    let s = x.chunks(D).zip(q.chunks_mut(D)).map(|(r, o)| quantise_row(r, o)).collect();
    (q, s)
}

fn bench(c: &mut Criterion) {
    let pe = HEADS * PAGE * D;
    let pages = KEYS.div_ceil(PAGE);
    let (k, v) = (values(pages * pe, 1), values(pages * pe, 2));
    let (kh, vh): (Vec<f16>, Vec<f16>) = (k.iter().map(|x| f16::from_f32(*x)).collect(), v.iter().map(|x| f16::from_f32(*x)).collect());
    let ((kq, ks), (vq, vs)) = (int8(&k), int8(&v));
    let rows = pe / D;
    let blocks = |int8: bool| -> Vec<KvBlock<'_>> {
        (0..pages)
            .map(|p| {
                let r = p * pe..(p + 1) * pe;
                let sr = p * rows..(p + 1) * rows;
                let (k, v) = if int8 {
                    (KvData::I8 { q: &kq[r.clone()], scale: &ks[sr.clone()] }, KvData::I8 { q: &vq[r], scale: &vs[sr] })
                } else {
                    (KvData::F16(&kh[r.clone()]), KvData::F16(&vh[r]))
                };
                KvBlock { k, v, len: PAGE.min(KEYS - p * PAGE), token_stride: D, head_stride: PAGE * D }
            })
            .collect()
    };
    let q = values(NQ * HEADS * D, 3);
    let mut out = vec![0.0f32; NQ * HEADS * D];
    let mut scratch = vec![0.0f32; attention_scratch_len(1, D)];
    let mut g = c.benchmark_group("kv_pages_1041q_16h_64d_10k");
    g.sample_size(10).sampling_mode(SamplingMode::Flat).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(3));
    g.throughput(Throughput::Elements((4 * NQ * KEYS * HEADS * D) as u64));
    let shape = Heads { n: NQ, heads: HEADS, head_dim: D };
    let (b16, b8) = (blocks(false), blocks(true));
    g.bench_function(BenchmarkId::new("f16", KEYS), |bch| {
        timed(bch, &mut || attention_isa(Isa::best(), &Sequential, shape, &q, HEADS * D, &&b16[..], &mut out, HEADS * D, &mut scratch).unwrap())
    });
    g.bench_function(BenchmarkId::new("int8-widened", KEYS), |bch| {
        timed(bch, &mut || attention_isa(Isa::best(), &Sequential, shape, &q, HEADS * D, &&b8[..], &mut out, HEADS * D, &mut scratch).unwrap())
    });
    match DotIsa::best() {
        Some(isa) => {
            for (pv, name) in [(Pv::Int8, "int8-dot"), (Pv::F32, "int8-dot-f32pv")] {
                g.bench_function(BenchmarkId::new(format!("{name}-{}", isa.name()), KEYS), |bch| {
                    timed(bch, &mut || attention_i8(isa, pv, &Sequential, shape, &q, HEADS * D, &&b8[..], &mut out, HEADS * D, &mut scratch).unwrap())
                });
            }
        }
        None => eprintln!("no int8 dot-product path on this CPU: int8-dot not measured"),
    }
    // The bf16 attention (what `--compute bf16|int8` runs on every page storage where the CPU
    // has a bf16 path): int8 pages widened and rounded per chunk, against f16 pages.
    let ctx = ComputeContext::new(Cpu::detect(ivggt_cli::cpu::request_amx_tiles()));
    match ctx.attention(Compute::Bf16) {
        AttentionKernel::Bf16(k) => {
            for (blocks, pages) in [(&b16, "f16"), (&b8, "int8")] {
                g.bench_function(BenchmarkId::new(format!("{}-{pages}", k.name()), KEYS), |bch| {
                    timed(bch, &mut || k.run(&Sequential, shape, &q, HEADS * D, &&blocks[..], &mut out, HEADS * D, &mut scratch).unwrap())
                });
            }
        }
        AttentionKernel::F32 => eprintln!("no bf16 attention path on this CPU: bf16 not measured"),
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
