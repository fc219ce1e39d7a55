//! The `ivggt` program as a library, so its pieces can be tested.
pub mod atomic;
pub mod cli;
pub mod demo;
pub mod error;
pub mod exec;
pub mod output;
pub mod preprocess;
