//! The crate's one error type: which file, and what is wrong with it.

use std::fmt;
use std::path::Path;

/// An error while reading or writing a model file. Its `Display` always starts with the file's
/// name: `tiny.safetensors: tensor `x` claims bytes 100..900 but the data section has 512 bytes`.
#[derive(Debug)]
pub struct QuantError {
    /// The file as the caller named it.
    pub file: String,
    pub problem: Problem,
}

/// What went wrong. The message texts are part of the interface (tests match on them).
#[derive(Debug)]
pub enum Problem {
    /// The operating system refused (missing file, permissions, disk full).
    Io { action: &'static str, err: std::io::Error },
    /// The bytes are not what the format says they must be (truncation, lying offsets, ...).
    Format(String),
    /// A tensor's element type is one we do not read.
    UnsupportedDtype { tensor: String, dtype: String },
    /// The pickle of a `.pth` holds something other than a state dict.
    Pickle(String),
    /// The configuration JSON is missing a field or is inconsistent.
    Config(String),
    /// A tensor cannot be converted (non-finite values, out of the f16 range, ...).
    Convert(String),
    /// The core refused to bind a tensor from this file.
    Core(Box<ivggt_core::Error>),
}

impl QuantError {
    pub fn new(file: impl AsRef<Path>, problem: Problem) -> Self {
        QuantError { file: file.as_ref().display().to_string(), problem }
    }
    pub fn format(file: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        Self::new(file, Problem::Format(msg.into()))
    }
    pub fn io(file: impl AsRef<Path>, action: &'static str, err: std::io::Error) -> Self {
        Self::new(file, Problem::Io { action, err })
    }
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Problem::Io { action, err } => write!(f, "cannot {action}: {err}"),
            Problem::Format(m) | Problem::Pickle(m) | Problem::Convert(m) => f.write_str(m),
            Problem::UnsupportedDtype { tensor, dtype } => write!(
                f,
                "tensor `{tensor}` has dtype {dtype}, which is not supported (F32, F16, BF16, or I8 with a scale)"
            ),
            Problem::Config(m) => write!(f, "configuration: {m}"),
            Problem::Core(e) => write!(f, "{e}"),
        }
    }
}

impl fmt::Display for QuantError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.file, self.problem)
    }
}

impl std::error::Error for QuantError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match &self.problem {
            Problem::Io { err, .. } => Some(err),
            Problem::Core(e) => Some(e),
            _ => None,
        }
    }
}
