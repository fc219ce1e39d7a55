//! The DPT heads' f32 3×3 convolutions (518x392 frames): the direct form (`conv2d`, im2col on
//! the f32 GEMM) against Winograd F(2×2, 3×3) (`winograd::conv2d`, the
//! weights transformed each call), 2 threads. Shapes: 256→256 at 148x112 (refinenet1), 256→256 at 74x56, 256→128 at
//! 296x224 (output_conv1), 128→32 at 518x392 (output_conv2), and the coarse levels' (layer2-4_rn,
//! refinenet3-4).
//!
//! `IVGGT_BENCH_CPU=1 cargo bench --bench winograd`: timed by CPU time (process / threads),
//! as `benches/gemm.rs` explains.

#[path = "support/cpu_time.rs"]
mod support;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use ivggt_core::kernels::conv::{conv2d, ConvShape};
use ivggt_core::kernels::gemm::gemm_scratch_len;
use ivggt_core::kernels::winograd::{self, work_len, TILES};
use ivggt_core::weights::{Linear, Matrix, WeightData};
use std::time::Duration;
use support::{rand_vec, timed};

fn bench(c: &mut Criterion) {
    let use_cpu = std::env::var_os("IVGGT_BENCH_CPU").is_some_and(|v| v != "0");
    let mut g = c.benchmark_group("conv3x3");
    g.sample_size(10).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(3));
    let threads = 2;
    let par = ivggt_cli::exec::executor(threads).unwrap();
    for (h, w, cin, cout) in [(148, 112, 256, 256), (74, 56, 256, 256), (296, 224, 256, 128), (518, 392, 128, 32), (74, 56, 512, 256), (37, 28, 1024, 256), (19, 14, 1024, 256), (37, 28, 256, 256), (19, 14, 256, 256)] {
        let s = ConvShape { h, w, cin, k: 3, stride: 1, pad: 1 };
        let x = rand_vec(h * w * cin, 1);
        let wv = rand_vec(cout * cin * 9, 2);
        let b = rand_vec(cout, 3);
        let lin = Linear::new(Matrix { data: WeightData::F32(&wv), rows: cout, cols: cin * 9, k_major: false }, Some(&b));
        let mut out = vec![0f32; h * w * cout];
        let mut gemm = vec![0f32; gemm_scratch_len(threads)];
        let mut stage = vec![0f32; work_len(cin, cout, TILES)];
        for name in ["direct", "winograd"] {
            let mut call = || {
                if name == "direct" {
                    conv2d(par.as_ref(), &x, s, &lin, &mut out, &mut gemm).unwrap()
                } else {
                    winograd::conv2d(par.as_ref(), &x, s, &lin, false, &mut out, &mut stage, &mut gemm).unwrap()
                }
            };
            g.bench_function(BenchmarkId::new(name, format!("{h}x{w}x{cin}->{cout}")), |bch| {
                timed(bch, use_cpu, threads, &mut call)
            });
        }
    }
    // The weight transform alone (what each call above spends before its products).
    for (cin, cout) in [(256, 256), (1024, 256)] {
        let wv = rand_vec(cout * cin * 9, 2);
        let w = Matrix { data: WeightData::F32(&wv), rows: cout, cols: cin * 9, k_major: false };
        let mut u = vec![0f32; winograd::weights_len(cin, cout)];
        g.bench_function(BenchmarkId::new("weights", format!("{cin}->{cout}")), |bch| {
            let mut call = || winograd::transform_weights(par.as_ref(), &w, &mut u).unwrap();
            timed(bch, use_cpu, threads, &mut call)
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
