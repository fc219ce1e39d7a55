//! A `#![no_std]` staticlib that links the core with default features off. If anything in the
//! core's dependency graph pulled in std, this crate's `#[panic_handler]` would clash with
//! std's (`duplicate lang item panic_impl`) and the build would fail.
#![no_std]

use ivggt_core::kv::arena::aggregator_capacity;
use ivggt_core::kv::{kv_arena_bytes, KvArena, KvDtype};
use ivggt_core::model::stream::{stream_sizes, StreamOptions, StreamSizes};
use ivggt_core::{Error, ModelConfig};

/// The published model's KV arena at the default budget for a 518x392 frame, sized at compile time.
pub const PUBLISHED_ARENA_BYTES: u64 =
    kv_arena_bytes(&ModelConfig::PUBLISHED, 1_200_000, ModelConfig::PUBLISHED.frame_tokens(392, 518), KvDtype::F16);
const _: () = assert!(PUBLISHED_ARENA_BYTES < 6 * 1024 * 1024 * 1024);
// Above 4 GiB, and exactly the formula's value: on a 32-bit target (thumbv7em) a size
// computed in usize would have wrapped. 18,791 pages of 256 KiB, their u32 tables, slack.
const _: () = assert!(PUBLISHED_ARENA_BYTES > u32::MAX as u64);
const _: () = assert!(PUBLISHED_ARENA_BYTES == 18_791 * 262_144 + 18_791 * 4 * 25 + 64);

/// The published stream's sizes for one thread at upstream's defaults, evaluated at compile time.
pub const PUBLISHED_SIZES: StreamSizes =
    stream_sizes(&ModelConfig::PUBLISHED, 392, 518, 1, &StreamOptions::DEFAULT);
const _: () = assert!(PUBLISHED_SIZES.kv_arena_bytes == PUBLISHED_ARENA_BYTES);
// Where the arena cannot be addressed, the workspace is reported as impossible, not truncated;
// elsewhere it is an ordinary size.
const _: () = assert!(
    (PUBLISHED_ARENA_BYTES > isize::MAX as u64) == (PUBLISHED_SIZES.workspace_f32 == usize::MAX)
);

/// Tries to carve the published arena out of a caller's region: on a 32-bit target this is
/// `TooLarge` whatever the region (returns 1), never a wrapped, too-small arena.
///
/// # Safety
/// `region` is null or points to `len` writable bytes that nothing else uses during the call.
#[no_mangle]
pub unsafe extern "C" fn ivggt_probe_published_arena(region: *mut u8, len: usize) -> u32 {
    if region.is_null() {
        return 3;
    }
    // SAFETY: the caller's contract above.
    let region = unsafe { core::slice::from_raw_parts_mut(region, len) };
    let cap = aggregator_capacity(24, 1_200_000, ModelConfig::PUBLISHED.frame_tokens(392, 518));
    match KvArena::new(region, 24, 16, 64, cap, KvDtype::F16) {
        Ok(_) => 0,
        Err(Error::TooLarge { .. }) => 1,
        Err(_) => 2,
    }
}

/// Calls into the core: the budget split for all-zero scores, exported for C.
#[no_mangle]
pub extern "C" fn ivggt_probe_budget(total: u64) -> u64 {
    let mut out = [0u64; 24];
    ivggt_core::kv::layer_budgets(&[0.0; 24], total, 0.5, &mut out);
    out[0]
}

#[cfg(not(test))]
#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    loop {}
}
