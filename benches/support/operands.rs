//! The seeded operands the GEMM benches and `examples/lowp_blocking.rs` share (include beside
//! `cpu_time.rs` as `mod support`).

use crate::support::rand_vec;
use ivggt_core::kernels::lowp::{bf16_scratch_len, i8_scratch_len, packed_bf16_len, packed_i8_len};
use ivggt_core::weights::{Matrix, WeightData};

/// (K, N) of the ViT-L block's products: qkv, proj, fc1, fc2.
pub const VIT_L_SHAPES: [(usize, usize); 4] = [(1024, 3072), (1024, 1024), (1024, 4096), (4096, 1024)];

/// Operands of an `m`-row product with an `n × k` weight matrix: activations `a` (m × k), f32
/// weights `w` (n × k, rows = outputs), their int8 copy `q` (×254, truncated) with per-output
/// `scale`s, and a `bias` of `n`.
pub struct Operands {
    pub n: usize,
    pub k: usize,
    pub a: Vec<f32>,
    pub w: Vec<f32>,
    pub q: Vec<i8>,
    pub scale: Vec<f32>,
    pub bias: Vec<f32>,
}

impl Operands {
    pub fn new(m: usize, k: usize, n: usize) -> Self {
        let w = rand_vec(n * k, 2);
        Operands {
            n,
            k,
            a: rand_vec(m * k, 1),
            q: w.iter().map(|&x| (x * 254.0) as i8).collect(),
            scale: vec![1.0 / 254.0; n],
            bias: rand_vec(n, 3),
            w,
        }
    }

    /// `w` as a weight matrix.
    pub fn f32_weights(&self) -> Matrix<'_> {
        Matrix { data: WeightData::F32(&self.w), rows: self.n, cols: self.k, k_major: false }
    }

    /// `q` and `scale` as an int8 weight matrix.
    pub fn i8_weights(&self) -> Matrix<'_> {
        Matrix { data: WeightData::I8 { q: &self.q, scale: &self.scale }, rows: self.n, cols: self.k, k_major: false }
    }
}

/// The output and the buffers a low-precision product of [`Operands`] needs: packed bf16
/// weights `wb`, packed int8 weights `q` with their `sums`, and scratch for either precision.
pub struct LowpBuffers {
    pub y: Vec<f32>,
    pub wb: Vec<u16>,
    pub q: Vec<i8>,
    pub sums: Vec<i32>,
    pub scratch: Vec<f32>,
}

impl LowpBuffers {
    pub fn new(m: usize, k: usize, n: usize) -> Self {
        let (ql, sl) = packed_i8_len(n, k);
        LowpBuffers {
            y: vec![0.0; m * n],
            wb: vec![0; packed_bf16_len(n, k)],
            q: vec![0; ql],
            sums: vec![0; sl],
            scratch: vec![0.0; bf16_scratch_len(m, k).max(i8_scratch_len(m, k))],
        }
    }
}
