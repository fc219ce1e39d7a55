//! The maths, one kernel family per module. All take caller-provided outputs and scratch, and
//! none allocates. Activations are f32, row-major; images and feature maps are HWC.

pub mod act;
pub mod attention;
pub(crate) mod cache;
pub mod conv;
pub mod cpu;
pub mod dispatch;
pub mod epilogue;
pub mod gemm;
pub mod linear;
pub mod lowp;
pub mod kv_int8;
pub mod norm;
pub mod resize;
pub mod rope;
pub mod winograd;
