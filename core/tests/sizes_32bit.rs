//! Sizes that exceed 4 GiB for the published model are computed in u64 and converted with a
//! check, so a 32-bit target (thumbv7em, armv7) gets `TooLarge`, never a silently wrapped size.
//! These run on any host; the probe asserts the same published size at compile time on
//! thumbv7em-none-eabihf.

use ivggt_core::error::to_usize;
use ivggt_core::kv::arena::{aggregator_capacity, arena_bytes, camera_arena_bytes, pool_pages};
use ivggt_core::kv::{kv_arena_bytes, KvArena, KvDtype, PAGE_TOKENS};
use ivggt_core::model::{stream_sizes, Stream, StreamOptions};
use ivggt_core::{Error, ModelConfig};

const GIB4: u64 = 1 << 32;

/// The published KV arena, worked out by hand: 518x392 frames are 28x37 patches + 5 special
/// tokens = 1041; capacity = 1.2M budget + one frame in flight; pages of 64 tokens, plus one
/// partly empty page per layer; each page holds K and V of 1024 f16 for 64 tokens (256 KiB);
/// u32 page tables for 24 layers + the free list; 64 bytes of alignment slack.
const PUBLISHED_F16: u64 = 18_791 * 262_144 + 18_791 * 4 * 25 + 64;

#[test]
fn published_arena_is_above_4_gib_and_exact() {
    let cfg = ModelConfig::PUBLISHED;
    let p = cfg.frame_tokens(392, 518);
    assert_eq!(p, 1041);
    assert_eq!(aggregator_capacity(24, 1_200_000, p), 1_201_041);
    assert_eq!(pool_pages(24, 1_201_041), 18_791);
    let f16 = kv_arena_bytes(&cfg, 1_200_000, p, KvDtype::F16);
    assert_eq!(f16, PUBLISHED_F16);
    assert!(f16 > GIB4, "{f16}");
    // f32 doubles the page data only.
    let f32 = kv_arena_bytes(&cfg, 1_200_000, p, KvDtype::F32);
    assert_eq!(f32, 2 * 18_791 * 262_144 + 18_791 * 4 * 25 + 64);
    // What a 32-bit usize would have made of them: the check refuses, a cast wraps.
    assert!(u32::try_from(f16).is_err());
    assert_eq!(f16 as u32 as u64, f16 - GIB4);
}

#[test]
fn stream_sizes_agree_with_the_arena_formula() {
    let cfg = ModelConfig::PUBLISHED;
    let s = stream_sizes(&cfg, 392, 518, 1, &StreamOptions::DEFAULT);
    assert_eq!(s.kv_arena_bytes, PUBLISHED_F16);
    assert_eq!(s.kv_capacity_tokens, 1_201_041);
    assert_eq!(s.camera_arena_bytes, camera_arena_bytes(&cfg, 512, KvDtype::F16));
    if cfg!(target_pointer_width = "64") {
        // An ordinary, allocatable workspace on 64-bit targets.
        assert!(s.workspace_f32 > 0 && s.workspace_f32 < 1 << 32, "{}", s.workspace_f32);
    } else {
        // The arena cannot exist in a 32-bit address space: no workspace size is reported.
        assert_eq!(s.workspace_f32, usize::MAX);
    }
}

#[test]
fn to_usize_refuses_what_the_target_cannot_address() {
    #[cfg(target_pointer_width = "32")]
    assert_eq!(to_usize(PUBLISHED_F16, "KV arena"), Err(Error::TooLarge { what: "KV arena" }));
    #[cfg(target_pointer_width = "64")]
    assert_eq!(to_usize(PUBLISHED_F16, "KV arena"), Ok(PUBLISHED_F16 as usize));
    assert_eq!(to_usize(u32::MAX as u64, "x"), Ok(u32::MAX as usize));
    #[cfg(target_pointer_width = "64")]
    assert_eq!(to_usize(u64::MAX, "x"), Ok(usize::MAX));
}

#[test]
fn absurd_budgets_saturate_instead_of_wrapping() {
    let cfg = ModelConfig::PUBLISHED;
    // A wrapped product would be some small number of bytes; saturation says "no region".
    assert_eq!(arena_bytes(24, 16, 64, u64::MAX, KvDtype::F16), u64::MAX);
    assert_eq!(arena_bytes(24, 16, 64, u64::MAX / 64, KvDtype::F32), u64::MAX);
    assert_eq!(arena_bytes(24, 16, 64, u64::MAX / 64, KvDtype::I8), u64::MAX);
    assert_eq!(arena_bytes(24, usize::MAX, 64, 1000, KvDtype::I8), u64::MAX);
    assert_eq!(aggregator_capacity(24, u64::MAX, 1041), u64::MAX);
    assert_eq!(camera_arena_bytes(&cfg, u64::MAX, KvDtype::F16), u64::MAX);

    let huge = StreamOptions { total_budget: u64::MAX, ..StreamOptions::DEFAULT };
    let s = stream_sizes(&cfg, 392, 518, 2, &huge);
    assert_eq!(s.kv_arena_bytes, u64::MAX);
    assert_eq!(s.workspace_f32, usize::MAX);

    let cam = StreamOptions { camera_budget: u64::MAX, ..StreamOptions::DEFAULT };
    let s = stream_sizes(&cfg, 392, 518, 1, &cam);
    assert_eq!(s.camera_arena_bytes, u64::MAX);
    assert_eq!(s.workspace_f32, usize::MAX);

    // An endless-looking frame bound must not overflow the by-frames capacity.
    let frames = StreamOptions { max_frames: Some(u64::MAX), ..StreamOptions::DEFAULT };
    let s = stream_sizes(&cfg, 392, 518, 1, &frames);
    assert_eq!(s.kv_capacity_tokens, 1_201_041);
    assert!(!s.bounded_by_frames);
    assert_eq!(s.kv_arena_bytes, PUBLISHED_F16);
}

#[test]
fn streams_beyond_the_address_space_are_too_large() {
    let cfg = ModelConfig::TINY;
    let (mut kv, mut cam) = ([0u8; 256], [0u8; 256]);
    let huge = StreamOptions { total_budget: u64::MAX, ..StreamOptions::DEFAULT };
    let e = Stream::new(&cfg, 28, 28, &huge, &mut kv, &mut cam).err();
    assert!(matches!(e, Some(Error::TooLarge { .. })), "{e:?}");
}

#[test]
fn arena_refuses_oversized_geometry_without_panicking() {
    let mut region = [0u8; 1024];
    // heads * head_dim wraps a usize (on 64-bit as on 32-bit); the width is checked in u64.
    let e = KvArena::new(&mut region, 2, usize::MAX / 2, 4, 64, KvDtype::F16).err();
    assert!(matches!(e, Some(Error::TooLarge { .. })), "{e:?}");
    // A capacity whose arena exceeds the address space.
    let e = KvArena::new(&mut region, 2, 4, 8, u64::MAX, KvDtype::F32).err();
    assert!(matches!(e, Some(Error::TooLarge { .. })), "{e:?}");
    // An ordinary one that is merely short of bytes is BufferTooSmall, as before.
    let e = KvArena::new(&mut region, 2, 4, 8, 10 * PAGE_TOKENS as u64, KvDtype::F32).err();
    assert!(matches!(e, Some(Error::BufferTooSmall { .. })), "{e:?}");
}

#[test]
fn tiny_stream_capacity_in_u64() {
    let cfg = ModelConfig::TINY;
    let opts = StreamOptions { total_budget: 4_000, ..StreamOptions::DEFAULT };
    let s = stream_sizes(&cfg, 28, 28, 1, &opts);
    let mut kv = vec![0u8; s.kv_arena_bytes as usize];
    let mut cam = vec![0u8; s.camera_arena_bytes as usize];
    let st = Stream::new(&cfg, 28, 28, &opts, &mut kv, &mut cam).unwrap();
    let (_, pages) = st.kv_pages();
    assert_eq!(st.kv_capacity_tokens(), pages as u64 * PAGE_TOKENS as u64);
    assert!(st.kv_capacity_tokens() >= s.kv_capacity_tokens);
}
