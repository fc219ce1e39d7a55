//! Parity of the whole model with upstream on the golden streams: every output of every frame,
//! the DINOv2 patch tokens, recorded aggregator layers, and cache lengths, within
//! `|ours − ref| ≤ 1e-3·(1 + |ref|)`. Also shows the tolerance bites: a model with the
//! first-frame camera/register tokens used for every frame fails it.

use ivggt_core::kv::KvDtype;
use ivggt_core::model::dino::Dino;
use ivggt_core::model::workspace::Bump;
use ivggt_core::model::{stream_sizes, FrameOutputs, Stream, StreamOptions, StreamVggt};
use ivggt_core::weights::{Bound, Loader};
use ivggt_core::{ModelConfig, Parallel, Sequential};
use ivggt_suite::{golden, parity, Parity, Tensors, TOL};

fn model_tensors() -> Tensors {
    Tensors::load(&golden("tiny_model.safetensors"))
}

/// Everything one streamed run produced, frame-major like the golden files.
#[derive(Default)]
struct Run {
    depth: Vec<f32>,
    depth_conf: Vec<f32>,
    points: Vec<f32>,
    points_conf: Vec<f32>,
    pose_enc: Vec<f32>,
    extrinsic: Vec<f32>,
    intrinsic: Vec<f32>,
    budgets: Vec<i64>,
    cache_len: Vec<i64>,
    cam_cache_len: Vec<i64>,
    last_scores: Vec<f32>,
    taps: Vec<(String, Vec<f32>)>,
    tightened: u64,
}

fn run_stream(weights: &Tensors, reference: &Tensors, opts: StreamOptions, par: &dyn Parallel) -> Run {
    let cfg = ModelConfig::TINY;
    let model = StreamVggt::load(cfg, &weights).expect("load tiny model");
    let images = reference.get("images");
    let (s, h, w) = (images.shape[0], images.shape[2], images.shape[3]);
    let images = images.f32();
    let sizes = stream_sizes(&cfg, h, w, par.threads(), &opts);
    let mut ws = vec![0f32; sizes.workspace_f32];
    let mut kv = vec![0u8; sizes.kv_arena_bytes as usize];
    let mut cam = vec![0u8; sizes.camera_arena_bytes as usize];
    let mut stream = Stream::new(&cfg, h, w, &opts, &mut kv, &mut cam).expect("stream");
    let mut run = Run::default();
    let n = h * w;
    let (mut d, mut dc, mut p, mut pc) = (vec![0f32; n], vec![0f32; n], vec![0f32; 3 * n], vec![0f32; n]);
    let c = cfg.embed_dim;
    for f in 0..s {
        let img = &images[f * 3 * n..(f + 1) * 3 * n];
        let out = FrameOutputs { depth: &mut d, depth_conf: &mut dc, points: &mut p, points_conf: &mut pc };
        let mut taps = Vec::new();
        let mut tap = |layer: usize, fo: &[f32], go: &[f32]| {
            if [0, 11, 23].contains(&layer) && (f == 0 || f == s - 1) {
                let tokens = fo.len() / c;
                let mut cat = Vec::with_capacity(2 * fo.len());
                for t in 0..tokens {
                    cat.extend_from_slice(&fo[t * c..(t + 1) * c]);
                    cat.extend_from_slice(&go[t * c..(t + 1) * c]);
                }
                taps.push((format!("frame{f}_agg_layer{layer}"), cat));
            }
        };
        let info = model.forward_frame_tapped(par, &mut stream, img, &mut ws, out, &mut tap).expect("frame");
        run.taps.extend(taps);
        run.depth.extend_from_slice(&d);
        run.depth_conf.extend_from_slice(&dc);
        run.points.extend_from_slice(&p);
        run.points_conf.extend_from_slice(&pc);
        run.pose_enc.extend_from_slice(&info.pose_enc);
        run.extrinsic.extend(info.extrinsic.iter().flatten());
        run.intrinsic.extend(info.intrinsic.iter().flatten());
        run.budgets.extend(stream.budgets().iter().map(|b| *b as i64));
        run.cache_len.extend((0..cfg.depth).map(|l| stream.cache_len(l) as i64));
        run.cam_cache_len.extend((0..cfg.camera_trunk_depth).map(|b| stream.camera_cache_len(b) as i64));
        run.last_scores.extend_from_slice(stream.last_scores());
    }
    run.tightened = stream.tightened();
    run
}

fn opts_for(reference: &Tensors) -> StreamOptions {
    let total: u64 = reference.metadata["total_budget"].parse().unwrap();
    let frames = reference.get("images").shape[0] as u64;
    StreamOptions { total_budget: total, camera_budget: 512, kv_dtype: KvDtype::F32, max_frames: Some(frames) }
}

/// Compares every output; returns the worst parity per output name.
fn compare(run: &Run, reference: &Tensors) -> Vec<(&'static str, Parity)> {
    let mut v = vec![
        ("depth", parity(&run.depth, &reference.f32("depth"))),
        ("depth_conf", parity(&run.depth_conf, &reference.f32("depth_conf"))),
        ("world_points", parity(&run.points, &reference.f32("world_points"))),
        ("world_points_conf", parity(&run.points_conf, &reference.f32("world_points_conf"))),
        ("pose_enc", parity(&run.pose_enc, &reference.f32("pose_enc"))),
        ("extrinsic", parity(&run.extrinsic, &reference.f32("extrinsic"))),
        ("intrinsic", parity(&run.intrinsic, &reference.f32("intrinsic"))),
        ("last_scores", parity(&run.last_scores, &reference.f32("last_scores"))),
    ];
    for (name, t) in &run.taps {
        let p = parity(t, &reference.f32(name));
        v.push((if name.ends_with("layer0") { "agg_layer0" } else if name.ends_with("layer11") { "agg_layer11" } else { "agg_layer23" }, p));
    }
    v
}

fn assert_parity(file: &str, par: &dyn Parallel) {
    let weights = model_tensors();
    let reference = Tensors::load(&golden(file));
    let run = run_stream(&weights, &reference, opts_for(&reference), par);
    for (name, p) in compare(&run, &reference) {
        eprintln!("{file} threads={} {name}: worst {:.3e} (abs {:.3e}) over {}", par.threads(), p.worst, p.worst_abs, p.count);
        assert!(p.worst <= TOL, "{file}: {name} differs from upstream: worst {:.3e} at element {}", p.worst, p.at);
    }
    assert_eq!(run.budgets, reference.get("budgets").i64(), "{file}: layer budgets");
    assert_eq!(run.cache_len, reference.get("cache_len").i64(), "{file}: aggregator cache lengths");
    assert_eq!(run.cam_cache_len, reference.get("cam_cache_len").i64(), "{file}: camera cache lengths");
    assert_eq!(run.tightened, 0, "{file}: the arena had to tighten a budget");
}

#[test]
fn dino_patch_tokens_match_upstream() {
    let weights = model_tensors();
    let reference = Tensors::load(&golden("tiny_dino.safetensors"));
    let cfg = ModelConfig::TINY;
    let bound = Bound::default();
    let src = &weights;
    let l = Loader::new(&src, &bound);
    let dino = Dino::load(&l.pp("aggregator").pp("patch_embed"), &cfg).unwrap();
    let images = reference.get("images");
    let (h, w) = (images.shape[2], images.shape[3]);
    let images = images.f32();
    let want = reference.f32("patch_tokens");
    let p = cfg.frame_tokens(h, w);
    let c = cfg.embed_dim;
    let mut ws = vec![0f32; ivggt_core::model::dino::scratch_len(&cfg, h, w, 1)];
    let mut x = vec![0f32; p * c];
    let mut got = Vec::new();
    for f in 0..2 {
        dino.forward(&Sequential, &images[f * 3 * h * w..(f + 1) * 3 * h * w], h, w, &mut x, &mut Bump::new(&mut ws), 1).unwrap();
        got.extend_from_slice(&x[cfg.special_tokens() * c..]);
    }
    let pr = parity(&got, &want);
    eprintln!("dino patch tokens: worst {:.3e}", pr.worst);
    assert!(pr.worst <= TOL, "DINOv2 patch tokens differ: worst {:.3e} at {}", pr.worst, pr.at);
}

#[test]
fn stream_full_matches_upstream() {
    assert_parity("tiny_stream_full.safetensors", &Sequential);
}

#[test]
fn stream_full_matches_upstream_on_two_threads() {
    let par = ivggt_cli::exec::pool(2).unwrap();
    assert_parity("tiny_stream_full.safetensors", &par);
}

#[test]
fn stream_98x98_uses_stored_pos_embed_and_matches() {
    assert_parity("tiny_stream_98x98.safetensors", &Sequential);
}

#[test]
fn stream_126x154_interpolates_pos_embed_and_matches() {
    assert_parity("tiny_stream_126x154.safetensors", &Sequential);
}

#[test]
fn stream_evict_matches_upstream_budgets_and_cache() {
    assert_parity("tiny_stream_evict.safetensors", &Sequential);
}

#[test]
fn stream_evict_tight_matches_upstream_budgets_and_cache() {
    let par = ivggt_cli::exec::pool(2).unwrap();
    assert_parity("tiny_stream_evict_tight.safetensors", &par);
}

/// The tolerance is not loose: using the first frame's camera and register tokens for every
/// frame (a plausible porting slip) moves later frames' outputs far outside it.
#[test]
fn first_frame_tokens_for_every_frame_fails_parity() {
    let mut weights = model_tensors();
    for name in ["aggregator.camera_token", "aggregator.register_token"] {
        let t = weights.map.get_mut(name).unwrap();
        let mut v = t.f32();
        let half = v.len() / 2;
        let (first, later) = v.split_at_mut(half);
        later.copy_from_slice(first);
        *t = owned_f32(&t.shape.clone(), &v);
    }
    let reference = Tensors::load(&golden("tiny_stream_full.safetensors"));
    let run = run_stream(&weights, &reference, opts_for(&reference), &Sequential);
    let results = compare(&run, &reference);
    let worst = results.iter().map(|(_, p)| p.worst).fold(0.0, f64::max);
    eprintln!("wrong variant worst error {worst:.3e}");
    assert!(worst > 10.0 * TOL, "a wrong token split went unnoticed (worst {worst:.3e})");
}

fn owned_f32(shape: &[usize], v: &[f32]) -> ivggt_suite::Owned {
    ivggt_suite::Owned::from_f32(shape, v)
}
