//! Experimental int8 x int8 -> i32 GEMM with the aarch64 dot-product instructions (`SDOT`,
//! FEAT_DotProd: Cortex-A55/A75 and later), not used by the model; the ARM counterpart of the
//! x86 `matmul_i8_vnni`, with the same quantisation.
//!
//! Activations are quantised per row on the fly (symmetric, `s_r = max|x_r| / 127`, round to
//! nearest even); weights are the int8 [`WeightData::I8`] kind (per-output-row scales `sw`):
//! `y[r][n] = acc · (s_r · sw[n]) + b[n]` with `acc = Σ_k q_a[r][k] · q_w[n][k]` in i32. SDOT
//! multiplies signed by signed bytes, so no zero-point correction is needed (VNNI's is).
//!
//! The path is chosen at compile time: built with `dotprod` (`-C target-feature=+dotprod`, or a
//! `-C target-cpu` that has it) the SDOT kernel runs, else the portable loop. Both compute the
//! same i32 sums and the same f32 expression, so they agree bit for bit (the tests check that).
//! A binary built with `+dotprod` needs a CPU that has it, as with any compile-time feature.

use crate::error::{Error, Result};
use crate::parallel::{split_range, Parallel, SharedMut};
use crate::weights::{Matrix, WeightData};

/// Activation rows are padded to whole 16-byte SDOT operands.
const fn kpad(k: usize) -> usize {
    k.div_ceil(16) * 16
}

/// Largest `k` whose i32 sums cannot overflow: `k · 128 · 127 <= i32::MAX`.
pub const MAX_K: usize = 131_072;

/// Implementations of [`matmul_i8`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum I8Path {
    /// Plain Rust, any target.
    Portable,
    /// aarch64 `SDOT`, compiled in when the build enables `dotprod`.
    Sdot,
}

impl I8Path {
    pub const ALL: [I8Path; 2] = [I8Path::Portable, I8Path::Sdot];

    /// Whether this build has the path (a compile-time property: see the module docs).
    pub const fn is_available(self) -> bool {
        match self {
            I8Path::Portable => true,
            I8Path::Sdot => cfg!(all(target_arch = "aarch64", target_feature = "dotprod")),
        }
    }

    /// The fastest path of this build.
    pub const fn best() -> I8Path {
        if I8Path::Sdot.is_available() {
            I8Path::Sdot
        } else {
            I8Path::Portable
        }
    }
}

/// Scratch (f32 elements) for [`matmul_i8`]: the quantised rows (`m x kpad(k)` bytes) and their
/// scales.
pub const fn i8_scratch_len(m: usize, k: usize) -> usize {
    (m * kpad(k)).div_ceil(4) + m
}

/// A row's scale and its inverse from its largest magnitude (NaNs ignored): `(amax / 127,
/// 127 / amax)`. A zero (or non-finite) row quantises to zeros rather than dividing by zero.
pub(crate) fn row_scales(amax: f32) -> (f32, f32) {
    if amax > 0.0 && amax.is_finite() {
        (amax / 127.0, 127.0 / amax)
    } else {
        (0.0, 0.0)
    }
}

/// Quantises one row into `dst` (`kpad(src.len())` bytes, zero-padded); returns its scale.
pub(crate) fn quantise_row(src: &[f32], dst: &mut [i8]) -> f32 {
    let amax = src.iter().fold(0.0f32, |m, x| m.max(x.abs()));
    let (scale, inv) = row_scales(amax);
    for (d, x) in dst.iter_mut().zip(src) {
        // Saturating float-to-int cast; NaN becomes 0.
        *d = (libm::rintf(x * inv) as i32).clamp(-127, 127) as i8;
    }
    dst[src.len()..].fill(0);
    scale
}

/// `y = quant(a) · Wᵀ + b` with int8 arithmetic (see the module docs) on `path`; `a` is `m`
/// dense f32 rows of `k`, `w` row-major int8 `n x k`, `y` rows at stride `ldy`. The rows are
/// split over `par`'s threads (each task quantises and computes its own rows).
#[allow(clippy::too_many_arguments)]
pub fn matmul_i8(
    path: I8Path,
    par: &dyn Parallel,
    a: &[f32],
    m: usize,
    k: usize,
    w: &Matrix<'_>,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    if !path.is_available() {
        return Err(Error::Config { what: "matmul_i8: this build lacks the path (SDOT needs +dotprod)" });
    }
    let (q, sw) = match w.data {
        WeightData::I8 { q, scale } if !w.k_major => (q, scale),
        _ => return Err(Error::BadInput { what: "matmul_i8: weights must be row-major int8" }),
    };
    let n = w.rows;
    let shapes_ok = w.cols == k
        && m.checked_mul(k).is_some_and(|l| a.len() >= l)
        && n.checked_mul(k).is_some_and(|l| q.len() >= l)
        && sw.len() >= n
        && bias.is_none_or(|b| b.len() >= n);
    if !shapes_ok {
        return Err(Error::BadInput { what: "matmul_i8: operand shapes differ" });
    }
    if k > MAX_K {
        return Err(Error::BadInput { what: "matmul_i8: k above MAX_K would overflow the i32 sums" });
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    let need_y = (m - 1).checked_mul(ldy).and_then(|v| v.checked_add(n));
    if ldy < n || need_y.is_none_or(|v| y.len() < v) {
        return Err(Error::BufferTooSmall {
            what: "matmul_i8 output",
            needed: need_y.map_or(u64::MAX, |v| v as u64),
            got: y.len() as u64,
        });
    }
    let need = i8_scratch_len(m, k);
    if scratch.len() < need {
        return Err(Error::BufferTooSmall { what: "matmul_i8 scratch", needed: need as u64, got: scratch.len() as u64 });
    }
    let kp = kpad(k);
    let (qa, sa) = scratch[..need].split_at_mut(need - m);
    let qa: &mut [i8] = &mut bytemuck::cast_slice_mut(qa)[..m * kp];
    let tasks = par.threads().clamp(1, m);
    let (qa, sa, ys) = (SharedMut::new(qa), SharedMut::new(sa), SharedMut::new(y));
    par.run(tasks, &|t| {
        let rows = split_range(m, tasks, t);
        if rows.is_empty() {
            return;
        }
        let (r0, mr) = (rows.start, rows.len());
        // SAFETY: task t alone owns rows `rows` of the quantised rows, their scales and `y`
        // (output rows are ldy >= n apart, so the ranges of two tasks never overlap; the
        // output length was checked above).
        let (qa, sa, y) =
            unsafe { (qa.slice(r0 * kp..rows.end * kp), sa.slice(rows.clone()), ys.slice(r0 * ldy..(rows.end - 1) * ldy + n)) };
        let a = &a[r0 * k..rows.end * k];
        for r in 0..mr {
            sa[r] = quantise_row(&a[r * k..(r + 1) * k], &mut qa[r * kp..(r + 1) * kp]);
        }
        rows_i8(path, qa, sa, mr, k, q, sw, n, bias, y, ldy);
    });
    Ok(())
}

/// `mr` quantised rows (`qa`, stride `kpad(k)`, scales `sa`) times the weights into `y`.
#[allow(clippy::too_many_arguments)]
fn rows_i8(
    path: I8Path,
    qa: &[i8],
    sa: &[f32],
    m: usize,
    k: usize,
    q: &[i8],
    sw: &[f32],
    n: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ldy: usize,
) {
    let kp = kpad(k);
    let store = |y: &mut [f32], r: usize, c: usize, acc: i32| {
        y[r * ldy + c] = acc as f32 * (sa[r] * sw[c]) + bias.map_or(0.0, |b| b[c]);
    };
    match path {
        I8Path::Portable => {
            for r in 0..m {
                let ar = &qa[r * kp..r * kp + k];
                for c in 0..n {
                    let acc = ar.iter().zip(&q[c * k..(c + 1) * k]).map(|(&x, &w)| x as i32 * w as i32).sum();
                    store(y, r, c, acc);
                }
            }
        }
        I8Path::Sdot => {
            #[cfg(all(target_arch = "aarch64", target_feature = "dotprod"))]
            sdot::run(qa, kp, m, k, q, n, &mut |r, c, acc| store(y, r, c, acc));
        }
    }
}

#[cfg(all(target_arch = "aarch64", target_feature = "dotprod"))]
mod sdot {
    use core::arch::aarch64::*;
    use core::arch::asm;

    /// `acc += Σ` of each 4-byte group of `a · b` (one SDOT: 16 multiply-adds). Inline asm:
    /// the `vdotq_s32` intrinsic is not stable Rust yet.
    #[inline(always)]
    fn dot(acc: int32x4_t, a: int8x16_t, b: int8x16_t) -> int32x4_t {
        let mut acc = acc;
        // SAFETY: a register-only instruction, present because the build enables dotprod.
        unsafe {
            asm!("sdot {acc:v}.4s, {a:v}.16b, {b:v}.16b", acc = inout(vreg) acc, a = in(vreg) a,
                 b = in(vreg) b, options(pure, nomem, nostack, preserves_flags));
        }
        acc
    }

    /// 16 weight bytes of row `c` at `k0`, zero-filled past `k` (weight rows are not padded).
    #[inline(always)]
    fn load_w(q: &[i8], k: usize, c: usize, k0: usize) -> int8x16_t {
        let row = &q[c * k..(c + 1) * k];
        let mut tail = [0i8; 16];
        let src = if k0 + 16 <= k {
            &row[k0..k0 + 16]
        } else {
            tail[..k - k0].copy_from_slice(&row[k0..]);
            &tail[..]
        };
        // SAFETY: `src` holds 16 bytes.
        unsafe { vld1q_s8(src.as_ptr()) }
    }

    /// Tiles of 4 rows x 4 outputs (16 accumulators, 4 + 4 loads per 16 k), then the edges one
    /// output at a time; `out(r, c, sum)` stores each result.
    pub(super) fn run(qa: &[i8], kp: usize, m: usize, k: usize, q: &[i8], n: usize, out: &mut dyn FnMut(usize, usize, i32)) {
        let (m4, n4) = (m / 4 * 4, n / 4 * 4);
        let ld_a = |r: usize, k0: usize| -> int8x16_t {
            let s = &qa[r * kp + k0..r * kp + k0 + 16];
            // SAFETY: `s` holds 16 bytes (rows are padded to kp, a multiple of 16).
            unsafe { vld1q_s8(s.as_ptr()) }
        };
        for r0 in (0..m4).step_by(4) {
            for c0 in (0..n4).step_by(4) {
                // SAFETY: plain NEON register set-up (baseline on aarch64).
                let mut acc = [[unsafe { vdupq_n_s32(0) }; 4]; 4];
                for k0 in (0..kp).step_by(16) {
                    let wv = [0, 1, 2, 3].map(|j| load_w(q, k, c0 + j, k0));
                    for (i, row) in acc.iter_mut().enumerate() {
                        let av = ld_a(r0 + i, k0);
                        for (j, a) in row.iter_mut().enumerate() {
                            *a = dot(*a, av, wv[j]);
                        }
                    }
                }
                for (i, row) in acc.iter().enumerate() {
                    for (j, a) in row.iter().enumerate() {
                        // SAFETY: NEON horizontal add (baseline).
                        out(r0 + i, c0 + j, unsafe { vaddvq_s32(*a) });
                    }
                }
            }
        }
        // Edges: the rows below the last full tile row, and the columns right of it.
        for r in 0..m {
            let c_start = if r < m4 { n4 } else { 0 };
            for c in c_start..n {
                // SAFETY: NEON (baseline).
                let mut acc = unsafe { vdupq_n_s32(0) };
                for k0 in (0..kp).step_by(16) {
                    acc = dot(acc, ld_a(r, k0), load_w(q, k, c, k0));
                }
                // SAFETY: NEON (baseline).
                out(r, c, unsafe { vaddvq_s32(acc) });
            }
        }
    }
}
