//! The portable path: plain Rust that the compiler vectorises at the target's baseline
//! (SSE2 on x86_64). Always compiled, so every target has a tested fallback.

use super::{pack_w_generic, Kernels, Store, ASTRIDE};
use crate::weights::Matrix;

pub(super) const MR: usize = 4;
pub(super) const NR: usize = 16;

pub(super) struct Scalar;

impl Kernels for Scalar {
    const MR: usize = MR;
    const NR: usize = NR;
    unsafe fn tile(
        m: usize,
        kc: usize,
        a: *const f32,
        w: *const f32,
        c: *mut f32,
        ldc: usize,
        st: Store,
    ) {
        // SAFETY: forwarded contract of `Kernels::tile`.
        unsafe {
            match m {
                1 => kernel::<1>(kc, a, w, c, ldc, st),
                2 => kernel::<2>(kc, a, w, c, ldc, st),
                3 => kernel::<3>(kc, a, w, c, ldc, st),
                _ => kernel::<4>(kc, a, w, c, ldc, st),
            }
        }
    }
    unsafe fn pack_w(w: &Matrix<'_>, n0: usize, nr: usize, k0: usize, kc: usize, dst: &mut [f32]) {
        pack_w_generic::<NR>(w, n0, nr, k0, kc, dst)
    }
}

/// # Safety
/// See [`Kernels::tile`] with `m = M`.
unsafe fn kernel<const M: usize>(
    kc: usize,
    a: *const f32,
    w: *const f32,
    c: *mut f32,
    ldc: usize,
    st: Store,
) {
    // SAFETY: the caller guarantees `a` holds M rows of kc (stride ASTRIDE) and `w` kc x NR.
    let (a, w) = unsafe {
        (
            core::slice::from_raw_parts(a, (M - 1) * ASTRIDE + kc),
            core::slice::from_raw_parts(w, kc * NR),
        )
    };
    let mut acc = [[0.0f32; NR]; M];
    for (k, wk) in w.chunks_exact(NR).enumerate() {
        for i in 0..M {
            let av = a[i * ASTRIDE + k];
            for j in 0..NR {
                acc[i][j] += av * wk[j];
            }
        }
    }
    for (i, row) in acc.iter().enumerate() {
        // SAFETY: the caller guarantees M rows of NR writable outputs at stride ldc.
        let out = unsafe { core::slice::from_raw_parts_mut(c.add(i * ldc), NR) };
        match st {
            Store::Set => out.copy_from_slice(row),
            Store::Add => out.iter_mut().zip(row).for_each(|(o, v)| *o += v),
            Store::Bias(b) => {
                // SAFETY: a Bias store points at NR bias values.
                let b = unsafe { core::slice::from_raw_parts(b, NR) };
                out.iter_mut()
                    .zip(row)
                    .zip(b)
                    .for_each(|((o, v), b)| *o = v + b);
            }
        }
    }
}
