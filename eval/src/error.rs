//! The one error type of the crate.
//!
//! Every message names the file it is about (when there is one) and what is wrong with it,
//! e.g. `gt.ply: header declares 1000 vertices but the file ends after 10`. Nothing in this
//! crate panics on bad data: readers, alignment and metrics return an [`EvalError`] instead.

use std::fmt;
use std::path::{Path, PathBuf};

/// Why an evaluation could not be carried out.
#[derive(Debug)]
pub enum EvalError {
    /// The operating system refused to read or write `path`.
    Io { path: PathBuf, source: std::io::Error },
    /// The contents of `path` are malformed or unusable; `msg` says how.
    Format { path: PathBuf, msg: String },
    /// The inputs are consistent files but cannot be evaluated together, or are degenerate
    /// (empty cloud, a single point, mismatched frame counts, ...). `msg` is the whole message.
    Input(String),
}

impl EvalError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        EvalError::Io { path: path.to_path_buf(), source }
    }
    pub(crate) fn format(path: &Path, msg: impl Into<String>) -> Self {
        EvalError::Format { path: path.to_path_buf(), msg: msg.into() }
    }
    pub(crate) fn input(msg: impl Into<String>) -> Self {
        EvalError::Input(msg.into())
    }
}

impl fmt::Display for EvalError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EvalError::Io { path, source } => write!(f, "{}: {}", path.display(), source),
            EvalError::Format { path, msg } => write!(f, "{}: {}", path.display(), msg),
            EvalError::Input(msg) => f.write_str(msg),
        }
    }
}

impl std::error::Error for EvalError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            EvalError::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// Reads a whole file, mapping the I/O error to one that names it.
pub(crate) fn read_bytes(path: &Path) -> Result<Vec<u8>, EvalError> {
    std::fs::read(path).map_err(|e| EvalError::io(path, e))
}
