//! int8 KV storage on the published configuration (1024 wide, DINOv2 ViT-L, 24+24 blocks,
//! 16 heads of 64) with the demo's synthetic weights (untrained: this bounds the arithmetic at
//! the real model's widths and depths, not the real model's quality), on the building photos
//! at 84 pixels wide so that a frame costs about a second; budget 1200 tokens, so the caches
//! evict from the second frame on. Each output's max and mean relative error against f32 KV is
//! printed and bounded, with f16 KV alongside.

use ivggt_cli::demo::weights::SynthWeights;
use ivggt_cli::preprocess::{self, Mode};
use ivggt_core::kv::KvDtype;
use ivggt_suite::accuracy::rel;
use ivggt_core::model::{stream_sizes, FrameOutputs, Stream, StreamOptions, StreamVggt};
use ivggt_core::{ModelConfig, Parallel};

const FRAMES: usize = 6;
const WIDTH: usize = 84;

fn frames() -> (usize, usize, Vec<Vec<f32>>) {
    let dir = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/images/building"));
    let mut files: Vec<_> = std::fs::read_dir(dir).unwrap_or_else(|e| panic!("test data missing: {}: {e}", dir.display())).map(|e| e.unwrap().path()).collect();
    files.sort();
    let (iw, ih) = preprocess::image_size(&files[0]).unwrap();
    let g = preprocess::geometry(iw, ih, WIDTH, Mode::Crop).unwrap();
    let (h, w) = (g.frame_h, g.frame_w);
    let mut rgb = vec![0u8; 3 * h * w];
    let imgs = files[..FRAMES]
        .iter()
        .map(|f| {
            preprocess::load_frame(f, WIDTH, Mode::Crop, h, w, &mut rgb).unwrap();
            let mut chw = vec![0f32; 3 * h * w];
            preprocess::to_chw(&rgb, h, w, &mut chw);
            chw
        })
        .collect();
    (h, w, imgs)
}

fn stream(model: &StreamVggt<'_>, par: &dyn Parallel, h: usize, w: usize, imgs: &[Vec<f32>], kv_dtype: KvDtype) -> ([Vec<f32>; 5], bool) {
    let cfg = ModelConfig::PUBLISHED;
    let opts = StreamOptions { total_budget: 1200, camera_budget: 512, kv_dtype, max_frames: Some(FRAMES as u64) };
    let sizes = stream_sizes(&cfg, h, w, par.threads(), &opts);
    let (mut ws, mut kv, mut cam) = (vec![0f32; sizes.workspace_f32], vec![0u8; sizes.kv_arena_bytes as usize], vec![0u8; sizes.camera_arena_bytes as usize]);
    let mut st = Stream::new(&cfg, h, w, &opts, &mut kv, &mut cam).unwrap();
    let n = h * w;
    let (mut d, mut dc, mut p, mut pc) = (vec![0f32; n], vec![0f32; n], vec![0f32; 3 * n], vec![0f32; n]);
    let mut outs: [Vec<f32>; 5] = Default::default();
    let mut evicted = false;
    for img in imgs {
        let out = FrameOutputs { depth: &mut d, depth_conf: &mut dc, points: &mut p, points_conf: &mut pc };
        let info = model.forward_frame(par, &mut st, img, &mut ws, out).unwrap();
        for (acc, m) in outs.iter_mut().zip([&d[..], &dc, &p, &pc, &info.pose_enc]) {
            acc.extend_from_slice(m);
        }
        evicted |= (0..cfg.depth).any(|l| st.cache_len(l) < st.frames() as usize * sizes.frame_tokens);
    }
    (outs, evicted)
}

#[test]
fn int8_kv_on_the_published_configuration() {
    let cfg = ModelConfig::PUBLISHED;
    let synth = SynthWeights::new(&cfg, 1);
    let model = StreamVggt::load(cfg, &&synth).unwrap();
    let (h, w, imgs) = frames();
    let par = ivggt_cli::exec::pool(2).unwrap();
    par.install(|| {
        let (reference, evicted) = stream(&model, &par, h, w, &imgs, KvDtype::F32);
        assert!(evicted, "budget 1200 never evicted: the test would not cover eviction");
        assert!(reference.iter().all(|o| o.iter().all(|v| v.is_finite())));
        // Bounds: about 3x the measured worst (see the README's table).
        for (dtype, bound) in [(KvDtype::F16, 1e-2), (KvDtype::I8, 1e-1)] {
            let (got, _) = stream(&model, &par, h, w, &imgs, dtype);
            let mut worst = 0f64;
            for (name, (g, r)) in ["depth", "depth_conf", "world_points", "world_points_conf", "pose_enc"].iter().zip(got.iter().zip(&reference)) {
                let (max, mean) = rel(g, r);
                eprintln!("published config, {dtype:?} KV, {h}x{w}, budget 1200: {name:<18} max {max:.1e} mean {mean:.1e}");
                worst = worst.max(max);
            }
            assert!(worst < bound, "{dtype:?} KV drifted from f32 KV by {worst:.2e} (bound {bound:.0e})");
        }
    });
}
