//! A `#![no_std]` staticlib that links the core with default features off. If anything in the
//! core's dependency graph pulled in std, this crate's `#[panic_handler]` would clash with
//! std's (`duplicate lang item panic_impl`) and the build would fail.
#![no_std]

use ivggt_core::kv::{kv_arena_bytes, KvDtype};
use ivggt_core::ModelConfig;

/// The published model's KV arena at the default budget for a 518x392 frame, sized at compile time.
pub const PUBLISHED_ARENA_BYTES: u64 =
    kv_arena_bytes(&ModelConfig::PUBLISHED, 1_200_000, ModelConfig::PUBLISHED.frame_tokens(392, 518), KvDtype::F16);
const _: () = assert!(PUBLISHED_ARENA_BYTES < 6 * 1024 * 1024 * 1024);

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
