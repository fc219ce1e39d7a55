//! int8 KV storage against f32 KV on the golden streams, with and without eviction: each
//! output's max and mean relative error, the layer budgets and cache lengths, and the kept-token
//! sets compared frame by frame (every layer, every head). Figures are printed and bounded; the
//! README's int8-KV table comes from this test's output.

use ivggt_core::kv::KvDtype;
use ivggt_suite::accuracy::{keys, rel, shared_tokens, Keys};
use ivggt_core::model::{stream_sizes, FrameOutputs, Stream, StreamOptions, StreamVggt};
use ivggt_core::{ModelConfig, Sequential};
use ivggt_suite::{golden, Tensors};

struct Run {
    /// depth, depth_conf, world_points, world_points_conf, pose_enc; all frames.
    outputs: [Vec<f32>; 5],
    budgets: Vec<Vec<u64>>,
    lens: Vec<Vec<usize>>,
    keys: Vec<Keys>,
}

fn run(weights: &Tensors, images: &Tensors, total: u64, kv_dtype: KvDtype) -> Run {
    let cfg = ModelConfig::TINY;
    let model = StreamVggt::load(cfg, &weights).unwrap();
    let im = images.get("images");
    let (s, h, w) = (im.shape[0], im.shape[2], im.shape[3]);
    let im = im.f32();
    let opts = StreamOptions {
        total_budget: total,
        camera_budget: 512,
        kv_dtype,
        max_frames: Some(s as u64),
    };
    let sizes = stream_sizes(&cfg, h, w, 1, &opts);
    let (mut ws, mut kv, mut cam) = (
        vec![0f32; sizes.workspace_f32],
        vec![0u8; sizes.kv_arena_bytes as usize],
        vec![0u8; sizes.camera_arena_bytes as usize],
    );
    let mut st = Stream::new(&cfg, h, w, &opts, &mut kv, &mut cam).unwrap();
    let n = h * w;
    let (mut d, mut dc, mut p, mut pc) = (vec![0f32; n], vec![0f32; n], vec![0f32; 3 * n], vec![0f32; n]);
    let mut r = Run {
        outputs: Default::default(),
        budgets: vec![],
        lens: vec![],
        keys: vec![],
    };
    for f in 0..s {
        let out = FrameOutputs {
            depth: &mut d,
            depth_conf: &mut dc,
            points: &mut p,
            points_conf: &mut pc,
        };
        let info = model
            .forward_frame(&Sequential, &mut st, &im[f * 3 * n..(f + 1) * 3 * n], &mut ws, out)
            .unwrap();
        for (acc, m) in r.outputs.iter_mut().zip([&d[..], &dc, &p, &pc, &info.pose_enc]) {
            acc.extend_from_slice(m);
        }
        r.budgets.push(st.budgets().to_vec());
        r.lens.push((0..cfg.depth).map(|l| st.cache_len(l)).collect());
        r.keys.push(keys(st.kv_arena()));
    }
    assert_eq!(st.tightened(), 0);
    r
}

const NAMES: [&str; 5] = ["depth", "depth_conf", "world_points", "world_points_conf", "pose_enc"];

#[test]
fn int8_kv_stays_close_to_f32_kv() {
    let weights = Tensors::load(&golden("tiny_model.safetensors"));
    // (stream, budget, bound on the worst relative error of any output, least share of kept
    // tokens common to both caches on any frame, most tokens a layer's budget or length may
    // differ by).
    let cases = [
        // Measured: worst 2.0e-3 / 6.4e-2 / 9.4e-2; least shared 100% / 94.0% / 89.4% (the
        // share falls frame by frame as near-tied scores swap and the swaps compound); budgets
        // and lengths at most 1 token apart.
        ("tiny_stream_full", 1_000_000_000u64, 1e-2, 1.0, 0),
        ("tiny_stream_evict", 1680, 2e-1, 0.85, 2),
        ("tiny_stream_evict_tight", 1440, 2e-1, 0.8, 2),
    ];
    for (name, total, bound, least_shared, max_token_diff) in cases {
        let images = Tensors::load(&golden(&format!("{name}.safetensors")));
        let a = run(&weights, &images, total, KvDtype::F32);
        // f16 under the same bounds, for the README's comparison; int8 is what is tested.
        for dtype in [KvDtype::F16, KvDtype::I8] {
            let b = run(&weights, &images, total, dtype);
            let mut worst = 0f64;
            for (i, out) in NAMES.iter().enumerate() {
                let (max, mean) = rel(&b.outputs[i], &a.outputs[i]);
                eprintln!("{dtype:?} KV, {name} (budget {total}): {out:<18} max {max:.1e} mean {mean:.1e}");
                worst = worst.max(max);
            }
            assert!(
                worst < bound,
                "{name}: {dtype:?} KV drifted from f32 KV by {worst:.2e} (bound {bound:.0e})"
            );
            // Budgets are floor(softmax(scores) · total): perturbed scores move a few by a token.
            let most_apart = |x: &[Vec<u64>], y: &[Vec<u64>]| {
                x.iter()
                    .flatten()
                    .zip(y.iter().flatten())
                    .map(|(p, q)| p.abs_diff(*q))
                    .max()
                    .unwrap_or(0)
            };
            let lens = |r: &Run| {
                r.lens
                    .iter()
                    .map(|l| l.iter().map(|&v| v as u64).collect())
                    .collect::<Vec<Vec<u64>>>()
            };
            let (db, dl) = (most_apart(&a.budgets, &b.budgets), most_apart(&lens(&a), &lens(&b)));
            eprintln!("{dtype:?} KV, {name}: layer budgets at most {db} apart, cache lengths at most {dl} apart");
            assert!(
                db <= max_token_diff && dl <= max_token_diff,
                "{name}: budgets {db} / cache lengths {dl} tokens apart"
            );
            let mut least = 1.0f64;
            for (f, (ka, kb)) in a.keys.iter().zip(&b.keys).enumerate() {
                let (shared, total_kept) = shared_tokens(ka, kb);
                let (same, all) = shared_tokens(ka, ka);
                assert_eq!(
                    same, all,
                    "{name} frame {f}: the f32 cache does not match itself; the matching proves nothing"
                );
                let frac = shared as f64 / total_kept as f64;
                eprintln!("{dtype:?} KV, {name} frame {f}: {shared} of {total_kept} kept (layer, head, token) entries shared with f32 KV ({:.2}%)", 100.0 * frac);
                least = least.min(frac);
            }
            assert!(
                least >= least_shared,
                "{dtype:?} {name}: only {:.2}% of kept tokens shared on some frame",
                100.0 * least
            );
        }
    }
}
