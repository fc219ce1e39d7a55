//! The `ivggt` program as a library, so its pieces can be tested.
pub mod exec;
