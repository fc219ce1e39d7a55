//! The core's per-stage profile (`forward_frame_profiled`) on the golden eviction stream, with a
//! clock that advances one tick per reading: every stage is timed exactly as often as the
//! model runs it, the nested stages are subtracted from the global blocks exactly, and the
//! outputs are bit-identical to an unprofiled run.

use ivggt_core::kv::KvDtype;
use ivggt_core::model::{stream_sizes, FrameOutputs, Stream, StreamOptions, StreamVggt};
use ivggt_core::profile::{Clock, Profile, Stage};
use ivggt_core::{ModelConfig, Sequential};
use ivggt_suite::{golden, Tensors};
use std::sync::atomic::{AtomicU64, Ordering};

/// Each reading is one tick after the previous one.
struct StepClock(AtomicU64);

impl Clock for StepClock {
    fn now(&self) -> u64 {
        self.0.fetch_add(1, Ordering::Relaxed)
    }
    fn ticks_per_second(&self) -> u64 {
        1000
    }
}

#[test]
fn profile_times_every_stage_and_changes_nothing() {
    let cfg = ModelConfig::TINY;
    let weights = Tensors::load(&golden("tiny_model.safetensors"));
    let reference = Tensors::load(&golden("tiny_stream_evict.safetensors"));
    let model = StreamVggt::load(cfg, &&weights).expect("load tiny model");
    let images = reference.get("images");
    let (frames, h, w) = (images.shape[0], images.shape[2], images.shape[3]);
    let images = images.f32();
    let opts = StreamOptions { total_budget: 1680, kv_dtype: KvDtype::F32, ..StreamOptions::DEFAULT };
    let sizes = stream_sizes(&cfg, h, w, 1, &opts);
    let par = Sequential;
    let n = h * w;
    let clock = StepClock(AtomicU64::new(0));
    let mut prof = Profile::new(&clock);
    let mut off = Profile::off();
    let mut outs: Vec<Vec<Vec<f32>>> = Vec::new();
    for profiled in [false, true] {
        let mut ws = vec![0f32; sizes.workspace_f32];
        let (mut kv, mut cam) = (vec![0u8; sizes.kv_arena_bytes as usize], vec![0u8; sizes.camera_arena_bytes as usize]);
        let mut stream = Stream::new(&cfg, h, w, &opts, &mut kv, &mut cam).expect("stream");
        let mut all = vec![Vec::new(); 5];
        for f in 0..frames {
            let (mut d, mut dc, mut p, mut pc) = (vec![0f32; n], vec![0f32; n], vec![0f32; 3 * n], vec![0f32; n]);
            let img = &images[f * 3 * n..(f + 1) * 3 * n];
            let out = FrameOutputs { depth: &mut d, depth_conf: &mut dc, points: &mut p, points_conf: &mut pc };
            let pr = if profiled { &mut prof } else { &mut off };
            let info = model.forward_frame_profiled(&par, &mut stream, img, &mut ws, out, pr).expect("frame");
            for (a, v) in all.iter_mut().zip([d, dc, p, pc, info.pose_enc.to_vec()]) {
                a.extend(v);
            }
        }
        assert!(stream.kv_tokens() < cfg.depth * frames * cfg.frame_tokens(h, w), "the stream must evict");
        outs.push(all);
    }
    for (a, b) in outs[0].iter().zip(&outs[1]) {
        assert!(a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()), "profiling changed an output");
    }
    assert!(!off.is_on());
    assert!(Stage::ALL.iter().all(|s| off.calls(*s) == 0 && off.ticks(*s) == 0));

    let (fr, depth) = (frames as u64, cfg.depth as u64);
    let per_frame = [
        (Stage::Dino, 1),
        (Stage::FrameBlocks, depth),
        (Stage::GlobalBlocks, depth),
        (Stage::GlobalAttention, depth),
        (Stage::GlobalEviction, depth),
        (Stage::CameraHead, 1),
        (Stage::DepthHead, 1),
        (Stage::PointHead, 1),
    ];
    for (stage, calls) in per_frame {
        assert_eq!(prof.calls(stage), calls * fr, "{stage:?} calls");
    }
    // One tick per simple span (start, stop); a global block's span reads the clock six times
    // (its start, the eviction's two, the attention's two, its stop): five ticks, of which the
    // two nested ones are counted in their own stages.
    for s in [Stage::Dino, Stage::FrameBlocks, Stage::GlobalAttention, Stage::GlobalEviction, Stage::CameraHead, Stage::DepthHead, Stage::PointHead] {
        assert_eq!(prof.ticks(s), prof.calls(s), "{s:?} ticks");
    }
    assert_eq!(prof.ticks(Stage::GlobalBlocks), 3 * depth * fr);
    assert_eq!(prof.ticks_per_second(), 1000);
    prof.reset();
    assert_eq!(prof.ticks_of(&Stage::ALL), 0);
}
