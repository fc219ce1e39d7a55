//! The compute context: filled once per CPU when a stream starts, it names the micro-kernel of
//! each operation and precision (as BLIS's context does), so the drivers never ask which ISA
//! they run on and there is no process-wide switch; and [`Compute`], the precision a model's
//! dense layers run in (chosen once, when its weights are packed: `model::packing`).

use super::attention::bf16::{Bf16AttnIsa, Bf16Attention};
use super::attention::AttentionKernel;
use super::cpu::Cpu;
use super::lowp::convert::RowConverter;
use super::lowp::f16::{F16Isa, F16Kernel};
use super::lowp::{Bf16Isa, Bf16Kernel, I8Isa, I8Kernel};

/// Which kernel runs each operation, for one CPU.
#[derive(Debug, Clone, Copy)]
pub struct ComputeContext {
    cpu: Cpu,
    gemm_bf16: Bf16Kernel,
    gemm_i8: I8Kernel,
    gemm_f16: F16Kernel,
    convert: RowConverter,
    attention_bf16: Option<Bf16Attention>,
}

impl ComputeContext {
    /// The fastest kernel of each operation that `cpu` runs.
    pub fn new(cpu: Cpu) -> ComputeContext {
        let gemm_bf16 = Bf16Isa::ALL.iter().rev().find_map(|isa| isa.kernel(&cpu));
        let gemm_i8 = I8Isa::ALL.iter().rev().find_map(|isa| isa.kernel(&cpu));
        ComputeContext {
            cpu,
            // The scalar kernels run everywhere, so `find_map` always finds one.
            gemm_bf16: gemm_bf16.unwrap_or(super::lowp::scalar::bf16_kernel()),
            gemm_i8: gemm_i8.unwrap_or(super::lowp::scalar::i8_kernel()),
            gemm_f16: F16Isa::best(&cpu),
            convert: RowConverter::new(&cpu),
            attention_bf16: Bf16AttnIsa::best(&cpu),
        }
    }

    /// The scalar kernels only (the portable reference).
    pub fn scalar() -> ComputeContext {
        ComputeContext::new(Cpu::SCALAR)
    }

    /// The features the context was built for.
    pub fn cpu(&self) -> &Cpu {
        &self.cpu
    }

    /// GEMM with bf16 operands (`lowp::matmul_bf16`).
    pub fn gemm_bf16(&self) -> &Bf16Kernel {
        &self.gemm_bf16
    }

    /// GEMM with int8 operands (`lowp::matmul_i8`).
    pub fn gemm_i8(&self) -> &I8Kernel {
        &self.gemm_i8
    }

    /// GEMM with f16 operands and f32 sums (`lowp::f16::matmul_f16`).
    pub fn gemm_f16(&self) -> &F16Kernel {
        &self.gemm_f16
    }

    /// The attention of a stream computing in `compute`: f32 for f32; for bf16 and int8, bf16
    /// operands (over f32 and f16 pages; int8 pages keep the int8 dot products) where this CPU
    /// has a bf16 attention path beyond the portable one, else the f32 kernel (the portable
    /// bf16 path would be slower than f32 SIMD and no more accurate) — except in a context
    /// whose GEMM of that precision is the portable one too (`ComputeContext::scalar`, a CPU
    /// without low-precision units), which runs the portable definition throughout.
    pub fn attention(&self, compute: Compute) -> AttentionKernel {
        let portable = match compute {
            Compute::F32 => return AttentionKernel::F32,
            Compute::Bf16 => self.gemm_bf16.name() == Bf16Isa::Scalar.name(),
            Compute::Int8 => self.gemm_i8.name() == I8Isa::Scalar.name(),
        };
        match self.attention_bf16 {
            Some(k) => AttentionKernel::Bf16(k),
            None if portable => Bf16AttnIsa::Portable.kernel(&self.cpu).map_or(AttentionKernel::F32, AttentionKernel::Bf16),
            None => AttentionKernel::F32,
        }
    }

    /// The activation conversions (f32 → bf16, int8 rows) of `lowp::convert`.
    pub fn convert(&self) -> &RowConverter {
        &self.convert
    }
}

/// The arithmetic of the model's dense layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compute {
    /// f32 operands; int8 weights are dequantised while the f32 GEMM packs them (exact up to
    /// the weights' own rounding).
    F32,
    /// bf16 operands (f32 and f16 weights rounded to bf16 once, at packing), f32 sums.
    Bf16,
    /// int8 operands (int8 weights as stored, activations quantised per row), i32 sums.
    Int8,
}

impl Compute {
    pub const fn name(self) -> &'static str {
        match self {
            Compute::F32 => "f32",
            Compute::Bf16 => "bf16",
            Compute::Int8 => "int8",
        }
    }

    /// The fastest precision `ctx` offers for weights stored as int8 (`int8_weights`) or as
    /// f32/f16: int8 or bf16 where the CPU has a kernel for it faster than f32, else f32. The
    /// AVX2 int8 kernel counts only on a CPU with two vector-integer multiply pipes
    /// ([`Cpu::dual_imul`]): on a Zen 1 core (one, beside two FMA pipes) it runs at the f32
    /// GEMM's rate and a whole int8 frame was within −2% … +8% of an f32 one, so an int8 file
    /// computes in f32 there unless `--compute int8` asks; on Zen 3 the GEMM runs at 1.46× and
    /// the frame ahead of f32 (README, "Measured speed").
    ///
    /// [`Cpu::dual_imul`]: super::cpu::Cpu::dual_imul
    pub fn auto(ctx: &ComputeContext, int8_weights: bool) -> Compute {
        if int8_weights {
            let kernel = ctx.gemm_i8().name();
            let slow_avx2 = kernel == I8Isa::Avx2.name() && !ctx.cpu().dual_imul;
            if kernel != I8Isa::Scalar.name() && !slow_avx2 {
                return Compute::Int8;
            }
        } else if ctx.gemm_bf16().name() != Bf16Isa::Scalar.name() {
            return Compute::Bf16;
        }
        Compute::F32
    }
}
