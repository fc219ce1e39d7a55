//! The core's one error type. It owns no heap memory: names are kept in fixed-size strings.

use core::fmt;

/// A tensor name, truncated to 128 bytes (upstream names are at most ~70).
pub type Name = heapless::String<128>;
/// A tensor shape of up to 6 dimensions.
pub type Shape = heapless::Vec<usize, 6>;

/// Builds a [`Shape`] from a slice (dimensions past the sixth are dropped).
pub fn shape(s: &[usize]) -> Shape {
    s.iter().copied().take(6).collect()
}

#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// A tensor the model needs is not in the weight source.
    MissingTensor { name: Name },
    /// A tensor is stored with a dtype this slot cannot use.
    WrongDtype { name: Name, expected: &'static str, found: &'static str },
    /// A tensor has the wrong shape.
    WrongShape { name: Name, expected: Shape, found: Shape },
    /// A tensor's bytes are not aligned for its dtype (the loader must copy it once).
    Misaligned { name: Name },
    /// A caller-provided buffer is smaller than required.
    BufferTooSmall { what: &'static str, needed: u64, got: u64 },
    /// The configuration is inconsistent or exceeds a compiled capacity.
    Config { what: &'static str },
    /// An input has an unusable size.
    BadInput { what: &'static str },
    /// Frames of one stream must all have the same size.
    FrameSizeChanged { expected: (usize, usize), got: (usize, usize) },
    /// The total token budget cannot even hold the anchor frame in every layer.
    BudgetTooSmall { budget: u64, needed: u64 },
    /// A size does not fit this target's address space (32-bit targets).
    TooLarge { what: &'static str },
}

pub type Result<T> = core::result::Result<T, Error>;

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::MissingTensor { name } => write!(f, "missing tensor `{name}`"),
            Error::WrongDtype { name, expected, found } => {
                write!(f, "tensor `{name}` has dtype {found}, expected {expected}")
            }
            Error::WrongShape { name, expected, found } => {
                write!(f, "tensor `{name}` has shape {found:?}, expected {expected:?}")
            }
            Error::Misaligned { name } => write!(f, "tensor `{name}` is not aligned for its dtype"),
            Error::BufferTooSmall { what, needed, got } => {
                write!(f, "{what} too small: needs {needed}, got {got}")
            }
            Error::Config { what } => write!(f, "invalid configuration: {what}"),
            Error::BadInput { what } => write!(f, "bad input: {what}"),
            Error::FrameSizeChanged { expected, got } => write!(
                f,
                "frame size changed within the stream: expected {}x{}, got {}x{}",
                expected.0, expected.1, got.0, got.1
            ),
            Error::BudgetTooSmall { budget, needed } => write!(
                f,
                "total token budget {budget} cannot hold the anchor frame in every layer (needs at least {needed})"
            ),
            Error::TooLarge { what } => write!(f, "{what} does not fit this target's address space"),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for Error {}

/// Converts a `u64` size to `usize`, failing instead of truncating on 32-bit targets.
pub fn to_usize(v: u64, what: &'static str) -> Result<usize> {
    usize::try_from(v).map_err(|_| Error::TooLarge { what })
}
