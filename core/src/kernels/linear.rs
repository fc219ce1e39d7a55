//! Dense layers `y = x·Wᵀ + b` on rows of activations: the f32 GEMM, or, for int8 weights on a
//! CPU with AVX-512 VNNI (x86-64, detected at run time) or a build with the aarch64 dot-product
//! instructions (`+dotprod`), int8 arithmetic with each activation row quantised (symmetric,
//! per row) — about 3x the f32 GEMM's throughput on x86, for the transformer blocks that carry
//! most of the FLOPs. Process-wide switch: [`set_int8_activations`] (on by default);
//! off, int8 weights are dequantised into f32 panels and the result is the f32 model's up to
//! weight rounding.

use super::gemm::{gemm_scratch_len, matmul, Dense};
use crate::error::Result;
use crate::parallel::Parallel;
use crate::weights::Linear;
use core::sync::atomic::{AtomicBool, Ordering};

static INT8_ACTIVATIONS: AtomicBool = AtomicBool::new(true);

/// Whether int8 weights run with int8 activations where the CPU allows it.
pub fn set_int8_activations(on: bool) {
    INT8_ACTIVATIONS.store(on, Ordering::Relaxed);
}

pub fn int8_activations() -> bool {
    INT8_ACTIVATIONS.load(Ordering::Relaxed)
}

/// True when int8 weights will actually run on int8 arithmetic here.
pub fn int8_compute_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        super::gemm::vnni_available()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        super::gemm_sdot::I8Path::Sdot.is_available()
    }
}

/// Scratch for [`linear`] on `rows x k` inputs with `threads` tasks.
pub const fn linear_scratch_len(rows: usize, k: usize, threads: usize) -> usize {
    let g = gemm_scratch_len(threads);
    #[cfg(target_arch = "x86_64")]
    {
        let v = super::gemm::vnni_scratch_len(rows, k, threads);
        if v > g {
            v
        } else {
            g
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let v = super::gemm_sdot::i8_scratch_len(rows, k);
        if v > g {
            v
        } else {
            g
        }
    }
}

/// `y[r*ldy + n] = x[r] · W[n] + b[n]` for `rows` rows of `x`.
pub fn linear(par: &dyn Parallel, x: &[f32], rows: usize, lin: &Linear<'_>, y: &mut [f32], ldy: usize, scratch: &mut [f32]) -> Result<()> {
    #[cfg(target_arch = "x86_64")]
    if matches!(lin.w.data, crate::weights::WeightData::I8 { .. }) && !lin.w.k_major && int8_activations() && super::gemm::vnni_available() {
        return super::gemm::matmul_i8_vnni(par, x, rows, lin.in_dim(), &lin.w, lin.b, y, ldy, scratch);
    }
    #[cfg(not(target_arch = "x86_64"))]
    if matches!(lin.w.data, crate::weights::WeightData::I8 { .. }) && !lin.w.k_major && int8_activations() && int8_compute_available() {
        return super::gemm_sdot::matmul_i8(super::gemm_sdot::I8Path::Sdot, par, x, rows, lin.in_dim(), &lin.w, lin.b, y, ldy, scratch);
    }
    matmul(par, &Dense::new(x, rows, lin.in_dim()), &lin.w, lin.b, y, ldy, scratch)
}
