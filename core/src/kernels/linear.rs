//! Dense layers `y = x·Wᵀ + b` on rows of activations. A layer whose weights were packed for a
//! low-precision kernel (`Linear::packed`, filled once by `model::packing`) runs on it (bf16 or
//! int8 operands, `lowp`); any other runs on the f32 GEMM, int8 weights dequantised into its
//! f32 panels (the exact path). The precision is the packed model's, not a process-wide switch.

use super::gemm::{gemm_scratch_len, matmul, Dense};
use super::lowp::{bf16_scratch_len, i8_scratch_len};
use crate::model::workspace::max;
use crate::error::Result;
use crate::parallel::Parallel;
use crate::weights::Linear;

/// Scratch for [`linear`] on `rows x k` inputs with `threads` tasks, in any precision.
pub const fn linear_scratch_len(rows: usize, k: usize, threads: usize) -> usize {
    max(gemm_scratch_len(threads), max(bf16_scratch_len(rows, k), i8_scratch_len(rows, k)))
}

/// `y[r*ldy + n] = x[r] · W[n] + b[n]` for `rows` rows of `x`.
pub fn linear(par: &dyn Parallel, x: &[f32], rows: usize, lin: &Linear<'_>, y: &mut [f32], ldy: usize, scratch: &mut [f32]) -> Result<()> {
    match &lin.packed {
        Some(p) => p.matmul(par, x, rows, lin.b, y, ldy, scratch),
        None => matmul(par, &Dense::new(x, rows, lin.in_dim()), &lin.w, lin.b, y, ldy, scratch),
    }
}

/// The name of the kernel [`linear`] runs `lin` on (`"amx-bf16"`, or the f32 GEMM's path).
pub fn kernel_name(lin: &Linear<'_>) -> &'static str {
    match &lin.packed {
        Some(p) => p.kernel_name(),
        None => super::gemm::GemmPath::best().name(),
    }
}
