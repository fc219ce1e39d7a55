//! Evaluation metrics for `ivggt eval`: the paper's point-cloud (accuracy, completeness, normal
//! consistency, chamfer), video-depth (Abs Rel, δ<1.25) and camera-pose (ATE, RPE) metrics,
//! defined as upstream InfiniteVGGT's `src/eval` computes them. Each module documents its
//! definitions and where they differ from upstream.

// `!(x > 0.0)` is used on purpose throughout: unlike `x <= 0.0` it also rejects NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod align;
pub mod cli;
pub mod cloud_io;
pub mod depth;
pub mod error;
pub mod filter;
pub mod global_reg;
pub mod knn;
pub mod lzf;
pub mod metrics;
pub mod normals;
pub mod npy;
pub mod pose;
pub mod run_dir;

pub use cli::{run, EvalArgs, EvalReport};
pub use error::EvalError;
