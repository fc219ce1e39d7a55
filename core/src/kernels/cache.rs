//! Cache hints for the drivers: prefetches, which never fault and change no result.

/// f32 per cache line (64 bytes on every target this runs on; only a prefetch stride).
pub(crate) const LINE_F32: usize = 16;

/// Asks for the line holding `p` in L1 in a writable state (x86 `prefetchw`, aarch64
/// `prfm pstl1keep`), so that a store there later does not wait for the line to arrive.
/// `p` may be any address: it is never dereferenced.
#[inline(always)]
pub(crate) fn prefetch_write<T>(p: *const T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: PREFETCHW never faults; a CPU without PRFCHW executes it as a NOP.
    unsafe {
        use core::arch::x86_64::{_mm_prefetch, _MM_HINT_ET0};
        _mm_prefetch::<_MM_HINT_ET0>(p.cast())
    }
    #[cfg(target_arch = "aarch64")]
    // SAFETY: PRFM is a hint and never faults.
    unsafe {
        core::arch::asm!("prfm pstl1keep, [{0}]", in(reg) p, options(nostack, readonly, preserves_flags))
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    let _ = p;
}

/// [`prefetch_write`] on every line of `len` elements from `p` (none when `len` is 0).
#[inline(always)]
pub(crate) fn prefetch_write_range(p: *const f32, len: usize) {
    if len == 0 {
        return;
    }
    let mut i = 0;
    while i < len {
        prefetch_write(p.wrapping_add(i));
        i += LINE_F32;
    }
    // The last element's line, when `p` is not line-aligned.
    prefetch_write(p.wrapping_add(len - 1));
}
