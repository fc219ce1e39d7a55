//! The program's one error type. Every message names its culprit (a file, a flag, a tensor), so
//! that `main` can print it as `ivggt: error: MESSAGE` and exit non-zero.

use std::fmt;
use std::path::Path;

#[derive(Debug)]
pub enum Error {
    /// One input frame cannot be used (it does not decode, or has an unusable size); with
    /// `--skip-bad-frames` the pipeline notes it and goes on.
    BadFrame { file: String, msg: String },
    /// Anything else: the run stops.
    Fatal(String),
    /// Options that contradict each other or the input (exit 2, as for a command-line error).
    Usage(String),
    /// Stopped by SIGINT / SIGTERM after finishing the frame in hand.
    Interrupted(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn new(msg: impl Into<String>) -> Self {
        Error::Fatal(msg.into())
    }
    /// An I/O failure on `path` while doing `what` ("cannot create", "cannot read", ...).
    pub fn io(what: &str, path: &Path, e: std::io::Error) -> Self {
        Error::Fatal(format!("{what} {}: {e}", path.display()))
    }
    pub fn bad_frame(file: &Path, msg: impl Into<String>) -> Self {
        Error::BadFrame {
            file: file.display().to_string(),
            msg: msg.into(),
        }
    }
    /// Adds context in front of the message.
    pub fn context(self, ctx: impl fmt::Display) -> Self {
        match self {
            Error::BadFrame { file, msg } => Error::BadFrame {
                file,
                msg: format!("{ctx}: {msg}"),
            },
            Error::Fatal(m) => Error::Fatal(format!("{ctx}: {m}")),
            Error::Usage(m) => Error::Usage(format!("{ctx}: {m}")),
            Error::Interrupted(m) => Error::Interrupted(format!("{ctx}: {m}")),
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::BadFrame { file, msg } => write!(f, "frame {file}: {msg}"),
            Error::Fatal(m) | Error::Usage(m) | Error::Interrupted(m) => f.write_str(m),
        }
    }
}

impl std::error::Error for Error {}

impl From<ivggt_core::Error> for Error {
    fn from(e: ivggt_core::Error) -> Self {
        Error::Fatal(e.to_string())
    }
}
