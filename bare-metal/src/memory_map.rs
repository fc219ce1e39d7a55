//! The whole memory map, known at compile time: the embedded model and golden data, the
//! per-frame workspace and both KV arenas as statics sized by the core's `const fn`s, and the
//! stack; their sum is asserted against [`LIMIT`] when the image is compiled.

use crate::boot::{EXCEPTION_STACK_BYTES, STACK_BYTES};
use crate::embedded::{self, Aligned};
use ivggt_core::kv::KvDtype;
use ivggt_core::model::{stream_sizes, StreamOptions, StreamSizes};
use ivggt_core::ModelConfig;
use static_cell::ConstStaticCell;

pub const CONFIG: ModelConfig = ModelConfig::TINY;

/// The golden budget, otherwise the defaults: f16 KV, the camera head's 512-token memory, and
/// an endless stream, so the arenas are sized for a stream that never ends, not for the
/// frames the image happens to carry.
pub const OPTIONS: StreamOptions = StreamOptions { total_budget: embedded::BUDGET, ..StreamOptions::DEFAULT };
const _: () = assert!(matches!(OPTIONS.kv_dtype, KvDtype::F16) && OPTIONS.max_frames.is_none());

/// What the core needs for this model, resolution and one thread.
pub const SIZES: StreamSizes = stream_sizes(&CONFIG, embedded::H, embedded::W, 1, &OPTIONS);
const _: () = assert!(SIZES.workspace_f32 != usize::MAX, "the stream does not fit this target's address space");

pub const WORKSPACE_F32: usize = SIZES.workspace_f32;
pub const KV_BYTES: usize = SIZES.kv_arena_bytes as usize;
pub const CAMERA_BYTES: usize = SIZES.camera_arena_bytes as usize;
const _: () = assert!(KV_BYTES as u64 == SIZES.kv_arena_bytes && CAMERA_BYTES as u64 == SIZES.camera_arena_bytes);

/// The workspace's phases, f32 elements: they take turns in one region after the tokens the
/// heads read, so the largest sets its size (`ivggt_core::model::workspace_len`).
pub const PHASES: [(&str, usize); 4] = {
    use ivggt_core::kv::arena::{pool_pages, PAGE_TOKENS};
    use ivggt_core::model::{aggregator, camera_head, dino, dpt_head};
    let (h, w) = (embedded::H, embedded::W);
    let layer_tokens = pool_pages(CONFIG.depth, SIZES.kv_capacity_tokens) as usize * PAGE_TOKENS;
    [
        ("dino", dino::scratch_len(&CONFIG, h, w, 1)),
        ("aggregator", aggregator::scratch_len(&CONFIG, h, w, 1, layer_tokens)),
        ("camera head", camera_head::scratch_len(&CONFIG, 1, OPTIONS.camera_budget as usize)),
        ("DPT heads", dpt_head::scratch_len(&CONFIG, h, w, 1)),
    ]
};

/// One frame's outputs: depth, depth confidence, world points (x3), point confidence.
pub const PIXELS: usize = embedded::H * embedded::W;
pub const OUTPUT_F32: usize = 6 * PIXELS;

/// Read-only data the image embeds (model file, frames, golden outputs).
pub const EMBEDDED_BYTES: usize = embedded::MODEL_BYTES
    + embedded::IMAGES.0.len()
    + embedded::DEPTH.0.len()
    + embedded::DEPTH_CONF.0.len()
    + embedded::WORLD_POINTS.0.len()
    + embedded::WORLD_POINTS_CONF.0.len()
    + embedded::POSE_ENC.0.len()
    + embedded::EXTRINSIC.0.len()
    + embedded::INTRINSIC.0.len()
    + embedded::BUDGETS.0.len()
    + embedded::CACHE_LEN.0.len()
    + embedded::CAM_CACHE_LEN.0.len();

/// Writable memory the program uses.
pub const RAM_BYTES: usize =
    4 * WORKSPACE_F32 + KV_BYTES + CAMERA_BYTES + 4 * OUTPUT_F32 + STACK_BYTES + EXCEPTION_STACK_BYTES;

pub const TOTAL: usize = EMBEDDED_BYTES + RAM_BYTES;

/// The budget for data and stacks: 16 MiB (the f16 image uses 10.8). link.x gives the linker
/// 24 MiB for code and data together, so code (about 0.3 MiB) has 8 MiB besides.
pub const LIMIT: usize = 16 << 20;
const _: () = assert!(TOTAL <= LIMIT, "the memory map exceeds LIMIT");

/// Zero-initialised, so all of these are `.bss` (no image bytes); each is handed out once, as
/// `&'static mut`, by `take` (a second `take` panics, so no two borrows can exist).
pub static WORKSPACE: ConstStaticCell<Aligned<[f32; WORKSPACE_F32]>> = ConstStaticCell::new(Aligned([0.0; WORKSPACE_F32]));
pub static KV_ARENA: ConstStaticCell<Aligned<[u8; KV_BYTES]>> = ConstStaticCell::new(Aligned([0; KV_BYTES]));
pub static CAMERA_ARENA: ConstStaticCell<Aligned<[u8; CAMERA_BYTES]>> = ConstStaticCell::new(Aligned([0; CAMERA_BYTES]));
pub static OUTPUTS: ConstStaticCell<Aligned<[f32; OUTPUT_F32]>> = ConstStaticCell::new(Aligned([0.0; OUTPUT_F32]));
