//! The rolling memory beyond upstream's own vectors: eviction against an independent naive
//! implementation across page boundaries, budgets below the anchor (where upstream raises),
//! an arena too small for the budgets in flight (tightening, counted), a bounded camera cache,
//! f16 KV storage, and the arena's byte bound.
// The reference loops index heads and tokens by number, as the arena's layout is described.
#![allow(clippy::needless_range_loop)]

use ivggt_core::kv::arena::{arena_bytes, pool_pages, KvArena, PAGE_TOKENS};
use ivggt_core::kv::evict::{evict_scratch_len, update_layer, NewTokens};
use ivggt_core::kv::{kv_arena_bytes, KvDtype};
use ivggt_core::model::{stream_sizes, FrameOutputs, Stream, StreamOptions, StreamVggt};
use ivggt_core::ModelConfig;
use ivggt_suite::{golden, parity, Tensors};

/// Upstream's eviction on plain vectors: per head, normalise candidate keys, mean them, score
/// by dot product with the mean, keep the `budget - anchor` lowest in order.
fn naive_evict(cache: &mut [Vec<Vec<f32>>], anchor: usize, budget: usize) {
    for head in cache.iter_mut() {
        let cand = &head[anchor..];
        let norm: Vec<Vec<f32>> = cand
            .iter()
            .map(|k| {
                let n = k.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
                k.iter().map(|v| v / n).collect()
            })
            .collect();
        let d = norm[0].len();
        let mean: Vec<f32> = (0..d).map(|e| norm.iter().map(|k| k[e]).sum::<f32>() / norm.len() as f32).collect();
        let scores: Vec<f32> = norm.iter().map(|k| k.iter().zip(&mean).map(|(a, b)| a * b).sum()).collect();
        let mut order: Vec<usize> = (0..scores.len()).collect();
        order.sort_by(|a, b| scores[*a].total_cmp(&scores[*b]));
        let mut keep: Vec<usize> = order[..budget - anchor].to_vec();
        keep.sort();
        let kept: Vec<Vec<f32>> = keep.iter().map(|&j| cand[j].clone()).collect();
        head.truncate(anchor);
        head.extend(kept);
    }
}

struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

#[test]
fn eviction_matches_a_naive_implementation_across_pages() {
    let (heads, d, frame) = (3, 8, 37);
    let anchor = frame;
    for dtype in [KvDtype::F32, KvDtype::F16, KvDtype::I8] {
        let cap = 400u64;
        let mut region = vec![0u8; arena_bytes(2, heads, d, cap, dtype) as usize];
        let mut arena = KvArena::new(&mut region, 2, heads, d, cap, dtype).unwrap();
        let mut reference: Vec<Vec<Vec<f32>>> = vec![Vec::new(); heads];
        let mut rng = Lcg(7);
        let mut scratch = vec![0f32; evict_scratch_len(pool_pages(2, cap) as usize * PAGE_TOKENS, frame, d)];
        let stride = 3 * heads * d;
        for f in 0..12 {
            // Budgets that shrink and grow, crossing 64-token page boundaries both ways.
            let budget = [200, 150, 64, 129, 70, 300][f % 6];
            let data: Vec<f32> = (0..frame * stride).map(|_| rng.next()).collect();
            let rounded: Vec<f32> = match dtype {
                KvDtype::F32 => data.clone(),
                KvDtype::F16 => data.iter().map(|v| half::f16::from_f32(*v).to_f32()).collect(),
                // int8: each (token, head) row of d values quantised with its own scale.
                KvDtype::I8 => data
                    .chunks(d)
                    .flat_map(|row| {
                        let mut q = vec![0i8; d];
                        let s = ivggt_core::kernels::kv_int8::quantise_row(row, &mut q);
                        q.into_iter().map(move |v| v as f32 * s)
                    })
                    .collect(),
            };
            for h in 0..heads {
                for t in 0..frame {
                    let o = t * stride + heads * d + h * d;
                    reference[h].push(rounded[o..o + d].to_vec());
                }
            }
            if f > 0 && reference[0].len() > budget {
                naive_evict(&mut reference, anchor, budget);
            }
            let new = NewTokens { data: &data, n: frame, stride, k_off: heads * d, v_off: 2 * heads * d };
            let up = update_layer(&mut arena, 1, anchor, &new, budget, &mut scratch).unwrap();
            assert!(!up.tightened);
            assert_eq!(arena.len(1), reference[0].len(), "{dtype:?} frame {f}: cache length");
            // Read the arena's keys back through its attention blocks.
            let mut got: Vec<Vec<Vec<f32>>> = vec![Vec::new(); heads];
            use ivggt_core::kernels::attention::{KvBlocks, KvData};
            arena.blocks(1).for_each_block(&mut |b| {
                for h in 0..heads {
                    for t in 0..b.len {
                        let o = t * b.token_stride + h * b.head_stride;
                        let k: Vec<f32> = match b.k {
                            KvData::F32(s) => s[o..o + d].to_vec(),
                            KvData::F16(s) => s[o..o + d].iter().map(|v| v.to_f32()).collect(),
                            KvData::I8 { q, scale } => q[o..o + d].iter().map(|&v| v as f32 * scale[o / d]).collect(),
                        };
                        got[h].push(k);
                    }
                }
            });
            assert_eq!(got, reference, "{dtype:?} frame {f}: kept keys differ from the naive eviction");
        }
        assert_eq!(arena.len(0), 0, "another layer was touched");
    }
}

fn tiny() -> (Tensors, Tensors) {
    (Tensors::load(&golden("tiny_model.safetensors")), Tensors::load(&golden("tiny_stream_full.safetensors")))
}

struct Observed {
    budgets: Vec<Vec<u64>>,
    lens: Vec<Vec<usize>>,
    cam_lens: Vec<Vec<usize>>,
    pose: Vec<f32>,
    depth: Vec<f32>,
    tightened: u64,
    pages: Vec<(usize, usize)>,
}

fn observe(weights: &Tensors, images: &Tensors, opts: StreamOptions) -> Observed {
    let cfg = ModelConfig::TINY;
    let model = StreamVggt::load(cfg, &weights).unwrap();
    let im = images.get("images");
    let (s, h, w) = (im.shape[0], im.shape[2], im.shape[3]);
    let im = im.f32();
    let sizes = stream_sizes(&cfg, h, w, 1, &opts);
    let mut ws = vec![0f32; sizes.workspace_f32];
    let mut kv = vec![0u8; sizes.kv_arena_bytes as usize];
    let mut cam = vec![0u8; sizes.camera_arena_bytes as usize];
    let mut stream = Stream::new(&cfg, h, w, &opts, &mut kv, &mut cam).unwrap();
    let n = h * w;
    let (mut d, mut dc, mut p, mut pc) = (vec![0f32; n], vec![0f32; n], vec![0f32; 3 * n], vec![0f32; n]);
    let mut o = Observed { budgets: vec![], lens: vec![], cam_lens: vec![], pose: vec![], depth: vec![], tightened: 0, pages: vec![] };
    for f in 0..s {
        let out = FrameOutputs { depth: &mut d, depth_conf: &mut dc, points: &mut p, points_conf: &mut pc };
        let info = model.forward_frame(&ivggt_core::Sequential, &mut stream, &im[f * 3 * n..(f + 1) * 3 * n], &mut ws, out).unwrap();
        assert!(info.pose_enc.iter().all(|v| v.is_finite()) && d.iter().all(|v| v.is_finite()));
        o.budgets.push(stream.budgets().to_vec());
        o.lens.push((0..cfg.depth).map(|l| stream.cache_len(l)).collect());
        o.cam_lens.push((0..cfg.camera_trunk_depth).map(|b| stream.camera_cache_len(b)).collect());
        o.pose.extend_from_slice(&info.pose_enc);
        o.depth.extend_from_slice(&d);
        o.pages.push(stream.kv_pages());
    }
    o.tightened = stream.tightened();
    o
}

fn opts(total: u64) -> StreamOptions {
    StreamOptions { total_budget: total, camera_budget: 512, kv_dtype: KvDtype::F32, max_frames: Some(10) }
}

/// Our rule where upstream raises: a layer whose budget falls below the anchor frame keeps the
/// anchor and nothing else; otherwise a layer holds `min(previous + frame, budget)`.
#[test]
fn budgets_below_the_anchor_keep_the_anchor_and_keep_running() {
    let (weights, images) = tiny();
    let failures: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(golden("tiny_upstream_failures.json")).unwrap()).unwrap();
    let anchor = ModelConfig::TINY.frame_tokens(56, 84);
    for total in [1200u64, 960] {
        assert!(failures.get(total.to_string()).is_some(), "upstream is recorded as failing at {total}");
        let o = observe(&weights, &images, opts(total));
        let mut below = 0;
        for f in 1..o.lens.len() {
            for l in 0..24 {
                let b = o.budgets[f][l] as usize;
                below += (b < anchor) as usize;
                let want = (o.lens[f - 1][l] + anchor).min(b.max(anchor));
                assert_eq!(o.lens[f][l], want, "budget {total} frame {f} layer {l} (budget {b})");
            }
        }
        assert!(below > 0, "budget {total} never went below the anchor; the test would prove nothing");
        assert_eq!(o.tightened, 0);
    }
}

/// An arena sized for 2 frames while 10 arrive (a lying `max_frames`) cannot honour the
/// budgets: layers keep what fits, the events are counted, nothing fails.
#[test]
fn an_arena_too_small_for_the_budgets_tightens_and_counts() {
    let (weights, images) = tiny();
    let o = observe(&weights, &images, StreamOptions { max_frames: Some(2), ..opts(1680) });
    assert!(o.tightened > 0, "no tightening recorded");
    for (f, (used, total)) in o.pages.iter().enumerate() {
        assert!(used <= total, "frame {f}: {used} of {total} pages");
    }
    let full = observe(&weights, &images, opts(1680));
    assert_eq!(full.tightened, 0);
}

/// The camera trunk's caches stop at their budget (upstream's grow by 4 tokens a frame); the
/// first frame's steps stay as the anchor, and frames before the budget fills are unchanged.
#[test]
fn camera_cache_is_bounded() {
    let (weights, images) = tiny();
    let bounded = observe(&weights, &images, StreamOptions { camera_budget: 10, ..opts(1_000_000_000) });
    let unbounded = observe(&weights, &images, opts(1_000_000_000));
    for (f, lens) in bounded.cam_lens.iter().enumerate() {
        for &l in lens {
            assert_eq!(l, (4 * (f + 1)).min(10), "frame {f}");
        }
    }
    assert_eq!(unbounded.cam_lens.last().unwrap(), &vec![40; 4]);
    // Frames 0 and 1 fit in 10 tokens: identical poses; later ones differ.
    assert_eq!(&bounded.pose[..18], &unbounded.pose[..18]);
    assert_ne!(&bounded.pose[18..], &unbounded.pose[18..]);
}

/// f16 keys and values: the measured worst error against the f32 cache on the golden stream.
#[test]
fn f16_kv_stays_close_to_f32() {
    let (weights, images) = tiny();
    let evict = Tensors::load(&golden("tiny_stream_evict.safetensors"));
    for (imgs, total) in [(&images, 1_000_000_000u64), (&evict, 1680)] {
        let a = observe(&weights, imgs, opts(total));
        let b = observe(&weights, imgs, StreamOptions { kv_dtype: KvDtype::F16, ..opts(total) });
        let (pd, pp) = (parity(&b.depth, &a.depth), parity(&b.pose, &a.pose));
        eprintln!("f16 KV at budget {total}: depth worst {:.3e}, pose worst {:.3e}", pd.worst, pp.worst);
        // Measured 1.4e-4 (depth) and 5.9e-5 (pose) at both budgets. f16 rounds each cached
        // value by up to 4.9e-4 relative; attention averages those errors, so outputs should
        // stay below that per-value bound, and 1e-3 allows for accumulation through 24 layers
        // while a layout or page mix-up (errors of order 1) still fails.
        assert!(pd.worst < 1e-3 && pp.worst < 1e-3, "f16 KV drifted: depth {:.3e}, pose {:.3e}", pd.worst, pp.worst);
    }
}
/// The bound is exactly the formula in the README, and an arena one byte short is refused.
#[test]
fn arena_bound_is_the_documented_formula() {
    let cfg = ModelConfig::PUBLISHED;
    let p = cfg.frame_tokens(392, 518);
    assert_eq!(p, 1041);
    let budget = 1_200_000u64;
    let tokens = budget + p as u64; // the budget plus one frame in flight
    let pages = tokens.div_ceil(PAGE_TOKENS as u64) + cfg.depth as u64;
    let formula = pages * (2 * 1024 * PAGE_TOKENS as u64 * 2) + pages * 4 * (cfg.depth as u64 + 1) + 64;
    assert_eq!(pool_pages(cfg.depth, tokens), pages);
    assert_eq!(kv_arena_bytes(&cfg, budget, p, KvDtype::F16), formula);
    assert_eq!(kv_arena_bytes(&cfg, budget, p, KvDtype::F32), formula + pages * (2 * 1024 * PAGE_TOKENS as u64 * 2));
    // Compile-time use, as an application would write it.
    const BYTES: u64 = kv_arena_bytes(&ModelConfig::PUBLISHED, 1_200_000, 1041, KvDtype::F16);
    const _: () = assert!(BYTES < 5 * 1024 * 1024 * 1024);
    assert_eq!(BYTES, formula);
    // int8: one byte per element plus an f32 scale per (token, head) row of K and of V.
    let heads = cfg.num_heads as u64;
    let formula_i8 = pages * (2 * 1024 * PAGE_TOKENS as u64 + 2 * heads * PAGE_TOKENS as u64 * 4) + pages * 4 * (cfg.depth as u64 + 1) + 64;
    assert_eq!(kv_arena_bytes(&cfg, budget, p, KvDtype::I8), formula_i8);
    assert_eq!(formula_i8, 2_618_788_988);
    // The bound, at compile time: the int8 arena is at most 0.55x the f16 one.
    const BYTES_I8: u64 = kv_arena_bytes(&ModelConfig::PUBLISHED, 1_200_000, 1041, KvDtype::I8);
    const _: () = assert!(BYTES_I8 * 100 <= BYTES * 55);

    // The tiny model: a region of exactly the bound works, one byte less is refused.
    let tiny = ModelConfig::TINY;
    let cap = 1000 + 11;
    let need = arena_bytes(tiny.depth, tiny.num_heads, tiny.head_dim(), cap, KvDtype::F32) as usize;
    let mut region = vec![0u8; need + 1];
    // Start one byte in, so the region is as misaligned as a `[u8]` static can be.
    let ok = ivggt_core::kv::KvArena::new(&mut region[1..need + 1], tiny.depth, tiny.num_heads, tiny.head_dim(), cap, KvDtype::F32);
    assert!(ok.is_ok(), "{:?}", ok.err());
    let short = ivggt_core::kv::KvArena::new(&mut region[1..need], tiny.depth, tiny.num_heads, tiny.head_dim(), cap, KvDtype::F32);
    assert_eq!(
        short.err().map(|e| e.to_string()),
        Some(format!("KV arena region too small: needs {need}, got {}", need - 1))
    );
}
