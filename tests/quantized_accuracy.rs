//! f16 and int8 model files against the f32 reference on the golden streams: the tiny model is
//! converted with `ivggt_quant::convert` (as `ivggt convert` does), loaded zero-copy through
//! `ModelFile`, and streamed; each output's max and mean relative error against the f32 run
//! and the file-size ratios are measured, printed, and bounded.

use ivggt_core::kernels::dispatch::{Compute, ComputeContext};
use ivggt_core::kv::KvDtype;
use ivggt_suite::accuracy::rel;
use ivggt_core::model::{stream_sizes, FrameOutputs, Stream, StreamOptions, StreamVggt};
use ivggt_core::Sequential;
use ivggt_quant::{convert, ModelFile, TargetDtype};
use ivggt_suite::{golden, Tensors};

struct Outputs {
    maps: [Vec<f32>; 4],
    pose: Vec<f32>,
}

fn stream(file: &ModelFile, reference: &Tensors, total: u64, compute: Compute) -> Outputs {
    let cfg = file.config();
    let ctx = ComputeContext::new(ivggt_cli::cpu::detect());
    let mut packed = vec![0u8; ivggt_core::model::packing::packed_weights_bytes(&cfg, compute)];
    let model = StreamVggt::load(cfg, &file).unwrap().pack(compute, &ctx, &mut packed).unwrap();
    let im = reference.get("images");
    let (s, h, w) = (im.shape[0], im.shape[2], im.shape[3]);
    let im = im.f32();
    let opts = StreamOptions { total_budget: total, camera_budget: 512, kv_dtype: KvDtype::F32, max_frames: Some(s as u64) };
    let sizes = stream_sizes(&cfg, h, w, 1, &opts);
    let (mut ws, mut kv, mut cam) = (vec![0f32; sizes.workspace_f32], vec![0u8; sizes.kv_arena_bytes as usize], vec![0u8; sizes.camera_arena_bytes as usize]);
    let mut st = Stream::new(&cfg, h, w, &opts, &mut kv, &mut cam).unwrap();
    let n = h * w;
    let (mut d, mut dc, mut p, mut pc) = (vec![0f32; n], vec![0f32; n], vec![0f32; 3 * n], vec![0f32; n]);
    let mut o = Outputs { maps: Default::default(), pose: vec![] };
    for f in 0..s {
        let out = FrameOutputs { depth: &mut d, depth_conf: &mut dc, points: &mut p, points_conf: &mut pc };
        let info = model.forward_frame(&Sequential, &mut st, &im[f * 3 * n..(f + 1) * 3 * n], &mut ws, out).unwrap();
        for (acc, m) in o.maps.iter_mut().zip([&d, &dc, &p, &pc]) {
            acc.extend_from_slice(m);
        }
        o.pose.extend_from_slice(&info.pose_enc);
    }
    o
}

#[test]
fn f16_and_int8_files_stay_close_to_f32() {
    let dir = std::env::temp_dir().join(format!("ivggt-quant-acc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let src = golden("tiny_model.safetensors");
    let f32_file = ModelFile::open(&src).unwrap();
    let src_bytes = std::fs::metadata(&src).unwrap().len() as f64;
    let names = ["depth", "depth_conf", "world_points", "world_points_conf", "pose_enc"];
    let sizes = [("f16", 0.529), ("int8", 0.322)];
    // (max, mean) bounds, about 2x what was measured (printed below; README table). f16
    // rounds weights by 2^-11 relative; int8 per row by up to max|w|/254. Without eviction the
    // error is that rounding carried through the network. With eviction it is larger: the kept
    // tokens are a discrete choice, and a perturbed score can swap a near-tie, which changes
    // later frames more than the rounding itself does.
    // int8 runs twice: with int8 compute (activations quantised per row; measured errors grow
    // by ~15%) and with weights dequantised to f32 panels (f32 compute). f16 computes in f32
    // (its bf16 compute is bounded in tests/compute_accuracy.rs).
    let bounds = [
        ("f16", TargetDtype::F16, Compute::F32, [(4e-3, 6e-4), (1e-1, 8e-3)]),
        ("int8", TargetDtype::I8, Compute::Int8, [(1e-1, 1.5e-2), (2.5e-1, 2e-2)]),
        ("int8", TargetDtype::I8, Compute::F32, [(1e-1, 1.5e-2), (2.5e-1, 2e-2)]),
    ];
    for (label, dtype, compute, per_stream) in bounds {
        let mode = if compute == Compute::Int8 { " (int8 compute)" } else { "" };
        let out = dir.join(format!("tiny_{label}.safetensors"));
        convert(&src, &out, dtype).unwrap();
        let ratio = std::fs::metadata(&out).unwrap().len() as f64 / src_bytes;
        // The tiny model is dominated by small f32 tensors (norms, biases, tokens), so its
        // ratios sit above the published model's 0.5x / ~0.25x.
        let expected = sizes.iter().find(|s| s.0 == label).unwrap().1;
        assert!((ratio - expected).abs() < 0.01, "{label}: size ratio {ratio:.3}, measured {expected}");
        let q = ModelFile::open(&out).unwrap();
        let streams = [("tiny_stream_full.safetensors", 1_000_000_000u64), ("tiny_stream_evict.safetensors", 1680)];
        for ((stream_file, total), (max_bound, mean_bound)) in streams.into_iter().zip(per_stream) {
            let reference = Tensors::load(&golden(stream_file));
            let a = stream(&f32_file, &reference, total, Compute::F32);
            let b = stream(&q, &reference, total, compute);
            for (i, name) in names.iter().enumerate() {
                let (max, mean) = if i < 4 { rel(&b.maps[i], &a.maps[i]) } else { rel(&b.pose, &a.pose) };
                eprintln!("{label}{mode} ({ratio:.3}x size) {stream_file} {name}: max {max:.2e} mean {mean:.2e}");
                assert!(max < max_bound && mean < mean_bound, "{label} on {stream_file}, {name}: max {max:.3e} (bound {max_bound:.0e}), mean {mean:.3e} (bound {mean_bound:.0e})");
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
