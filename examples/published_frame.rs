//! Times frames of the published configuration (1024 wide, DINOv2 ViT-L, 518x392 frames) with
//! synthetic weights, printing wall and process CPU time per frame — the figures of the
//! README's speed table when the machine is shared (criterion's `published_frame` bench in
//! `benches/stream.rs` is the same measurement on an idle machine).
//!
//! With `profile` as a fourth argument, each frame's per-stage wall times follow its line
//! (`profile-cpu`: process CPU time, all threads, 10 ms resolution, for a shared machine); a
//! fifth (`f32`, `bf16`, `int8`) packs the model for that compute as `ivggt run` does (bf16
//! needs f32/f16 weights, int8 int8 weights).
//!
//! `cargo run --release --example published_frame -- [f32|f16|int8] [threads] [frames] [profile|profile-cpu|-] [f32|bf16|int8] [rayon|spin]`

use ivggt_cli::demo::weights::SynthWeights;
use ivggt_cli::exec::{pool, spinning_pool};
use ivggt_core::kernels::dispatch::{Compute, ComputeContext};
use ivggt_core::kv::KvDtype;
use ivggt_core::model::packing::packed_weights_bytes;
use ivggt_core::model::{stream_sizes, FrameOutputs, Stream, StreamOptions, StreamVggt};
use ivggt_core::weights::DType;
use ivggt_suite::Converted;
use ivggt_core::profile::{Clock, Profile, Stage};
use ivggt_core::{ModelConfig, Parallel};
use std::time::Instant;

fn cpu_seconds() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap();
    let f: Vec<&str> = s.rsplit(')').next().unwrap().split_whitespace().collect();
    let ticks: f64 = f[11].parse::<f64>().unwrap() + f[12].parse::<f64>().unwrap();
    ticks / 100.0
}

/// Process CPU time (user + system, every thread) in nanoseconds, at the kernel's 10 ms ticks.
struct CpuClock;
impl Clock for CpuClock {
    fn now(&self) -> u64 {
        (cpu_seconds() * 1e9) as u64
    }
    fn ticks_per_second(&self) -> u64 {
        1_000_000_000
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dtype = match args.get(1).map(String::as_str).unwrap_or("f32") {
        "f16" => DType::F16,
        "int8" => DType::I8,
        _ => DType::F32,
    };
    let threads: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(2);
    let frames: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(3);
    let profile = args.get(4).is_some_and(|s| s.starts_with("profile"));
    let cpu_clock = args.get(4).is_some_and(|s| s == "profile-cpu");
    let compute = match args.get(5).map(String::as_str).unwrap_or("f32") {
        "bf16" => Compute::Bf16,
        "int8" => Compute::Int8,
        _ => Compute::F32,
    };
    let wall = ivggt_cli::profile::StdClock::new();
    let clock: &dyn Clock = if cpu_clock { &CpuClock } else { &wall };
    let cfg = ModelConfig::PUBLISHED;
    let (h, w) = (392, 518);
    let synth = SynthWeights::new(&cfg, 1);
    let conv;
    let model = if dtype == DType::F32 {
        StreamVggt::load(cfg, &&synth).unwrap()
    } else {
        conv = Converted::new(&cfg, &&synth, dtype);
        StreamVggt::load(cfg, &&conv).unwrap()
    };
    let ctx = ComputeContext::new(ivggt_cli::cpu::detect());
    let mut region = vec![0u8; packed_weights_bytes(&cfg, compute)];
    let model = model.pack(compute, &ctx, &mut region).unwrap();
    // A sixth argument `spin` runs the spinning worker pool instead of rayon's.
    let par = if args.get(6).is_some_and(|s| s == "spin") { spinning_pool(threads) } else { pool(threads) }.unwrap();
    let opts = StreamOptions { max_frames: Some(frames as u64), kv_dtype: KvDtype::F16, ..StreamOptions::DEFAULT };
    let sizes = stream_sizes(&cfg, h, w, par.threads(), &opts);
    let (mut ws, mut kv, mut cam) = (vec![0f32; sizes.workspace_f32], vec![0u8; sizes.kv_arena_bytes as usize], vec![0u8; sizes.camera_arena_bytes as usize]);
    let mut st = Stream::new(&cfg, h, w, &opts, &mut kv, &mut cam).unwrap();
    let n = h * w;
    let (mut d, mut dc, mut p, mut pc) = (vec![0f32; n], vec![0f32; n], vec![0f32; 3 * n], vec![0f32; n]);
    let img: Vec<f32> = (0..3 * n).map(|j| ((j * 31 % 255) as f32) / 255.0).collect();
    println!("published model, {} weights ({} MB), {} compute ({} / conv {}), {threads} thread(s), workspace {} MB", dtype.as_str(), model.weight_bytes() >> 20, compute.name(), model.gemm_kernel(), model.conv_kernel(), sizes.workspace_f32 >> 18);
    par.install(|| {
        for f in 0..frames {
            let (t, c) = (Instant::now(), cpu_seconds());
            let out = FrameOutputs { depth: &mut d, depth_conf: &mut dc, points: &mut p, points_conf: &mut pc };
            let mut prof = if profile { Profile::new(clock) } else { Profile::off() };
            model.forward_frame_profiled(&par, &mut st, &img, &mut ws, out, &mut prof).unwrap();
            println!("frame {f}: wall {:.2} s, cpu {:.2} s, cached tokens per layer {}", t.elapsed().as_secs_f64(), cpu_seconds() - c, st.cache_len(0));
            if profile {
                let ms = |s: Stage| prof.ticks(s) as f64 / 1e6;
                let line: Vec<String> = Stage::ALL.iter().map(|s| format!("{} {:.0}", s.name(), ms(*s))).collect();
                println!("  stages ({} ms): {}", if cpu_clock { "process CPU" } else { "wall" }, line.join(", "));
            }
        }
    });
}
