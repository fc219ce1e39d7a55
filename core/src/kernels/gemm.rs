//! Matrix multiply `y = x · Wᵀ + b`, the kernel that carries almost all of the model's FLOPs.
//!
//! The left operand comes from a [`RowSource`] (a dense matrix, or an im2col gather for the
//! convolutions, so no im2col buffer is ever materialised); the right operand is a weight
//! [`Matrix`] in f32, f16 or int8, dequantised into f32 panels while it is packed.
//!
//! Why hand-written: the crates that reach BLAS speed (gemm, matrixmultiply) allocate their
//! packing buffers and need std or alloc; the core takes all scratch from its caller.

use crate::error::{Error, Result};
use crate::parallel::{split_range, Parallel, SharedMut};
use crate::weights::{Matrix, WeightData};

/// Rows of the left operand, produced on demand.
pub trait RowSource: Sync {
    fn rows(&self) -> usize;
    fn cols(&self) -> usize;
    /// Writes elements `k0 .. k0 + dst.len()` of row `r` into `dst`.
    fn row_segment(&self, r: usize, k0: usize, dst: &mut [f32]);
}

/// A dense row-major matrix with a row stride.
#[derive(Clone, Copy)]
pub struct Dense<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    pub stride: usize,
}

impl<'a> Dense<'a> {
    pub fn new(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Dense { data, rows, cols, stride: cols }
    }
}

impl RowSource for Dense<'_> {
    fn rows(&self) -> usize {
        self.rows
    }
    fn cols(&self) -> usize {
        self.cols
    }
    fn row_segment(&self, r: usize, k0: usize, dst: &mut [f32]) {
        let s = r * self.stride + k0;
        dst.copy_from_slice(&self.data[s..s + dst.len()]);
    }
}

/// Depth of a packed block.
const KC: usize = 256;

/// Scratch (in f32 elements) that [`matmul`] needs for `threads` parallel tasks.
pub const fn gemm_scratch_len(threads: usize) -> usize {
    threads * (KC + KC)
}

/// `y[r * ldy + n] = sum_k a[r][k] * w[n][k] + bias[n]` for all rows `r` of `a`.
///
/// `y` must hold `(a.rows() - 1) * ldy + w.rows` elements; `scratch` at least
/// [`gemm_scratch_len`]`(par.threads())`.
pub fn matmul(
    par: &dyn Parallel,
    a: &dyn RowSource,
    w: &Matrix<'_>,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    let (m, k, n) = (a.rows(), a.cols(), w.rows);
    if w.cols != k {
        return Err(Error::BadInput { what: "matmul: inner dimensions differ" });
    }
    if ldy < n || (m > 0 && y.len() < (m - 1) * ldy + n) {
        return Err(Error::BufferTooSmall { what: "matmul output", needed: ((m.max(1) - 1) * ldy + n) as u64, got: y.len() as u64 });
    }
    if bias.is_some_and(|b| b.len() < n) {
        return Err(Error::BadInput { what: "matmul: bias shorter than output width" });
    }
    let tasks = par.threads().max(1).min(m.max(1));
    let need = gemm_scratch_len(tasks);
    if scratch.len() < need {
        return Err(Error::BufferTooSmall { what: "matmul scratch", needed: need as u64, got: scratch.len() as u64 });
    }
    let out = SharedMut::new(y);
    let scr = SharedMut::new(scratch);
    par.run(tasks, &|t| {
        let rows = split_range(m, tasks, t);
        if rows.is_empty() {
            return;
        }
        // SAFETY: task t owns its rows of y and its slice of scratch.
        let y = unsafe { out.slice(rows.start * ldy..(rows.end - 1) * ldy + n) };
        let s = unsafe { scr.slice(t * 2 * KC..(t + 1) * 2 * KC) };
        let (arow, wrow) = s.split_at_mut(KC);
        for (i, r) in rows.clone().enumerate() {
            let yr = &mut y[i * ldy..i * ldy + n];
            match bias {
                Some(b) => yr.copy_from_slice(&b[..n]),
                None => yr.fill(0.0),
            }
            let mut k0 = 0;
            while k0 < k {
                let kc = KC.min(k - k0);
                a.row_segment(r, k0, &mut arow[..kc]);
                for (j, yv) in yr.iter_mut().enumerate() {
                    weight_segment(w, j, k0, &mut wrow[..kc]);
                    let mut acc = 0.0f32;
                    for q in 0..kc {
                        acc += arow[q] * wrow[q];
                    }
                    *yv += acc;
                }
                k0 += kc;
            }
        }
    });
    Ok(())
}

/// Elements `k0 .. k0 + dst.len()` of weight row `n`, dequantised to f32.
pub(crate) fn weight_segment(w: &Matrix<'_>, n: usize, k0: usize, dst: &mut [f32]) {
    if w.k_major {
        for (q, d) in dst.iter_mut().enumerate() {
            *d = w.at(n, k0 + q);
        }
        return;
    }
    let s = n * w.cols + k0;
    let e = s + dst.len();
    match w.data {
        WeightData::F32(v) => dst.copy_from_slice(&v[s..e]),
        WeightData::F16(v) => {
            for (d, x) in dst.iter_mut().zip(&v[s..e]) {
                *d = x.to_f32();
            }
        }
        WeightData::I8 { q, scale } => {
            let sc = scale[n];
            for (d, x) in dst.iter_mut().zip(&q[s..e]) {
                *d = *x as f32 * sc;
            }
        }
    }
}
