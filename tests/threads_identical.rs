//! The passes split over the executor (QK-norm + RoPE rows, the row-wise LayerNorms, the GEMM
//! epilogues, the few-row products) give bit-identical outputs on 1, 2 and 3 threads: the
//! tiny golden model on 392x392 frames (789 tokens a frame), large enough that every one of
//! those passes is actually split (the golden streams' frames are too small for that).

use ivggt_core::kv::KvDtype;
use ivggt_core::model::{stream_sizes, FrameOutputs, Stream, StreamOptions, StreamVggt};
use ivggt_core::{ModelConfig, Parallel};
use ivggt_suite::{golden, Tensors};

fn run(par: &dyn Parallel, model: &StreamVggt<'_>, cfg: &ModelConfig, h: usize, w: usize, frames: &[Vec<f32>]) -> Vec<Vec<f32>> {
    let opts = StreamOptions { total_budget: 20_000, kv_dtype: KvDtype::F32, ..StreamOptions::DEFAULT };
    let sizes = stream_sizes(cfg, h, w, par.threads(), &opts);
    let mut ws = vec![0f32; sizes.workspace_f32];
    let (mut kv, mut cam) = (vec![0u8; sizes.kv_arena_bytes as usize], vec![0u8; sizes.camera_arena_bytes as usize]);
    let mut stream = Stream::new(cfg, h, w, &opts, &mut kv, &mut cam).expect("stream");
    let n = h * w;
    let mut all = Vec::new();
    for img in frames {
        let (mut d, mut dc, mut p, mut pc) = (vec![0f32; n], vec![0f32; n], vec![0f32; 3 * n], vec![0f32; n]);
        let out = FrameOutputs { depth: &mut d, depth_conf: &mut dc, points: &mut p, points_conf: &mut pc };
        let info = model.forward_frame(par, &mut stream, img, &mut ws, out).expect("frame");
        all.extend([d, dc, p, pc, info.pose_enc.to_vec()]);
    }
    all
}

#[test]
fn one_two_and_three_threads_give_identical_outputs() {
    let cfg = ModelConfig::TINY;
    let weights = Tensors::load(&golden("tiny_model.safetensors"));
    let model = StreamVggt::load(cfg, &&weights).expect("load tiny model");
    let (h, w) = (392, 392);
    // Smooth synthetic frames with some structure, different per frame.
    let frames: Vec<Vec<f32>> = (0..3)
        .map(|f| {
            (0..3 * h * w)
                .map(|i| {
                    let (c, y, x) = (i / (h * w), (i / w) % h, i % w);
                    0.5 + 0.4 * ((x as f32 * 0.05 + f as f32) .sin() * (y as f32 * 0.03 + c as f32).cos())
                })
                .collect()
        })
        .collect();
    let base = run(&ivggt_core::Sequential, &model, &cfg, h, w, &frames);
    for threads in [2, 3] {
        let par = ivggt_cli::exec::executor(threads).unwrap();
        let got = run(par.as_ref(), &model, &cfg, h, w, &frames);
        for (i, (a, b)) in base.iter().zip(&got).enumerate() {
            let diff = a.iter().zip(b).position(|(x, y)| x.to_bits() != y.to_bits());
            assert!(diff.is_none(), "threads={threads}: output {i} (frame {}, kind {}) differs at {diff:?}", i / 5, i % 5);
        }
    }
    assert!(base[4].iter().all(|v| v.is_finite()));
}
