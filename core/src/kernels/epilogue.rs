//! `Epilogue`: the elementwise step a GEMM driver applies to a finished segment of an output row
//! (all of K summed, bias added) while that segment is still in L1, instead of a separate pass
//! over the whole activation matrix afterwards: GELU after a block's `fc1`, the LayerScaled
//! residual add `x += gamma ⊙ y` after `proj` and `fc2`.
//!
//! Any driver can use it: it calls [`Epilogue::apply_segment`] once per row segment it
//! finishes (the f32 GEMM does it per MR-row panel and NC-column block). A driver that cannot
//! fuse runs [`Epilogue::apply_rows`] after its product; the arithmetic is the same either way,
//! element by element, so fused and unfused results are bit-identical.

use super::act;
use super::gemm::{matmul_fused, Dense};
use crate::error::{Error, Result};
use crate::parallel::{for_row_chunks, Parallel, SharedMut};
use crate::weights::Linear;

/// What happens to each output element `y[r][j]` once it is complete.
pub enum Epilogue<'a> {
    /// Nothing: `y` as the product left it.
    None,
    /// `y = gelu(y)` (exact GELU, [`act::gelu`]).
    Gelu,
    /// `y = gelu(y)` for an output whose consumer rounds it to bf16 or quantises it to int8
    /// (a packed layer): [`act::gelu_rounded`], relative error below 2⁻¹⁵, which that rounding
    /// (2⁻⁹ for bf16, a 1/127 step of the row's maximum for int8) hides. Picked by the caller, which knows the consumer: [`Epilogue::gelu_for`].
    GeluRounded,
    /// `x[r * ld + j] += gamma[j] * y[r][j]`; `y` itself is left as it is (or, made by
    /// [`Epilogue::residual_only`], not stored at all where the driver can skip it).
    ScaledResidual(Residual<'a>),
}

/// The target of [`Epilogue::ScaledResidual`]: a residual stream and its LayerScale.
pub struct Residual<'a> {
    x: SharedMut<'a, f32>,
    len: usize,
    ld: usize,
    gamma: &'a [f32],
    /// `y` is read afterwards: false lets a driver that finishes in its own buffer (the
    /// low-precision write-out) skip the store of `y` (4 MB per block GEMM at 1000 tokens).
    keep_output: bool,
}

impl<'a> Epilogue<'a> {
    /// `x[r * ld + j] += gamma[j] * y[r][j]` for every output element.
    pub fn scaled_residual(x: &'a mut [f32], ld: usize, gamma: &'a [f32]) -> Self {
        let len = x.len();
        Epilogue::ScaledResidual(Residual { x: SharedMut::new(x), len, ld, gamma, keep_output: true })
    }

    /// [`Epilogue::scaled_residual`] for a caller that never reads `y` afterwards (a block's
    /// `proj` and `fc2`): the residual is bit-identical, and `y`'s contents afterwards are
    /// unspecified — the low-precision drivers never store it, the f32 GEMM (which
    /// accumulates in `y`) leaves its product there.
    pub fn residual_only(x: &'a mut [f32], ld: usize, gamma: &'a [f32]) -> Self {
        let len = x.len();
        Epilogue::ScaledResidual(Residual { x: SharedMut::new(x), len, ld, gamma, keep_output: false })
    }

    /// Whether the product `y` must be stored (false only for [`Epilogue::residual_only`]).
    pub fn stores_output(&self) -> bool {
        !matches!(self, Epilogue::ScaledResidual(r) if !r.keep_output)
    }

    /// The GELU for an output consumed by `next`: [`Epilogue::GeluRounded`] when `next` is
    /// packed for a low-precision kernel, whose operand is rounded anyway — bf16 to 2⁻⁹
    /// relative, int8 to a step of 1/127 of its row's maximum — far coarser than the bounded
    /// GELU's 2⁻¹⁵; else (the f32 GEMM reads the values as they are) the exact one.
    pub fn gelu_for(next: &Linear<'_>) -> Self {
        if next.packed.is_some() {
            Epilogue::GeluRounded
        } else {
            Epilogue::Gelu
        }
    }

    pub fn is_none(&self) -> bool {
        matches!(self, Epilogue::None)
    }

    /// Checks that an `m x n` output can be finished without indexing out of bounds; drivers
    /// call it once before the product, so [`apply_segment`](Self::apply_segment) cannot fail.
    pub fn validate(&self, m: usize, n: usize) -> Result<()> {
        let Epilogue::ScaledResidual(r) = self else { return Ok(()) };
        if r.gamma.len() < n {
            return Err(Error::BadInput { what: "epilogue: LayerScale gamma shorter than the output width" });
        }
        if m == 0 || n == 0 {
            return Ok(());
        }
        let need = (m - 1).checked_mul(r.ld).and_then(|v| v.checked_add(n));
        if r.ld < n || need.is_none_or(|need| r.len < need) {
            return Err(Error::BufferTooSmall {
                what: "epilogue residual",
                needed: need.unwrap_or(usize::MAX) as u64,
                got: r.len as u64,
            });
        }
        Ok(())
    }

    /// Finishes `seg`, the outputs `col0 .. col0 + seg.len()` of row `row`.
    ///
    /// # Safety
    /// [`validate`](Self::validate) passed for a shape containing the segment, and no other
    /// thread finishes an overlapping segment (same row, overlapping columns) at the same time.
    ///
    /// Always inlined: a caller compiled for a wider ISA (`lowp::writeout`) gets the residual
    /// loop at its width.
    #[inline(always)]
    pub(crate) unsafe fn apply_segment(&self, row: usize, col0: usize, seg: &mut [f32]) {
        match self {
            Epilogue::None => {}
            Epilogue::Gelu => act::gelu(seg),
            Epilogue::GeluRounded => act::gelu_rounded(seg),
            Epilogue::ScaledResidual(_) => {
                // SAFETY: the caller's contract.
                let Some((x, gamma)) = (unsafe { self.residual_segment(row, col0, seg.len()) }) else { return };
                // Multiply then add, not a fused multiply-add: the same rounding as the
                // unfused residual pass this replaces.
                for ((xv, yv), g) in x.iter_mut().zip(seg.iter()).zip(gamma) {
                    *xv += g * yv;
                }
            }
        }
    }

    /// For [`Epilogue::ScaledResidual`]: the residual's elements `col0 .. col0 + len` of `row`
    /// and their LayerScale factors (a vector write-out's view of the same update).
    ///
    /// # Safety
    /// As for [`apply_segment`](Self::apply_segment).
    #[inline(always)]
    #[allow(clippy::mut_from_ref)] // a view through `SharedMut`, disjointness the caller's contract
    pub(crate) unsafe fn residual_segment(&self, row: usize, col0: usize, len: usize) -> Option<(&mut [f32], &[f32])> {
        let Epilogue::ScaledResidual(r) = self else { return None };
        let s = row * r.ld + col0;
        // SAFETY: in bounds by `validate`; disjoint from other threads' segments by the
        // caller's contract.
        Some((unsafe { r.x.slice(s..s + len) }, &r.gamma[col0..col0 + len]))
    }

    /// Prefetches for writing what finishing the segment `col0 .. col0 + len` of `row` will
    /// update besides the output (the residual's elements): a hint, never a fault, so it needs
    /// no validation.
    #[inline]
    pub(crate) fn prefetch_segment(&self, row: usize, col0: usize, len: usize) {
        if let Epilogue::ScaledResidual(r) = self {
            super::cache::prefetch_write_range(r.x.ptr_at(row * r.ld + col0), len);
        }
    }

    /// The unfused form: finishes all `m x n` outputs of `y` (row stride `ldy`) in one pass,
    /// the rows split over the executor.
    pub fn apply_rows(&self, par: &dyn Parallel, y: &mut [f32], m: usize, n: usize, ldy: usize) -> Result<()> {
        self.validate(m, n)?;
        if self.is_none() || m == 0 || n == 0 {
            return Ok(());
        }
        if ldy < n || y.len() < (m - 1) * ldy + n {
            return Err(Error::BufferTooSmall { what: "epilogue output", needed: ((m - 1) * ldy + n) as u64, got: y.len() as u64 });
        }
        // Rows of `ldy` elements; the last row may be only `n` long, so pad the view to full rows
        // where `y` allows and finish the last row separately otherwise.
        let full = (y.len() / ldy).min(m);
        for_row_chunks(par, &mut y[..full * ldy], ldy, &|rows, chunk| {
            for (i, yr) in chunk.chunks_exact_mut(ldy).enumerate() {
                // SAFETY: validated above; each task owns its rows.
                unsafe { self.apply_segment(rows.start + i, 0, &mut yr[..n]) };
            }
        });
        for r in full..m {
            // SAFETY: validated above; the parallel pass has finished.
            unsafe { self.apply_segment(r, 0, &mut y[r * ldy..r * ldy + n]) };
        }
        Ok(())
    }
}

/// A dense layer `y = x·Wᵀ + b` followed by `ep`, fused into the driver that computes it: the
/// f32 GEMM (f32, f16 and dequantised int8 weights) or, for layers packed for a low-precision
/// kernel, the `lowp` driver's write-out.
#[allow(clippy::too_many_arguments)]
pub fn linear_then(
    par: &dyn Parallel,
    x: &[f32],
    rows: usize,
    lin: &Linear<'_>,
    ep: &Epilogue<'_>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    if let Some(p) = &lin.packed {
        return p.matmul_then(par, x, rows, lin.b, ep, y, ldy, scratch);
    }
    matmul_fused(par, &Dense::new(x, rows, lin.in_dim()), &lin.w, lin.b, ep, y, ldy, scratch)
}
