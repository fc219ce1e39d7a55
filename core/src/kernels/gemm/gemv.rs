//! Products with a handful of rows (the camera head's single token): `y = x · Wᵀ + b` as dot
//! products straight from the weights, without packing them.
//!
//! Why a separate path: the packed GEMM converts every weight panel into scratch and reads it
//! back, so with one row it moves each weight three times for one multiply-add; here each
//! weight row is read once, from where it lies, and reused by the (at most [`MAX_ROWS`]) rows.
//! f16 and int8 rows are widened as they are read, to the values the packed GEMM would widen
//! them to (f16 exactly, int8 as `q · scale`), so both paths multiply the same weights.
//! The same Rust is compiled per ISA (the compiler vectorises the lane-wise accumulators).

use super::GemmPath;
use crate::kernels::epilogue::Epilogue;
use crate::parallel::{Parallel, SharedMut};
use crate::kernels::attention::f16_bits_to_f32;
use crate::weights::{Matrix, WeightData};
use half::f16;

/// Largest row count sent here; above it packing pays for itself.
pub(super) const MAX_ROWS: usize = 4;

/// Accumulator lanes per dot product: two AVX-512 registers, four AVX2 ones.
const LANES: usize = 32;

/// Whether [`gemv`] handles this product (row-major weights and few rows).
pub(super) fn applies(m: usize, w: &Matrix<'_>, taps: usize) -> bool {
    m <= MAX_ROWS && taps == 1 && !w.k_major
}

/// One weight row as stored.
#[derive(Clone, Copy)]
enum Row<'a> {
    F32(&'a [f32]),
    F16(&'a [f16]),
    /// The values and the row's scale.
    I8(&'a [i8], f32),
}

impl<'a> Row<'a> {
    fn of(w: &Matrix<'a>, j: usize) -> Row<'a> {
        let k = w.cols;
        match w.data {
            WeightData::F32(d) => Row::F32(&d[j * k..(j + 1) * k]),
            WeightData::F16(d) => Row::F16(&d[j * k..(j + 1) * k]),
            WeightData::I8 { q, scale } => Row::I8(&q[j * k..(j + 1) * k], scale[j]),
        }
    }
}

/// `y[r * ldy + j] = ep(a[r * k ..][..k] · w[j] + bias[j])` for `r < m`, `j < w.rows`, the
/// outputs split over the executor. `a` holds the `m` rows densely; shapes were checked by
/// `matmul_impl` (weights, bias, output, epilogue).
#[allow(clippy::too_many_arguments)]
pub(super) fn gemv(
    path: GemmPath,
    par: &dyn Parallel,
    a: &[f32],
    m: usize,
    w: &Matrix<'_>,
    bias: Option<&[f32]>,
    ep: &Epilogue<'_>,
    y: &mut [f32],
    ldy: usize,
) {
    let (n, k) = (w.rows, w.cols);
    // A pool wake-up costs about as much as 2^16 multiply-adds.
    let tasks = if m * n * k < 1 << 17 { 1 } else { par.threads().clamp(1, n) };
    let out = SharedMut::new(y);
    par.run(tasks, &|t| {
        let cols = crate::parallel::split_range(n, tasks, t);
        for r in 0..m {
            // SAFETY: row r, columns `cols` are inside the checked output and only this task
            // writes them.
            let yr = unsafe { out.slice(r * ldy + cols.start..r * ldy + cols.end) };
            let ar = &a[r * k..(r + 1) * k];
            for (j, yv) in cols.clone().zip(yr.iter_mut()) {
                *yv = dot(path, ar, Row::of(w, j)) + bias.map_or(0.0, |b| b[j]);
            }
            // SAFETY: the epilogue was validated for the whole output; the segment is this
            // task's alone.
            unsafe { ep.apply_segment(r, cols.start, yr) };
        }
    });
}

fn dot(path: GemmPath, a: &[f32], w: Row<'_>) -> f32 {
    #[cfg(target_arch = "x86_64")]
    match path {
        // SAFETY: `matmul_impl` checked that the CPU has the path's features.
        GemmPath::Avx512 => return unsafe { dot_avx512(a, w) },
        // SAFETY: as above.
        GemmPath::Avx2 => return unsafe { dot_avx2(a, w) },
        _ => {}
    }
    let _ = path;
    dot_lanes(a, w)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn dot_avx512(a: &[f32], w: Row<'_>) -> f32 {
    dot_lanes(a, w)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_avx2(a: &[f32], w: Row<'_>) -> f32 {
    dot_lanes(a, w)
}

/// `Σ a[i]·w[i]` of a row as stored (see the module doc for the widening).
#[inline(always)]
fn dot_lanes(a: &[f32], w: Row<'_>) -> f32 {
    match w {
        Row::F32(w) => lanes(a, w, |v| v),
        Row::F16(w) => lanes(a, w, |v| f16_bits_to_f32(v.to_bits())),
        Row::I8(q, scale) => lanes(a, q, |v| v as f32 * scale),
    }
}

/// `Σ a[i]·widen(w[i])` over `LANES` independent partial sums (vectorisable, no serial add
/// chain).
#[inline(always)]
fn lanes<W: Copy>(a: &[f32], w: &[W], widen: impl Fn(W) -> f32) -> f32 {
    let mut acc = [0.0f32; LANES];
    let (ac, at) = a.as_chunks::<LANES>();
    let (wc, wt) = w.as_chunks::<LANES>();
    for (x, y) in ac.iter().zip(wc) {
        for i in 0..LANES {
            acc[i] += x[i] * widen(y[i]);
        }
    }
    for (i, (x, y)) in at.iter().zip(wt).enumerate() {
        acc[i] += x * widen(*y);
    }
    // Pairwise reduction of the lanes.
    let mut width = LANES / 2;
    while width > 0 {
        for i in 0..width {
            acc[i] += acc[i + width];
        }
        width /= 2;
    }
    acc[0]
}
