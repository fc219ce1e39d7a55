//! The tiny golden model streaming on bare-metal aarch64 (QEMU `virt`): no OS, no allocator.
//!
//! `boot` brings the CPU from reset to [`main`]; `embedded` is what the image carries (an f16
//! or int8 model file, the first frames of the golden eviction stream and upstream's outputs
//! for them); `memory_map` sizes every buffer at compile time; `parity` is the check. Output
//! and the exit status go through semihosting: the exit status is 0 only if every frame's
//! outputs are within the model file's tolerance of upstream's, and the budgets and cache
//! lengths are upstream's exactly on the frames where no eviction score can move them.
#![no_std]
#![no_main]

mod boot;
mod embedded;
mod memory_map;
mod parity;

use embedded::{values, EmbeddedModel, FRAMES, H, W, WEIGHTS};
use ivggt_core::model::{FrameOutputs, Stream, StreamVggt, POSE_DIM};
use ivggt_core::Sequential;
use memory_map as mm;
use parity::{bounds, rel, Rel};
use semihosting::{eprintln, println};

/// Exit statuses: parity failed, the core refused (an `Error`), boot-time problems (3, boot.rs).
const EXIT_PARITY: i32 = 1;
const EXIT_ERROR: i32 = 2;

/// The outputs compared, in the order of each frame's line.
const NAMES: [&str; 7] = ["depth", "depth_conf", "points", "points_conf", "pose", "extrinsic", "intrinsic"];

/// Frames whose budgets and cache lengths cannot depend on an eviction score (see below).
const SCORE_FREE_FRAMES: usize = 3;

fn fail(what: &str, e: ivggt_core::Error) -> ! {
    eprintln!("bare metal: error: {what}: {e}");
    semihosting::process::exit(EXIT_ERROR)
}

/// Whether `ours` is exactly `theirs`, element for element.
fn same(ours: impl ExactSizeIterator<Item = u64>, theirs: &[u32]) -> bool {
    ours.len() == theirs.len() && ours.zip(theirs).all(|(a, b)| a == u64::from(*b))
}

/// Frame `f`'s `len` values of a per-frame table (empty if the table is short, which then fails).
fn frame_u32(v: &'static [u32], f: usize, len: usize) -> &'static [u32] {
    v.get(f * len..(f + 1) * len).unwrap_or(&[])
}

fn kib(bytes: usize) -> f64 {
    bytes as f64 / 1024.0
}

/// Called by `boot` with the FPU on, the MMU on, `.bss` zeroed and the stack set.
extern "C" fn main() -> ! {
    let cfg = mm::CONFIG;
    println!(
        "ivggt bare metal: tiny model ({WEIGHTS} weights), {FRAMES} frames of {H}x{W}, budget {}, f16 KV, {} GEMM",
        embedded::BUDGET,
        ivggt_core::kernels::gemm::GemmPath::best().name()
    );
    if embedded::MISMATCH {
        println!("self-test image: each frame is compared with the NEXT frame's reference, so parity must fail");
    }
    println!(
        "memory map (KiB): model file {:.0}, golden frames and outputs {:.0}, workspace {:.0}, KV arena {:.0}, \
         camera arena {:.0}, outputs {:.0}, stacks {:.0}; total {:.0} of {:.0}",
        kib(embedded::MODEL_BYTES),
        kib(mm::EMBEDDED_BYTES - embedded::MODEL_BYTES),
        kib(4 * mm::WORKSPACE_F32),
        kib(mm::KV_BYTES),
        kib(mm::CAMERA_BYTES),
        kib(4 * mm::OUTPUT_F32),
        kib(boot::STACK_BYTES + boot::EXCEPTION_STACK_BYTES),
        kib(mm::TOTAL),
        kib(mm::LIMIT),
    );
    let [(n0, p0), (n1, p1), (n2, p2), (n3, p3)] = mm::PHASES;
    println!(
        "workspace phases, sharing one region (KiB): {n0} {:.0}, {n1} {:.0}, {n2} {:.0}, {n3} {:.0}",
        kib(4 * p0),
        kib(4 * p1),
        kib(4 * p2),
        kib(4 * p3)
    );

    // Each region is taken once, here.
    let (ws, kv, cam, out) =
        (&mut mm::WORKSPACE.take().0, &mut mm::KV_ARENA.take().0, &mut mm::CAMERA_ARENA.take().0, &mut mm::OUTPUTS.take().0);

    let t0 = boot::micros();
    let model = StreamVggt::load(cfg, &EmbeddedModel).unwrap_or_else(|e| fail("loading the embedded model", e));
    let mut stream = Stream::new(&cfg, H, W, &mm::OPTIONS, kv, cam).unwrap_or_else(|e| fail("creating the stream", e));
    println!(
        "model bound: {} parameters, {:.0} KiB of weights (the model struct: {:.0} KiB), in {} ms; stack used by loading {:.1} KiB",
        model.parameter_count(),
        kib(model.weight_bytes() as usize),
        kib(core::mem::size_of::<StreamVggt>()),
        (boot::micros() - t0) / 1000,
        kib(boot::stack_high_water()),
    );

    let load_stack = boot::stack_high_water();
    boot::repaint_stack();

    let (images, depth, depth_conf, points, points_conf) = (
        values::<f32>(&embedded::IMAGES.0),
        values::<f32>(&embedded::DEPTH.0),
        values::<f32>(&embedded::DEPTH_CONF.0),
        values::<f32>(&embedded::WORLD_POINTS.0),
        values::<f32>(&embedded::WORLD_POINTS_CONF.0),
    );
    let (pose, extrinsic, intrinsic) =
        (values::<f32>(&embedded::POSE_ENC.0), values::<f32>(&embedded::EXTRINSIC.0), values::<f32>(&embedded::INTRINSIC.0));
    let (budgets, cache_len, cam_cache_len) =
        (values::<u32>(&embedded::BUDGETS.0), values::<u32>(&embedded::CACHE_LEN.0), values::<u32>(&embedded::CAM_CACHE_LEN.0));

    let n = mm::PIXELS;
    let (tol_max, tol_mean) = bounds(WEIGHTS);
    let (depth_len, cam_len) = (cfg.depth, cfg.camera_trunk_depth);
    let mut stream_rel = [Rel::default(); 7];
    let mut ok = true;
    for f in 0..FRAMES {
        let (d, rest) = out.split_at_mut(n);
        let (dc, rest) = rest.split_at_mut(n);
        let (p, pc) = rest.split_at_mut(3 * n);
        let image = images.get(f * 3 * n..(f + 1) * 3 * n).unwrap_or(&[]);
        let t = boot::micros();
        let info = model
            .forward_frame(&Sequential, &mut stream, image, &mut ws[..], FrameOutputs { depth: d, depth_conf: dc, points: p, points_conf: pc })
            .unwrap_or_else(|e| fail("running a frame", e));
        let ms = (boot::micros() - t) / 1000;

        let frame = |v: &'static [f32], len: usize| v.get(f * len..(f + 1) * len).unwrap_or(&[]);
        let outputs: [(&str, Rel); 7] = [
            (NAMES[0], rel(d, frame(depth, n))),
            (NAMES[1], rel(dc, frame(depth_conf, n))),
            (NAMES[2], rel(p, frame(points, 3 * n))),
            (NAMES[3], rel(pc, frame(points_conf, n))),
            (NAMES[4], rel(&info.pose_enc, frame(pose, POSE_DIM))),
            (NAMES[5], rel(info.extrinsic.as_flattened(), frame(extrinsic, 12))),
            (NAMES[6], rel(info.intrinsic.as_flattened(), frame(intrinsic, 9))),
        ];
        // Budgets and cache lengths are integers. Up to frame 2 they do not depend on any
        // eviction score (the first eviction is in frame 2; its scores set frame 3's
        // budgets), so there they must be upstream's exactly; later, weight rounding may move
        // a floored budget by a token, and they are reported.
        let counts_same = same(stream.budgets().iter().copied(), frame_u32(budgets, f, depth_len))
            && same((0..depth_len).map(|l| stream.cache_len(l) as u64), frame_u32(cache_len, f, depth_len))
            && same((0..cam_len).map(|b| stream.camera_cache_len(b) as u64), frame_u32(cam_cache_len, f, cam_len));
        let counts_required = f < SCORE_FREE_FRAMES;
        let frame_ok = (counts_same || !counts_required) && outputs.iter().all(|(_, r)| r.max < tol_max);
        ok &= frame_ok;
        for (acc, (_, r)) in stream_rel.iter_mut().zip(&outputs) {
            acc.merge(r);
        }
        let [o0, o1, o2, o3, o4, o5, o6] = outputs.map(|(_, r)| r.max);
        println!(
            "frame {f}: max rel error depth {o0:.1e} depth_conf {o1:.1e} points {o2:.1e} points_conf {o3:.1e} \
             pose {o4:.1e} extrinsic {o5:.1e} intrinsic {o6:.1e}; budgets and cache lengths {}; KV {} tokens; {} \
             ({ms} ms guest time)",
            match (counts_same, counts_required) {
                (true, _) => "as upstream",
                (false, true) => "DIFFER from upstream",
                (false, false) => "differ from upstream (after eviction: allowed)",
            },
            stream.kv_tokens(),
            if frame_ok { "ok" } else { "FAILED" },
        );
    }
    let mut worst = 0f64;
    for (name, r) in NAMES.iter().zip(&stream_rel) {
        let within = r.max < tol_max && r.mean() < tol_mean;
        ok &= within;
        worst = worst.max(r.max);
        println!("{name}: max {:.2e}, mean {:.2e} over {FRAMES} frames{}", r.max, r.mean(), if within { "" } else { ": FAILED" });
    }
    println!(
        "stack used: {:.1} KiB by loading, {:.1} KiB by the frames, of {:.0} KiB; KV tightened {} times; \
         tolerance max {tol_max:.1e}, mean {tol_mean:.1e} ({WEIGHTS} file)",
        kib(load_stack),
        kib(boot::stack_high_water()),
        kib(boot::STACK_BYTES),
        stream.tightened()
    );
    println!("bare metal: {FRAMES} frames, worst rel error {worst:.2e}");
    if !ok {
        eprintln!("bare metal: parity FAILED");
        semihosting::process::exit(EXIT_PARITY)
    }
    semihosting::process::exit(0)
}
