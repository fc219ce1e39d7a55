//! `--compute`: which arithmetic the model's dense layers run in, and which kernels run each
//! operation on this CPU. Chosen once per stream, before anything is allocated or written, so
//! a mismatch with the model file (int8 compute on f32 weights, bf16 on int8) stops the run at
//! start with a usage error (exit 2) naming the file.

use crate::cli::ComputeArg;
use crate::error::{Error, Result};
use ivggt_core::kernels::cpu::Cpu;
use ivggt_core::kernels::dispatch::{Compute, ComputeContext};
use ivggt_core::model::StreamVggt;
use serde::Serialize;

/// The kernels of one CPU, for the model's weights (the std side asks for the AMX tiles, idempotently).
pub fn context() -> ComputeContext {
    ComputeContext::new(Cpu::detect(crate::cpu::request_amx_tiles()))
}

/// The precision `arg` asks for on `model` (weights from the file `file`).
pub fn choose(arg: ComputeArg, ctx: &ComputeContext, model: &StreamVggt<'_>, file: &str) -> Result<Compute> {
    let int8 = model.int8_weights();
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

/// The kernels that ran each operation (`summary.json`'s `"kernels"`).
#[derive(Debug, Clone, Serialize, PartialEq, Eq)]
pub struct Kernels {
    /// The transformer's dense layers.
    pub gemm: String,
    /// The DPT heads' convolutions and the patch embedding.
    pub conv: String,
    pub attention: String,
}

impl Kernels {
    /// What `model` (packed or not) runs on this CPU.
    pub fn of(model: &StreamVggt<'_>) -> Kernels {
        let f32_gemm = format!("{}-f32", ivggt_core::kernels::gemm::GemmPath::best().name());
        let gemm = match model.compute() {
            Compute::F32 => f32_gemm.clone(),
            _ => model.gemm_kernel().to_string(),
        };
        let attention = format!("{:?}-f32", ivggt_core::kernels::attention::Isa::best()).to_lowercase();
        Kernels { gemm, conv: f32_gemm, attention }
    }
}
