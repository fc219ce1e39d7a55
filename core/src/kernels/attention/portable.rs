//! Portable instantiation: 16 lanes as a plain array, autovectorised by LLVM for the build
//! target's baseline (NEON on aarch64, SSE2 on x86-64).

use super::{chunk_each_tile, exp2_lane, Bufs, Chunk, Lanes, LANES};

/// Portable lanes: plain arrays; LLVM turns the per-lane loops into the target's vectors.
#[derive(Clone, Copy)]
struct Port([f32; LANES]);

#[inline(always)]
// Lane-indexed loops are what LLVM autovectorises here; iterator chains read no better.
#[allow(clippy::needless_range_loop)]
fn zip(a: Port, b: Port, f: impl Fn(f32, f32) -> f32) -> Port {
    let mut r = [0.0; LANES];
    for i in 0..LANES {
        r[i] = f(a.0[i], b.0[i]);
    }
    Port(r)
}

// SAFETY: uses no CPU extension beyond the build target's baseline.
#[allow(clippy::needless_range_loop)] // lane-indexed on purpose, as `zip` above
unsafe impl Lanes for Port {
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        // SAFETY: the caller guarantees LANES readable values.
        Port(unsafe { p.cast::<[f32; LANES]>().read_unaligned() })
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        // SAFETY: the caller guarantees LANES writable values.
        unsafe { p.cast::<[f32; LANES]>().write_unaligned(self.0) }
    }
    #[inline(always)]
    fn splat(x: f32) -> Self {
        Port([x; LANES])
    }
    #[inline(always)]
    fn mul_add(self, b: Self, c: Self) -> Self {
        let mut r = [0.0; LANES];
        for i in 0..LANES {
            r[i] = self.0[i] * b.0[i] + c.0[i];
        }
        Port(r)
    }
    #[inline(always)]
    fn mul(self, b: Self) -> Self {
        zip(self, b, |x, y| x * y)
    }
    #[inline(always)]
    fn add(self, b: Self) -> Self {
        zip(self, b, |x, y| x + y)
    }
    #[inline(always)]
    fn sub(self, b: Self) -> Self {
        zip(self, b, |x, y| x - y)
    }
    #[inline(always)]
    fn max(self, b: Self) -> Self {
        zip(self, b, |x, y| if x > y { x } else { y })
    }
    #[inline(always)]
    fn exp2(self) -> Self {
        let mut r = [0.0; LANES];
        for i in 0..LANES {
            r[i] = exp2_lane(self.0[i]);
        }
        Port(r)
    }
}

/// # Safety
/// See [`chunk_each_tile`].
pub(super) unsafe fn chunk_portable(b: &Bufs, tiles: usize, d: usize, c: Chunk) {
    // SAFETY: forwarded contract; Port needs no CPU extension.
    unsafe { chunk_each_tile::<Port, 4, 4>(b, tiles, d, c) }
}
