//! aarch64 NEON kernel: 8 x 12 tile (24 q-register accumulators, 3 weight vectors, one
//! broadcast A value), NEON being part of the aarch64 baseline. Weights are packed by the
//! portable code (f16 widened through `half`).

use super::{pack_w_generic, Kernels, Store, ASTRIDE};
use crate::weights::Matrix;
use core::arch::aarch64::*;

pub(super) struct Neon;

const NR: usize = 12;

impl Kernels for Neon {
    const MR: usize = 8;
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
        macro_rules! go {
            ($($m:literal)*) => {
                match m {
                    // SAFETY: forwarded `Kernels::tile` contract.
                    $($m => unsafe { kneon::<$m>(kc, a, w, c, ldc, st) },)*
                    _ => {}
                }
            };
        }
        go!(1 2 3 4 5 6 7 8)
    }
    unsafe fn pack_w(w: &Matrix<'_>, n0: usize, nr: usize, k0: usize, kc: usize, dst: &mut [f32]) {
        pack_w_generic::<NR>(w, n0, nr, k0, kc, dst)
    }
}

/// # Safety
/// [`Kernels::tile`] with `m = M`.
#[target_feature(enable = "neon")]
unsafe fn kneon<const M: usize>(
    kc: usize,
    a: *const f32,
    w: *const f32,
    c: *mut f32,
    ldc: usize,
    st: Store,
) {
    let mut acc = [[vdupq_n_f32(0.0); 3]; M];
    let (mut a, mut w) = (a, w);
    for _ in 0..kc {
        // SAFETY: `w` holds kc rows of 12, `a` M rows of kc at stride ASTRIDE.
        unsafe {
            let w0 = vld1q_f32(w);
            let w1 = vld1q_f32(w.add(4));
            let w2 = vld1q_f32(w.add(8));
            for (i, ai) in acc.iter_mut().enumerate() {
                let av = vld1q_dup_f32(a.add(i * ASTRIDE));
                ai[0] = vfmaq_f32(ai[0], av, w0);
                ai[1] = vfmaq_f32(ai[1], av, w1);
                ai[2] = vfmaq_f32(ai[2], av, w2);
            }
            a = a.add(1);
            w = w.add(NR);
        }
    }
    for (i, ai) in acc.iter().enumerate() {
        for (q, v) in ai.iter().enumerate() {
            // SAFETY: row i of the tile holds 12 writable values; a Bias store points at 12.
            unsafe {
                let p = c.add(i * ldc + 4 * q);
                let r = match st {
                    Store::Set => *v,
                    Store::Add => vaddq_f32(*v, vld1q_f32(p)),
                    Store::Bias(b) => vaddq_f32(*v, vld1q_f32(b.add(4 * q))),
                };
                vst1q_f32(p, r);
            }
        }
    }
}
