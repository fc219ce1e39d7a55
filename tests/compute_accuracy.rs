//! Each compute precision against the f32 model (`--compute f32` on the f32 file): bf16 on the
//! f32 weights, int8 on the int8 file (`ivggt_quant::convert`, as `ivggt convert` writes it),
//! on the golden streams with and without eviction, with f32 KV so that only the arithmetic
//! differs. Per output the max and mean relative error, the layer budgets and cache lengths,
//! and with eviction the share of kept (layer, head, token) entries both caches hold. Then the
//! published configuration's synthetic weights at 84 px wide. Figures are printed and bounded;
//! the README's compute table comes from this test's output. The tiny model's weights are
//! random: the figures bound the arithmetic, not the real model's quality.

use ivggt_cli::demo::weights::SynthWeights;
use ivggt_core::kernels::attention::KvStorage;
use ivggt_core::kernels::dispatch::{Compute, ComputeContext};
use ivggt_core::kv::KvDtype;
use ivggt_core::model::packing::packed_weights_bytes;
use ivggt_core::model::{stream_sizes, FrameOutputs, Stream, StreamOptions, StreamVggt};
use ivggt_core::weights::{DType, WeightSource};
use ivggt_core::{ModelConfig, Parallel, Sequential};
use ivggt_quant::{convert, ModelFile, TargetDtype};
use ivggt_suite::accuracy::{keys, rel, shared_tokens, Keys};
use ivggt_suite::{golden, Converted, Tensors};

struct Run {
    /// depth, depth_conf, world_points, world_points_conf, pose_enc; all frames.
    outputs: [Vec<f32>; 5],
    budgets: Vec<Vec<u64>>,
    lens: Vec<Vec<usize>>,
    keys: Vec<Keys>,
}

const NAMES: [&str; 5] = ["depth", "depth_conf", "world_points", "world_points_conf", "pose_enc"];

fn ctx() -> ComputeContext {
    ComputeContext::new(ivggt_cli::cpu::detect())
}

/// `src`'s model packed for `compute` on `ctx`, streamed over `imgs` (`h x w`) with budget `total`.
#[allow(clippy::too_many_arguments)]
fn run<'a>(cfg: ModelConfig, src: &dyn WeightSource<'a>, compute: Compute, ctx: &ComputeContext, par: &dyn Parallel, h: usize, w: usize, imgs: &[&[f32]], total: u64, with_keys: bool) -> Run {
    run_kv(cfg, src, compute, KvDtype::F32, ctx, par, h, w, imgs, total, with_keys)
}

/// [`run`] with the KV arena stored as `kv`.
#[allow(clippy::too_many_arguments)]
fn run_kv<'a>(cfg: ModelConfig, src: &dyn WeightSource<'a>, compute: Compute, kv: KvDtype, ctx: &ComputeContext, par: &dyn Parallel, h: usize, w: usize, imgs: &[&[f32]], total: u64, with_keys: bool) -> Run {
    let mut packed = vec![0u8; packed_weights_bytes(&cfg, compute)];
    let model = StreamVggt::load(cfg, src).unwrap().pack(compute, ctx, &mut packed).unwrap();
    assert_eq!(model.compute(), compute);
    let opts = StreamOptions { total_budget: total, camera_budget: 512, kv_dtype: kv, max_frames: Some(imgs.len() as u64) };
    let sizes = stream_sizes(&cfg, h, w, par.threads(), &opts);
    let (mut ws, mut kv, mut cam) = (vec![0f32; sizes.workspace_f32], vec![0u8; sizes.kv_arena_bytes as usize], vec![0u8; sizes.camera_arena_bytes as usize]);
    let mut st = Stream::new(&cfg, h, w, &opts, &mut kv, &mut cam).unwrap();
    let n = h * w;
    let (mut d, mut dc, mut p, mut pc) = (vec![0f32; n], vec![0f32; n], vec![0f32; 3 * n], vec![0f32; n]);
    let mut r = Run { outputs: Default::default(), budgets: vec![], lens: vec![], keys: vec![] };
    for img in imgs {
        let out = FrameOutputs { depth: &mut d, depth_conf: &mut dc, points: &mut p, points_conf: &mut pc };
        let info = model.forward_frame(par, &mut st, img, &mut ws, out).unwrap();
        for (acc, m) in r.outputs.iter_mut().zip([&d[..], &dc, &p, &pc, &info.pose_enc]) {
            acc.extend_from_slice(m);
        }
        r.budgets.push(st.budgets().to_vec());
        r.lens.push((0..cfg.depth).map(|l| st.cache_len(l)).collect());
        if with_keys {
            r.keys.push(keys(st.kv_arena()));
        }
    }
    r
}

/// The tiny model's f32 file and its int8 conversion (`ivggt convert`'s), in a temporary
/// folder named after `tag` (the caller removes it).
fn tiny_files(tag: &str) -> (std::path::PathBuf, ModelFile, ModelFile) {
    let dir = std::env::temp_dir().join(format!("ivggt-compute-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let int8_path = dir.join("tiny_int8.safetensors");
    convert(&golden("tiny_model.safetensors"), &int8_path, TargetDtype::I8).unwrap();
    let (f32_file, int8_file) = (ModelFile::open(&golden("tiny_model.safetensors")).unwrap(), ModelFile::open(&int8_path).unwrap());
    (dir, f32_file, int8_file)
}

/// A golden stream's frames (CHW, one after another) and their height and width.
fn stream_frames(name: &str) -> (Vec<f32>, usize, usize) {
    let images = Tensors::load(&golden(&format!("{name}.safetensors")));
    let im = images.get("images");
    (im.f32(), im.shape[2], im.shape[3])
}

/// Worst max error over the outputs, printing each.
fn compare(what: &str, b: &Run, a: &Run) -> f64 {
    let mut worst = 0f64;
    for (i, out) in NAMES.iter().enumerate() {
        let (max, mean) = rel(&b.outputs[i], &a.outputs[i]);
        eprintln!("{what}: {out:<18} max {max:.1e} mean {mean:.1e}");
        worst = worst.max(max);
    }
    worst
}

/// Most tokens any layer's budget or cache length differs by, on any frame.
fn most_apart(a: &Run, b: &Run) -> u64 {
    let lens = |r: &Run| r.lens.iter().flatten().map(|&v| v as u64).collect::<Vec<u64>>();
    let budgets = a.budgets.iter().flatten().zip(b.budgets.iter().flatten()).map(|(p, q)| p.abs_diff(*q));
    budgets.chain(lens(a).iter().zip(lens(b)).map(|(p, q)| p.abs_diff(q))).max().unwrap_or(0)
}

/// The least share, over the frames, of kept entries both caches hold.
fn least_shared(what: &str, a: &Run, b: &Run) -> f64 {
    let mut least = 1.0f64;
    for (f, (ka, kb)) in a.keys.iter().zip(&b.keys).enumerate() {
        let (same, all) = shared_tokens(ka, ka);
        assert_eq!(same, all, "{what} frame {f}: the f32 cache does not match itself; the matching proves nothing");
        let (shared, total) = shared_tokens(ka, kb);
        least = least.min(shared as f64 / total as f64);
    }
    eprintln!("{what}: least share of kept entries common with f32 compute on any frame: {:.2}%", 100.0 * least);
    least
}

#[test]
fn each_compute_precision_stays_close_to_the_f32_model() {
    let ctx = ctx();
    eprintln!("kernels: bf16 {}, int8 {}", ctx.gemm_bf16().name(), ctx.gemm_i8().name());
    let (dir, f32_file, int8_file) = tiny_files("acc");
    let cfg = f32_file.config();
    // (stream, budget, [bf16, int8] bounds on the worst relative error of any output, least
    // share of kept entries on any frame, most tokens a budget or length may differ by).
    // Measured on Sapphire Rapids (amx-bf16 / amx-int8; the scalar kernels within 10%), worst
    // output: bf16 2.4e-2 / 6.7e-2 / 1.0e-1, int8 9.6e-2 / 1.5e-1 / 1.4e-1 (since the DPT 1x1 and
    // transposed convolutions run in the compute precision too; before: bf16 2.0e-2 / 6.6e-2 /
    // 9.4e-2, int8 8.4e-2 / 1.4e-1 / 1.5e-1); least shared
    // bf16 93.8% / 88.0%, int8 82.8% / 81.8%; budgets and lengths at most 1 token apart.
    // Bounds: about 3x the worst error, shares about 5 points below the measured.
    let cases = [
        ("tiny_stream_full", 1_000_000_000u64, [6e-2, 2.5e-1], [1.0, 1.0], 0),
        ("tiny_stream_evict", 1680, [3e-1, 4.5e-1], [0.83, 0.76], 2),
        ("tiny_stream_evict_tight", 1440, [3e-1, 4.5e-1], [0.83, 0.76], 2),
    ];
    for (name, total, bounds, shares, max_diff) in cases {
        let (im, h, w) = stream_frames(name);
        let imgs: Vec<&[f32]> = im.chunks_exact(3 * h * w).collect();
        let evicts = total < 1_000_000;
        let reference = run(cfg, &&f32_file, Compute::F32, &ctx, &Sequential, h, w, &imgs, total, evicts);
        for (i, (compute, src)) in [(Compute::Bf16, &f32_file), (Compute::Int8, &int8_file)].into_iter().enumerate() {
            let what = format!("{} compute ({}), {name} (budget {total})", compute.name(), if i == 0 { ctx.gemm_bf16().name() } else { ctx.gemm_i8().name() });
            let got = run(cfg, &src, compute, &ctx, &Sequential, h, w, &imgs, total, evicts);
            let worst = compare(&what, &got, &reference);
            assert!(worst < bounds[i], "{what}: drifted from the f32 model by {worst:.2e} (bound {:.0e})", bounds[i]);
            let apart = most_apart(&reference, &got);
            eprintln!("{what}: budgets and cache lengths at most {apart} tokens apart");
            assert!(apart <= max_diff, "{what}: budgets or cache lengths {apart} tokens apart");
            if evicts {
                let least = least_shared(&what, &reference, &got);
                assert!(least >= shares[i], "{what}: only {:.2}% of kept tokens shared on some frame", 100.0 * least);
            }
        }
        // The portable kernels through the whole model, on the no-eviction stream: the same
        // arithmetic as avx512-bf16 (bit for bit, tests/kernels_lowp.rs) and as every int8 kernel.
        if !evicts {
            let scalar = ComputeContext::scalar();
            for (i, (compute, src)) in [(Compute::Bf16, &f32_file), (Compute::Int8, &int8_file)].into_iter().enumerate() {
                let got = run(cfg, &src, compute, &scalar, &Sequential, h, w, &imgs, total, false);
                let worst = compare(&format!("{} compute (scalar), {name}", compute.name()), &got, &reference);
                assert!(worst < bounds[i], "scalar {}: drifted by {worst:.2e}", compute.name());
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// bf16 and int8 compute over an int8 KV arena (the attention then reads the int8 rows on the
/// precision's bf16 path, `--kv int8 --compute bf16|int8`) against the f32 model over f32 KV:
/// the two roundings together, on the golden streams with and without eviction.
#[test]
fn low_precision_compute_over_int8_kv_stays_close_to_the_f32_model() {
    let ctx = ctx();
    eprintln!("attention over int8 pages: bf16 {}, int8 {}", ctx.attention(Compute::Bf16).path(KvStorage::Int8).name(), ctx.attention(Compute::Int8).path(KvStorage::Int8).name());
    let (dir, f32_file, int8_file) = tiny_files("kv8");
    let cfg = f32_file.config();
    // (stream, budget, [bf16, int8] bounds on the worst relative error, least kept share).
    // Measured on Zen 5 (avx512-bf16 attention), worst output: bf16 2.4e-2 / 9.6e-2, int8
    // 9.0e-2 / 1.7e-1; least shared bf16 89.6%, int8 84.4% (with f32 KV, the test above:
    // 2.4e-2 / 6.7e-2, 9.6e-2 / 1.5e-1). Bounds: about 3x, shares about 5 points below.
    let cases = [
        ("tiny_stream_full", 1_000_000_000u64, [7.5e-2, 2.5e-1], [1.0, 1.0]),
        ("tiny_stream_evict", 1680, [3e-1, 4.5e-1], [0.84, 0.79]),
    ];
    for (name, total, bounds, shares) in cases {
        let (im, h, w) = stream_frames(name);
        let imgs: Vec<&[f32]> = im.chunks_exact(3 * h * w).collect();
        let evicts = total < 1_000_000;
        let reference = run(cfg, &&f32_file, Compute::F32, &ctx, &Sequential, h, w, &imgs, total, evicts);
        for (i, (compute, src)) in [(Compute::Bf16, &f32_file), (Compute::Int8, &int8_file)].into_iter().enumerate() {
            let what = format!("{} compute, int8 KV, {name} (budget {total})", compute.name());
            let got = run_kv(cfg, &src, compute, KvDtype::I8, &ctx, &Sequential, h, w, &imgs, total, evicts);
            let worst = compare(&what, &got, &reference);
            assert!(worst < bounds[i], "{what}: drifted from the f32 model by {worst:.2e} (bound {:.0e})", bounds[i]);
            if evicts {
                let least = least_shared(&what, &reference, &got);
                assert!(least >= shares[i], "{what}: only {:.2}% of kept tokens shared on some frame", 100.0 * least);
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// The published configuration (1024 wide, 24 + 24 blocks, DINOv2 ViT-L) with the demo's
/// synthetic weights, on 4 building photos at 84 px wide, budget 1200 (evicting from frame 2).
#[test]
fn each_compute_precision_on_the_published_configuration() {
    const FRAMES: usize = 4;
    let cfg = ModelConfig::PUBLISHED;
    let ctx = ctx();
    let synth = SynthWeights::new(&cfg, 1);
    let int8 = Converted::new(&cfg, &&synth, DType::I8);
    let dir = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/images/building"));
    let mut files: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|e| e == "jpg")).collect();
    files.sort();
    let (iw, ih) = ivggt_cli::preprocess::image_size(&files[0]).unwrap();
    let g = ivggt_cli::preprocess::geometry(iw, ih, 84, ivggt_cli::preprocess::Mode::Crop).unwrap();
    let (h, w) = (g.frame_h, g.frame_w);
    let mut rgb = vec![0u8; 3 * h * w];
    let imgs: Vec<Vec<f32>> = files[..FRAMES]
        .iter()
        .map(|f| {
            ivggt_cli::preprocess::load_frame(f, 84, ivggt_cli::preprocess::Mode::Crop, h, w, &mut rgb).unwrap();
            let mut chw = vec![0f32; 3 * h * w];
            ivggt_cli::preprocess::to_chw(&rgb, h, w, &mut chw);
            chw
        })
        .collect();
    let imgs: Vec<&[f32]> = imgs.iter().map(|v| &v[..]).collect();
    let par = ivggt_cli::exec::pool(2).unwrap();
    par.install(|| {
        let reference = run(cfg, &&synth, Compute::F32, &ctx, &par, h, w, &imgs, 1200, false);
        assert!(reference.outputs.iter().all(|o| o.iter().all(|v| v.is_finite())));
        // Measured worst output (the pose; the maps of these synthetic weights vary little):
        // bf16 5.2e-2, int8 4.3e-2. Bounds: about 3x.
        let cases: [(Compute, &dyn WeightSource<'_>, f64); 2] = [(Compute::Bf16, &&synth, 1.5e-1), (Compute::Int8, &&int8, 1.5e-1)];
        for (compute, src, bound) in cases {
            let what = format!("published config, {} compute, {h}x{w}, budget 1200", compute.name());
            let got = run(cfg, src, compute, &ctx, &par, h, w, &imgs, 1200, false);
            let worst = compare(&what, &got, &reference);
            assert!(worst < bound, "{what}: drifted from the f32 model by {worst:.2e} (bound {bound:.0e})");
        }
    });
}

/// The size function `ivggt info` forecasts with (`packed_source_bytes`) counts exactly the
/// stored bytes packing repacked, whose mapped pages `ivggt run` then releases: f32, f16 and
/// int8 files, on the tiny model and on the published configuration.
#[test]
fn the_released_bytes_forecast_is_what_packing_read() {
    let ctx = ctx();
    let dir = std::env::temp_dir().join(format!("ivggt-compute-src-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for (dtype, compute) in [(TargetDtype::F32, Compute::Bf16), (TargetDtype::F16, Compute::Bf16), (TargetDtype::I8, Compute::Int8)] {
        let path = dir.join(format!("tiny_{dtype:?}.safetensors"));
        convert(&golden("tiny_model.safetensors"), &path, dtype).unwrap();
        let file = ModelFile::open(&path).unwrap();
        let cfg = file.config();
        let mut packed = vec![0u8; packed_weights_bytes(&cfg, compute)];
        let model = StreamVggt::load(cfg, &&file).unwrap().pack(compute, &ctx, &mut packed).unwrap();
        let want = ivggt_core::model::packing::packed_source_bytes(&cfg, compute, model.matrix_elem_bytes()) as u64;
        assert_eq!(model.packed_source_bytes(), want, "{dtype:?} file, {} compute", compute.name());
        assert!(want > 0 && want < model.weight_bytes(), "{dtype:?}: {want} of {}", model.weight_bytes());
    }
    let _ = std::fs::remove_dir_all(&dir);
    let cfg = ModelConfig::PUBLISHED;
    let synth = SynthWeights::new(&cfg, 1);
    let int8 = Converted::new(&cfg, &&synth, DType::I8);
    let mut packed = vec![0u8; packed_weights_bytes(&cfg, Compute::Int8)];
    let model = StreamVggt::load(cfg, &&int8).unwrap().pack(Compute::Int8, &ctx, &mut packed).unwrap();
    assert_eq!(model.packed_source_bytes(), ivggt_core::model::packing::packed_source_bytes(&cfg, Compute::Int8, 1) as u64);
}
