//! Model files: reading upstream checkpoints and writing ours.
//!
//! - [`ModelFile`] opens a `.safetensors` or a `torch.save` `.pth` (found by content) and is the
//!   core's [`WeightSource`](ivggt_core::weights::WeightSource) through `&ModelFile`.
//! - [`convert`] writes our safetensors model files with f32, f16 or int8 weight matrices.
//! - [`config_from_json`] / [`config_to_json`]: the configuration in `__metadata__["config"]`.
//! - [`header`] and [`pickle`] are the two parsers of untrusted bytes (fuzzed in `fuzz/`).

mod config_json;
mod convert;
mod error;
pub mod header;
mod model_file;
pub mod pickle;

pub use convert::{
    convert, convert_with_config, int8_quantize, int8_scales, is_conv_transpose, is_matrix, name_role, tensor_kind,
    ConvertReport, KindStats, TargetDtype,
};
pub use error::{Problem, QuantError};
pub use model_file::{Format, ModelFile, TensorView};

use ivggt_core::ModelConfig;

/// Parses a configuration JSON (the fields of `tiny_config.json`) and checks it.
/// The error names the source as `config JSON`.
pub fn config_from_json(s: &str) -> Result<ModelConfig, QuantError> {
    config_json::parse(s).map_err(|m| QuantError::new("config JSON", Problem::Config(m)))
}

/// The configuration as pretty JSON, readable by [`config_from_json`].
pub fn config_to_json(c: &ModelConfig) -> String {
    config_json::to_json(c)
}
