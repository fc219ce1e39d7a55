//! `--compute`: which arithmetic the model's dense layers run in, and which kernels run each
//! operation on this CPU. Chosen once per stream, before anything is allocated or written, so
//! a mismatch with the model file (int8 compute on f32 weights, bf16 on int8) stops the run at
//! start with a usage error (exit 2) naming the file.

use crate::cli::ComputeArg;
use crate::error::{Error, Result};
use ivggt_core::kernels::attention::{AttentionKernel, KvStorage};
use ivggt_core::kernels::dispatch::{Compute, ComputeContext};
use ivggt_core::kv::KvDtype;
use ivggt_core::model::StreamVggt;
use serde::Serialize;

/// The kernels of this CPU (`cpu::detect`: the AMX tiles requested, aarch64 extensions found at run time).
pub fn context() -> ComputeContext {
    ComputeContext::new(crate::cpu::detect())
}

/// The precision `arg` asks for on weights stored as int8 (`int8`) or f32/f16, from `file`.
pub fn choose(arg: ComputeArg, ctx: &ComputeContext, int8: bool, file: &str) -> Result<Compute> {
    let stored = if int8 { "int8" } else { "f32/f16" };
    match arg {
        ComputeArg::Auto => Ok(Compute::auto(ctx, int8)),
        ComputeArg::F32 => Ok(Compute::F32),
        ComputeArg::Bf16 if !int8 => Ok(Compute::Bf16),
        ComputeArg::Int8 if int8 => Ok(Compute::Int8),
        ComputeArg::Bf16 | ComputeArg::Int8 => {
            let (want, fits) = if int8 { ("bf16", "int8 or f32") } else { ("int8", "bf16 or f32") };
            Err(Error::Usage(format!(
                "--compute {want}: model {file} has {stored} weights; {want} compute needs {} weights (use --compute {fits}, or convert the model with `ivggt convert --dtype {}`)",
                if int8 { "f32 or f16" } else { "int8" },
                if int8 { "f16" } else { "int8" },
            )))
        }
    }
}

/// A note for a precision this CPU has no unit for: its dense layers would run the portable
/// reference kernel (plain Rust, written to be checked against, not for speed), far slower
/// than f32 SIMD. `None` where a SIMD kernel runs it, and for f32 (always SIMD where the CPU has it).
pub fn portable_note(compute: Compute, ctx: &ComputeContext) -> Option<String> {
    let (kernel, units) = match compute {
        Compute::F32 => return None,
        Compute::Bf16 => (ctx.gemm_bf16().name(), "AMX-BF16, AVX512-BF16 or aarch64 BF16"),
        Compute::Int8 => (ctx.gemm_i8().name(), "AMX-INT8, VNNI, AVX2 or aarch64 SDOT / I8MM"),
    };
    (kernel == "scalar").then(|| {
        format!(
            "this CPU has no {} unit ({units}): --compute {} runs the portable reference kernel, many times slower than f32 (--compute auto picks f32 here)",
            compute.name(),
            compute.name()
        )
    })
}

/// The kernels that ran each operation (`summary.json`'s `"kernels"`).
#[derive(Debug, Clone, Serialize, PartialEq, Eq)]
pub struct Kernels {
    /// The transformer's dense layers.
    pub gemm: String,
    /// The DPT heads' convolutions and the patch embedding.
    pub conv: String,
    /// The DPT heads' transposed convolutions (for int8 compute their f32/f16 weights are
    /// quantised at packing, so they run where the other convolutions do).
    pub conv_transpose: String,
    pub attention: String,
}

fn f32_gemm() -> String {
    format!("{}-f32", ivggt_core::kernels::gemm::GemmPath::best().name())
}

/// The path the global attention takes over the cache's pages (the kernel's own decision:
/// int8 pages on int8 dot products where the CPU has them, f32/f16 pages in the precision's).
fn attention_path(k: AttentionKernel, kv: KvDtype) -> String {
    let storage = if kv == KvDtype::I8 { KvStorage::Int8 } else { KvStorage::Float };
    k.path(storage).name().to_string()
}

impl Kernels {
    /// What `model` (packed or not) runs on this CPU.
    pub fn of(model: &StreamVggt<'_>, kv: KvDtype) -> Kernels {
        let (gemm, conv) = match model.compute() {
            Compute::F32 => (f32_gemm(), f32_gemm()),
            _ => (model.gemm_kernel().to_string(), model.conv_kernel().to_string()),
        };
        let conv_transpose = match model.compute() {
            Compute::F32 => f32_gemm(),
            _ => model.conv_transpose_kernel().to_string(),
        };
        Kernels { gemm, conv, conv_transpose, attention: attention_path(model.attention_kernel(), kv) }
    }

    /// What a model packed for `compute` on `ctx` will run (`ivggt info`).
    pub fn planned(compute: Compute, ctx: &ComputeContext, kv: KvDtype) -> Kernels {
        let gemm = match compute {
            Compute::F32 => f32_gemm(),
            Compute::Bf16 => ctx.gemm_bf16().name().to_string(),
            Compute::Int8 => ctx.gemm_i8().name().to_string(),
        };
        Kernels { conv: gemm.clone(), conv_transpose: gemm.clone(), gemm, attention: attention_path(ctx.attention(compute), kv) }
    }

    /// `gemm X, conv Y, attention Z`.
    pub fn line(&self) -> String {
        format!("gemm {}, conv {}, conv_transpose {}, attention {}", self.gemm, self.conv, self.conv_transpose, self.attention)
    }
}
