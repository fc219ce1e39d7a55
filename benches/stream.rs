//! Per-frame latency of the whole model over a stream.
//!
//! - `tiny_frame_at/K`: the golden tiny model, 56x84 frames, budget 1680 (the cache is full
//!   from frame 2), timed at stream positions K = 16, 256, 2048: flat in K is the claim.
//! - `published_frame/DTYPE-kvKV/THREADS` (only with `IVGGT_BENCH_PUBLISHED=1`: needs ~7 GB
//!   and minutes): one frame of the published configuration (1024 wide, DINOv2 ViT-L) with
//!   synthetic weights, 518x392, timed on frames 1.. of a 16-frame stream (the first is the
//!   anchor). Untrained weights cost the same FLOPs. `F32-kvF32/2` is the configuration of the
//!   side-by-side comparison with upstream (f32 weights, f32 KV, 2 threads).

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use ivggt_cli::demo::weights::SynthWeights;
use ivggt_cli::exec::{pool, Executor};
use ivggt_core::kv::KvDtype;
use ivggt_core::model::{stream_sizes, FrameOutputs, Stream, StreamOptions, StreamVggt};
use ivggt_core::weights::DType;
use ivggt_core::ModelConfig;
use ivggt_core::Parallel;
use ivggt_suite::{golden, Converted, Tensors};
use std::time::{Duration, Instant};

struct Runner<'w> {
    model: &'w StreamVggt<'w>,
    stream: Stream<'w>,
    ws: Vec<f32>,
    maps: [Vec<f32>; 4],
    img: Vec<f32>,
}

impl Runner<'_> {
    fn frame(&mut self, i: usize, par: &dyn Parallel) {
        let n = self.maps[0].len();
        for (j, v) in self.img.iter_mut().enumerate() {
            *v = (((j * 31 + i * 17) % 255) as f32) / 255.0;
        }
        let _ = n;
        let [d, dc, p, pc] = &mut self.maps;
        let out = FrameOutputs { depth: d, depth_conf: dc, points: p, points_conf: pc };
        self.model.forward_frame(par, &mut self.stream, &self.img, &mut self.ws, out).unwrap();
    }
}

fn runner<'w>(model: &'w StreamVggt<'w>, h: usize, w: usize, opts: StreamOptions, threads: usize, kv: &'w mut [u8], cam: &'w mut [u8]) -> Runner<'w> {
    let cfg = *model.config();
    let sizes = stream_sizes(&cfg, h, w, threads, &opts);
    let n = h * w;
    Runner {
        model,
        stream: Stream::new(&cfg, h, w, &opts, kv, cam).unwrap(),
        ws: vec![0.0; sizes.workspace_f32],
        maps: [vec![0.0; n], vec![0.0; n], vec![0.0; 3 * n], vec![0.0; n]],
        img: vec![0.0; 3 * n],
    }
}

fn timed(par: &Executor, r: &mut Runner<'_>, start: usize, iters: u64) -> Duration {
    let t = Instant::now();
    for i in 0..iters as usize {
        r.frame(start + i, par);
    }
    t.elapsed()
}

fn tiny(c: &mut Criterion) {
    let weights = Tensors::load(&golden("tiny_model.safetensors"));
    let model = StreamVggt::load(ModelConfig::TINY, &&weights).unwrap();
    let par = pool(1).unwrap();
    let opts = StreamOptions { total_budget: 1680, camera_budget: 64, kv_dtype: KvDtype::F16, max_frames: None };
    let mut g = c.benchmark_group("tiny_frame_at");
    g.sample_size(20).measurement_time(Duration::from_secs(3));
    for k in [16usize, 256, 2048] {
        let sizes = stream_sizes(&ModelConfig::TINY, 56, 84, 1, &opts);
        let mut kv = vec![0u8; sizes.kv_arena_bytes as usize];
        let mut cam = vec![0u8; sizes.camera_arena_bytes as usize];
        let mut r = runner(&model, 56, 84, opts, 1, &mut kv, &mut cam);
        for i in 0..k {
            r.frame(i, &par);
        }
        let mut pos = k;
        g.bench_function(BenchmarkId::from_parameter(k), |b| {
            b.iter_custom(|iters| {
                // Stay near position k: rewind by replaying is impossible, so measure the next
                // frames; their count is small next to k for the larger positions.
                let d = timed(&par, &mut r, pos, iters);
                pos += iters as usize;
                d
            })
        });
    }
    g.finish();
}

fn published(c: &mut Criterion) {
    if std::env::var_os("IVGGT_BENCH_PUBLISHED").is_none() {
        return;
    }
    let cfg = ModelConfig::PUBLISHED;
    let (h, w) = (392, 518);
    let synth = SynthWeights::new(&cfg, 1);
    let mut g = c.benchmark_group("published_frame");
    g.sample_size(10).warm_up_time(Duration::from_millis(1)).measurement_time(Duration::from_secs(1));
    for (dtype, kv_dtype) in [(DType::F32, KvDtype::F32), (DType::F32, KvDtype::F16), (DType::F16, KvDtype::F16), (DType::I8, KvDtype::F16)] {
        let conv;
        let model = if dtype == DType::F32 {
            StreamVggt::load(cfg, &&synth).unwrap()
        } else {
            conv = Converted::new(&cfg, &&synth, dtype);
            StreamVggt::load(cfg, &&conv).unwrap()
        };
        for threads in [2usize, 1] {
            let par = pool(threads).unwrap();
            let opts = StreamOptions { max_frames: Some(16), kv_dtype, ..StreamOptions::DEFAULT };
            let sizes = stream_sizes(&cfg, h, w, threads, &opts);
            let mut kv = vec![0u8; sizes.kv_arena_bytes as usize];
            let mut cam = vec![0u8; sizes.camera_arena_bytes as usize];
            let mut r = runner(&model, h, w, opts, threads, &mut kv, &mut cam);
            par.install(|| r.frame(0, &par));
            let mut pos = 1;
            let kv_name = if kv_dtype == KvDtype::F32 { "F32" } else { "F16" };
            g.bench_function(BenchmarkId::new(format!("{}-kv{kv_name}", dtype.as_str()), threads), |b| {
                b.iter_custom(|iters| {
                    let d = par.install(|| timed(&par, &mut r, pos, iters));
                    pos += iters as usize;
                    d
                })
            });
        }
    }
    g.finish();
}

criterion_group!(benches, tiny, published);
criterion_main!(benches);
