//! The InfiniteVGGT inference core: StreamVGGT (a causal VGGT) with a bounded rolling KV memory.
//!
//! `#![no_std]` and allocation-free: every buffer (weights, workspace, KV arena) is borrowed from
//! the caller, and every size the caller must provide is computed by a `const fn`, so a firmware
//! image can place them in statics and assert its memory bound at compile time.
//!
//! Reading order: [`config`] (what the model is), [`weights`] (how tensors are borrowed),
//! [`kernels`] (the maths), [`kv`] (the rolling memory), [`model`] (the data flow of one frame).
#![cfg_attr(not(feature = "std"), no_std)]
#![deny(unsafe_op_in_unsafe_fn)]
// `Error` keeps tensor names in fixed-size `heapless` strings: with no allocator there is nothing
// to box them into, and errors leave the hot path, so their size costs nothing that matters.
#![allow(clippy::result_large_err)]

pub mod config;
pub mod error;
pub mod kernels;
pub mod kv;
pub mod model;
pub mod parallel;
pub mod profile;
pub mod weights;

pub use config::ModelConfig;
pub use error::{Error, Result};
pub use parallel::{Parallel, Sequential};
