//! Global attention of one 518x392 frame (1041 tokens, 16 heads of 64) against a KV cache of
//! 1k, 10k and 50k tokens held in 64-token head-major pages (the KV arena's layout), f32 and
//! f16, on 1 and 2 threads. Throughput is reported in FLOPs (4·Nq·Nk·heads·d per call).
//!
//! Each case runs the f32 kernel (`f32_…`, `f16_…`: the pages' storage) and, where this CPU has
//! a bf16 attention path beyond the portable one, the kernel bf16 compute runs
//! (`ComputeContext::attention(Compute::Bf16)`, ids `amx-bf16_f32_…` or, without AMX but with
//! AVX512-BF16, `avx512-bf16_f32_…`; likewise `_f16_…`).
//!
//! Then the frame attention (`frame_…`, `amx-bf16_frame_…` / `avx512-bf16_frame_…`): the 1041 tokens against
//! themselves, keys and values read from the fused qkv rows as the DINOv2 and frame blocks do.
//!
//! `IVGGT_BENCH_KEYS=1000,10000` limits the cache sizes. With `IVGGT_BENCH_CPU=1` (Linux)
//! each call is timed by CPU time, as in `benches/gemm.rs` (wall time on a shared machine
//! mostly measures the other tenants).

#[path = "support/cpu_time.rs"]
#[allow(dead_code)] // only `timed` is used here
mod support;

use criterion::{
    criterion_group, criterion_main, BenchmarkId, Criterion, SamplingMode, Throughput,
};
use half::f16;
use ivggt_core::kernels::attention::{attention_scratch_len, AttentionKernel, AttentionPath, Heads, KvBlock, KvData, KvStorage};
use ivggt_core::kernels::dispatch::{Compute, ComputeContext};
use std::time::Duration;
use support::timed;

const NQ: usize = 1041;
const HEADS: usize = 16;
const D: usize = 64;
const PAGE: usize = 64;

fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 2.0
        })
        .collect()
}

enum Pages {
    F32(Vec<f32>, Vec<f32>),
    F16(Vec<f16>, Vec<f16>),
}

impl Pages {
    /// One K and one V region of `pages * HEADS * PAGE * D` values; page p, head h, token t at
    /// `((p * HEADS + h) * PAGE + t) * D`.
    fn new(keys: usize, half: bool) -> Pages {
        let n = keys.div_ceil(PAGE) * HEADS * PAGE * D;
        let (k, v) = (values(n, 1), values(n, 2));
        if half {
            let c = |x: Vec<f32>| x.into_iter().map(f16::from_f32).collect();
            Pages::F16(c(k), c(v))
        } else {
            Pages::F32(k, v)
        }
    }
    fn blocks(&self, keys: usize) -> Vec<KvBlock<'_>> {
        let pe = HEADS * PAGE * D;
        (0..keys.div_ceil(PAGE))
            .map(|p| {
                let r = p * pe..(p + 1) * pe;
                let (k, v) = match self {
                    Pages::F32(k, v) => (KvData::F32(&k[r.clone()]), KvData::F32(&v[r])),
                    Pages::F16(k, v) => (KvData::F16(&k[r.clone()]), KvData::F16(&v[r])),
                };
                KvBlock {
                    k,
                    v,
                    len: PAGE.min(keys - p * PAGE),
                    token_stride: D,
                    head_stride: PAGE * D,
                }
            })
            .collect()
    }
}

fn bench(c: &mut Criterion) {
    let keys: Vec<usize> = std::env::var("IVGGT_BENCH_KEYS")
        .ok()
        .map(|s| s.split(',').filter_map(|x| x.trim().parse().ok()).collect())
        .unwrap_or_else(|| vec![1000, 10_000, 50_000]);
    let use_cpu = std::env::var_os("IVGGT_BENCH_CPU").is_some_and(|v| v != "0");
    let q = values(NQ * HEADS * D, 3);
    let mut out = vec![0.0f32; NQ * HEADS * D];
    let pars: Vec<_> = [1, 2]
        .iter()
        .map(|&t| ivggt_cli::exec::executor(t).expect("thread pool"))
        .collect();
    let ctx = ComputeContext::new(ivggt_core::kernels::cpu::Cpu::detect(ivggt_cli::cpu::request_amx_tiles()));
    let mut kernels = vec![("", AttentionKernel::F32)];
    let bf16 = ctx.attention(Compute::Bf16);
    if let AttentionPath::Bf16(k) = bf16.path(KvStorage::Float) {
        if k.isa() != ivggt_core::kernels::attention::bf16::Bf16AttnIsa::Portable {
            kernels.push((k.name(), bf16));
        }
    }
    let mut g = c.benchmark_group("attention_1041q_16h_64d");
    // Each call at 50k keys takes seconds: one call per sample, ten samples.
    g.sample_size(10)
        .sampling_mode(SamplingMode::Flat)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2));
    for &nk in &keys {
        for half in [false, true] {
            let pages = Pages::new(nk, half);
            let blocks = pages.blocks(nk);
            g.throughput(Throughput::Elements((4 * NQ * nk * HEADS * D) as u64));
            for par in &pars {
                for (kname, kernel) in &kernels {
                    let mut scratch = vec![0.0f32; attention_scratch_len(par.threads(), D)];
                    let prefix = if kname.is_empty() { String::new() } else { format!("{kname}_") };
                    let id = BenchmarkId::new(format!("{prefix}{}_{}t", if half { "f16" } else { "f32" }, par.threads()), nk);
                    let threads = par.threads();
                    let mut call = || {
                        let shape = Heads { n: NQ, heads: HEADS, head_dim: D };
                        kernel.run(par.as_ref(), shape, &q, HEADS * D, &&blocks[..], &mut out, HEADS * D, &mut scratch).unwrap();
                    };
                    g.bench_function(id, |b| {
                        timed(b, use_cpu, threads, &mut call)
                    });
                }
            }
        }
    }
    // Frame attention: the 1041 tokens against themselves, keys and values read in place from
    // the fused qkv rows (3 x 1024 wide), as the DINOv2 and frame blocks call it.
    let qkv = values(NQ * 3 * HEADS * D, 4);
    let c = HEADS * D;
    g.throughput(Throughput::Elements((4 * NQ * NQ * HEADS * D) as u64));
    for par in &pars {
        for (kname, kernel) in &kernels {
            let mut scratch = vec![0.0f32; attention_scratch_len(par.threads(), D)];
            let prefix = if kname.is_empty() { String::new() } else { format!("{kname}_") };
            let id = BenchmarkId::new(format!("{prefix}frame_{}t", par.threads()), NQ);
            let threads = par.threads();
            let own = KvBlock { k: KvData::F32(&qkv[c..]), v: KvData::F32(&qkv[2 * c..]), len: NQ, token_stride: 3 * c, head_stride: D };
            let mut call = || {
                let shape = Heads { n: NQ, heads: HEADS, head_dim: D };
                kernel.run(par.as_ref(), shape, &qkv, 3 * c, &own, &mut out, c, &mut scratch).unwrap();
            };
            g.bench_function(id, |b| {
                timed(b, use_cpu, threads, &mut call)
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
