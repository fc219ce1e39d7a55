//! Packing the model's dense layers once, at load, for a low-precision [`Compute`]: every
//! transformer block's four matrices (DINOv2, the aggregator's frame and global blocks, the
//! camera trunk) are rounded to bf16 or repacked as int8 into one caller-provided region whose
//! size [`packed_weights_bytes`] gives as a `const fn` of the configuration (the std side
//! allocates it once; bare metal can use a `static`). The packed model then runs every such
//! layer on the context's micro-kernel; the precision is the model's, chosen once per stream.
//!
//! The convolutions too — the patch embedding and both DPT heads' (`kernels::conv` reads them
//! through the same im2col rows), their K permuted as `conv::conv_taps` says; for int8 compute
//! the DPT transposed convolutions, whose weights int8 files keep in f32 or f16, are quantised
//! per output here first ([`quantise_per_output`]). Not packed: the camera head's small pose MLP and modulation (one row each).

use super::block::{Block, BlockShape};
use super::dpt_head::HEAD_FEATURES_2;
use super::{aggregator, camera_head, dino, StreamVggt};
use crate::kernels::conv::conv_taps;
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::kernels::dispatch::{Compute, ComputeContext};
use crate::kernels::lowp::{self, PackedGemm};
use crate::weights::{int8_weight, int8_weight_scale, Linear, Matrix, WeightData};

/// Every packed piece starts on a cache line (and so is aligned for its u16 / i32 elements).
const ALIGN: usize = 64;

const fn round_up(x: usize) -> usize {
    x.div_ceil(ALIGN) * ALIGN
}

/// What the size functions below count for the layers packed for a precision: the packed
/// pieces, or the stored weights they are packed from (`elem`: bytes per stored value of an
/// f32 or f16 file; int8 files store a byte per value and an f32 scale per row).
#[derive(Clone, Copy)]
enum Measure {
    Packed(Compute),
    Source(Compute, usize),
}

/// Bytes one `n × k` layer counts under `m`.
const fn layer_bytes(n: usize, k: usize, m: Measure) -> usize {
    match m {
        Measure::Packed(Compute::F32) | Measure::Source(Compute::F32, _) => 0,
        Measure::Packed(Compute::Bf16) => round_up(2 * lowp::packed_bf16_len(n, k)),
        Measure::Packed(Compute::Int8) => {
            let (q, sums) = lowp::packed_i8_len(n, k);
            round_up(q) + round_up(4 * sums)
        }
        Measure::Source(Compute::Bf16, elem) => n * k * elem,
        Measure::Source(Compute::Int8, _) => n * k + 4 * n,
    }
}

/// Bytes a block's four layers take (the shapes of [`Block::load`]).
const fn block_bytes(s: &BlockShape, compute: Measure) -> usize {
    let (c, h) = (s.dim, s.hidden);
    layer_bytes(3 * c, c, compute) + layer_bytes(c, c, compute) + layer_bytes(h, c, compute) + layer_bytes(c, h, compute)
}

/// Bytes a `k × k` convolution from `cin` to `cout` channels takes packed.
const fn conv_bytes(cin: usize, cout: usize, k: usize, compute: Measure) -> usize {
    layer_bytes(cout, cin * k * k, compute)
}

/// Bytes a transposed convolution (`n = cout·k·k` outputs of `k = cin`) counts under `m`. Files
/// keep these weights f32 or f16 (per-row int8 scales would run along K), so for int8 compute
/// they are quantised at packing, per output, into an int8 copy (`n·k` bytes and `n` scales)
/// that is then packed; their source bytes are not counted (f32 or f16, the size function
/// cannot know which), so the forecast keeps their mapped pages: an over-estimate of a few MB.
/// A convolution packed with its taps as output rows (`pack_tap_outputs`): its weights
/// rearranged once (bf16: as f32; int8: values and per-row scales), then packed.
const fn tap_outputs_bytes(cin: usize, cout: usize, k: usize, m: Measure) -> usize {
    let nn = cout * k * k;
    match m {
        Measure::Source(..) => conv_bytes(cin, cout, k, m),
        Measure::Packed(Compute::F32) => 0,
        Measure::Packed(Compute::Bf16) => round_up(4 * nn * cin) + layer_bytes(nn, cin, m),
        Measure::Packed(Compute::Int8) => round_up(nn * cin) + round_up(4 * nn) + layer_bytes(nn, cin, m),
    }
}

const fn transposed_bytes(n: usize, k: usize, m: Measure) -> usize {
    match m {
        Measure::Packed(Compute::Int8) => layer_bytes(n, k, m) + round_up(n * k) + round_up(4 * n),
        Measure::Source(Compute::Int8, _) => 0,
        _ => layer_bytes(n, k, m),
    }
}

/// Bytes of one DPT head's convolutions (the shapes of `DptHead::load`; `main`: its map's
/// channels).
const fn dpt_bytes(cfg: &ModelConfig, main: usize, compute: Measure) -> usize {
    let (c2, oc, f) = (cfg.head_in_dim(), cfg.dpt_out_channels, cfg.dpt_features);
    let mut b = 0;
    let mut i = 0;
    while i < 4 {
        // projects, rn, and the fusion block's residual units (the last has one) and out_conv.
        b += conv_bytes(c2, oc[i], 1, compute) + conv_bytes(oc[i], f, 3, compute);
        b += (if i < 3 { 4 } else { 2 }) * conv_bytes(f, f, 3, compute) + conv_bytes(f, f, 1, compute);
        i += 1;
    }
    // The transposed convolutions ([cin, cout, k, k], seen as cout·k·k outputs of cin).
    b += transposed_bytes(oc[0] * 16, oc[0], compute) + transposed_bytes(oc[1] * 4, oc[1], compute);
    b + conv_bytes(oc[3], oc[3], 3, compute)
        + conv_bytes(f, f / 2, 3, compute)
        + tap_outputs_bytes(f / 2, HEAD_FEATURES_2, 3, compute)
        + conv_bytes(HEAD_FEATURES_2, main + 1, 1, compute)
}

/// Bytes of the region [`StreamVggt::pack`] needs for `compute` (0 for f32: nothing is
/// packed), including the slack to align its start.
pub const fn packed_weights_bytes(cfg: &ModelConfig, compute: Compute) -> usize {
    if matches!(compute, Compute::F32) {
        return 0;
    }
    ALIGN + packable_bytes(cfg, Measure::Packed(compute))
}

/// Bytes of the stored weights [`StreamVggt::pack`] repacks for `compute` (what
/// [`StreamVggt::packed_source_bytes`] reports after packing), for a file storing its matrices
/// with `elem` bytes a value (4: f32, 2: f16; ignored for int8 compute).
pub const fn packed_source_bytes(cfg: &ModelConfig, compute: Compute, elem: usize) -> usize {
    packable_bytes(cfg, Measure::Source(compute, elem))
}

/// Every packed layer of the model under `m` (the layers [`StreamVggt::pack`] visits).
const fn packable_bytes(cfg: &ModelConfig, m: Measure) -> usize {
    conv_bytes(3, cfg.embed_dim, cfg.patch_size, m)
        + cfg.dino_depth * block_bytes(&dino::block_shape(cfg), m)
        + 2 * cfg.depth * block_bytes(&aggregator::block_shape(cfg), m)
        + cfg.camera_trunk_depth * block_bytes(&camera_head::block_shape(cfg), m)
        + dpt_bytes(cfg, 1, m)
        + dpt_bytes(cfg, 3, m)
}

/// Hands out 64-byte aligned pieces of the region.
struct Carver<'a> {
    rest: &'a mut [u8],
    used: usize,
}

impl<'a> Carver<'a> {
    fn take(&mut self, bytes: usize) -> Result<&'a mut [u8]> {
        let rest = core::mem::take(&mut self.rest);
        let need = round_up(bytes);
        if rest.len() < need {
            return Err(Error::BufferTooSmall { what: "packed weights region", needed: (self.used + need) as u64, got: (self.used + rest.len()) as u64 });
        }
        let (piece, rest) = rest.split_at_mut(need);
        self.rest = rest;
        self.used += need;
        Ok(&mut piece[..bytes])
    }
}

fn cast<T: bytemuck::Pod>(b: &mut [u8]) -> Result<&mut [T]> {
    bytemuck::try_cast_slice_mut(b).map_err(|_| Error::BadInput { what: "packed weights region: misaligned piece" })
}

/// Packs one layer into the carver's next pieces, K permuted over `taps` kernel taps (1: none).
/// Returns the bytes of stored weights the layer was packed from (0 if it was not packed).
fn pack_layer<'a>(lin: &mut Linear<'a>, taps: usize, compute: Compute, ctx: &ComputeContext, carver: &mut Carver<'a>) -> Result<u64> {
    let (n, k) = (lin.w.rows, lin.w.cols);
    let int8 = matches!(lin.w.data, WeightData::I8 { .. });
    lin.packed = match compute {
        Compute::F32 => None,
        // int8 files keep the transposed convolutions f32 or f16 (K-major): quantised here.
        Compute::Int8 if lin.w.k_major && !int8 => {
            let q = cast::<i8>(carver.take(n * k)?)?;
            let scale = cast::<f32>(carver.take(4 * n)?)?;
            let w = quantise_per_output(&lin.w, q, scale);
            let (pq, sums) = lowp::packed_i8_len(n, k);
            let pq = cast::<i8>(carver.take(pq)?)?;
            let sums = cast::<i32>(carver.take(4 * sums)?)?;
            let packed = lowp::pack_i8_taps(ctx.gemm_i8(), &w, taps, pq, sums)?;
            lin.packed = Some(PackedGemm::I8(packed, *ctx.gemm_i8()));
            return Ok(0);
        }
        Compute::Bf16 => {
            if int8 {
                return Err(Error::Config { what: "bf16 compute needs f32 or f16 weights (this model's are int8: use int8 or f32 compute)" });
            }
            let dst = cast::<u16>(carver.take(2 * lowp::packed_bf16_len(n, k))?)?;
            Some(PackedGemm::Bf16(lowp::pack_bf16_taps(ctx.gemm_bf16(), &lin.w, taps, dst)?, *ctx.gemm_bf16()))
        }
        Compute::Int8 => {
            if !int8 {
                return Err(Error::Config { what: "int8 compute needs int8 weights (this model's are f32 or f16: use bf16 or f32 compute)" });
            }
            let (q, sums) = lowp::packed_i8_len(n, k);
            let q = cast::<i8>(carver.take(q)?)?;
            let sums = cast::<i32>(carver.take(4 * sums)?)?;
            Some(PackedGemm::I8(lowp::pack_i8_taps(ctx.gemm_i8(), &lin.w, taps, q, sums)?, *ctx.gemm_i8()))
        }
    };
    Ok(if lin.packed.is_some() { lin.w.bytes() as u64 } else { 0 })
}

/// `w` (any orientation, f32 or f16) quantised as `ivggt convert` quantises int8 matrices:
/// per output `n`, `scale = max|w_n| / 127` (1 for an all-zero output), `q = round(w / scale)`
/// (half away from zero) clamped to ±127, into the row-major `q` (`n·k`) and `scale` (`n`).
/// A `k × k` convolution's weights (`cout × cin·k·k`, torch's `(ci, tap)` columns) with their
/// taps as output rows, `dst[(t·cout + co)·cin + ci] = w[co][ci·k·k + t]`, as f32.
pub fn tap_outputs_f32(w: &Matrix<'_>, k: usize, dst: &mut [f32]) {
    let (cout, kk) = (w.rows, k * k);
    let cin = w.cols / kk.max(1);
    for (i, d) in dst.iter_mut().take(kk * cout * cin).enumerate() {
        let (row, ci) = (i / cin, i % cin);
        *d = w.at(row % cout, ci * kk + row / cout);
    }
}

/// [`tap_outputs_f32`] of int8 weights, `q` row-major `cout × cin·k·k`: the values moved, each
/// row keeping its output's scale.
pub fn tap_outputs_i8(q: &[i8], scale: &[f32], cout: usize, cin: usize, k: usize, dq: &mut [i8], dscale: &mut [f32]) {
    let kk = k * k;
    for (i, d) in dq.iter_mut().take(kk * cout * cin).enumerate() {
        let (row, ci) = (i / cin, i % cin);
        *d = q[(row % cout) * cin * kk + ci * kk + row / cout];
    }
    for (row, d) in dscale.iter_mut().take(kk * cout).enumerate() {
        *d = scale[row % cout];
    }
}

/// Packs a `k × k` convolution with its taps as output rows (`conv::conv2d_tap_outputs`).
fn pack_tap_outputs<'a>(lin: &mut Linear<'a>, k: usize, compute: Compute, ctx: &ComputeContext, carver: &mut Carver<'a>) -> Result<u64> {
    let (cout, kk) = (lin.w.rows, k * k);
    let (cin, nn) = (lin.w.cols / kk, cout * kk);
    lin.packed = match (compute, lin.w.data) {
        (Compute::F32, _) => None,
        (Compute::Bf16, WeightData::I8 { .. }) => return Err(Error::Config { what: "bf16 compute needs f32 or f16 weights (this model's are int8: use int8 or f32 compute)" }),
        (Compute::Bf16, _) => {
            let wf = cast::<f32>(carver.take(4 * nn * cin)?)?;
            tap_outputs_f32(&lin.w, k, wf);
            let m = Matrix { data: WeightData::F32(wf), rows: nn, cols: cin, k_major: false };
            let dst = cast::<u16>(carver.take(2 * lowp::packed_bf16_len(nn, cin))?)?;
            Some(PackedGemm::Bf16(lowp::pack_bf16_for(ctx.gemm_bf16(), &m, dst)?, *ctx.gemm_bf16()))
        }
        (Compute::Int8, WeightData::I8 { q, scale }) if !lin.w.k_major => {
            let dq = cast::<i8>(carver.take(nn * cin)?)?;
            let ds = cast::<f32>(carver.take(4 * nn)?)?;
            tap_outputs_i8(q, scale, cout, cin, k, dq, ds);
            let m = Matrix { data: WeightData::I8 { q: dq, scale: ds }, rows: nn, cols: cin, k_major: false };
            let (pq, sums) = lowp::packed_i8_len(nn, cin);
            let pq = cast::<i8>(carver.take(pq)?)?;
            let sums = cast::<i32>(carver.take(4 * sums)?)?;
            Some(PackedGemm::I8(lowp::pack_i8_for(ctx.gemm_i8(), &m, pq, sums)?, *ctx.gemm_i8()))
        }
        (Compute::Int8, _) => return Err(Error::Config { what: "int8 compute needs int8 weights (this model's are f32 or f16: use bf16 or f32 compute)" }),
    };
    Ok(if lin.packed.is_some() { lin.w.bytes() as u64 } else { 0 })
}

pub fn quantise_per_output<'a>(w: &Matrix<'_>, q: &'a mut [i8], scale: &'a mut [f32]) -> Matrix<'a> {
    let (n, k) = (w.rows, w.cols);
    for (r, (qr, s)) in q.chunks_exact_mut(k.max(1)).zip(scale.iter_mut()).take(n).enumerate() {
        let amax = (0..k).fold(0f32, |m, c| m.max(w.at(r, c).abs()));
        *s = int8_weight_scale(amax);
        for (c, v) in qr.iter_mut().enumerate() {
            *v = int8_weight(w.at(r, c), *s);
        }
    }
    Matrix { data: WeightData::I8 { q, scale }, rows: n, cols: k, k_major: false }
}

impl<'a> StreamVggt<'a> {
    /// The model with its transformer layers packed for `compute` on `ctx`'s kernels, into
    /// `region` (at least [`packed_weights_bytes`]`(cfg, compute)` bytes, untouched for f32).
    /// Errors: bf16 with int8 weights, int8 with f32/f16 weights, a short region.
    pub fn pack(mut self, compute: Compute, ctx: &ComputeContext, region: &'a mut [u8]) -> Result<Self> {
        let need = packed_weights_bytes(&self.cfg, compute);
        if region.len() < need {
            return Err(Error::BufferTooSmall { what: "packed weights region", needed: need as u64, got: region.len() as u64 });
        }
        let region_len = region.len();
        let skip = region.as_ptr().align_offset(ALIGN).min(region.len());
        let mut carver = Carver { rest: &mut region[skip..], used: skip };
        let patch = self.cfg.patch_size;
        let mut from = pack_layer(self.dino.patch_mut(), conv_taps(3, patch), compute, ctx, &mut carver)?;
        let blocks = self.dino.blocks_mut().iter_mut().chain(self.aggregator.blocks_mut()).chain(self.camera.blocks_mut().iter_mut());
        for block in blocks {
            for lin in Block::linears_mut(block) {
                from += pack_layer(lin, 1, compute, ctx, &mut carver)?;
            }
            // Attention follows the precision too (the context says on which path).
            block.set_attention_kernel(ctx.attention(compute));
        }
        for (lin, k, tap_outputs) in self.depth.convs_mut().chain(self.points.convs_mut()) {
            if tap_outputs {
                from += pack_tap_outputs(lin, k, compute, ctx, &mut carver)?;
                continue;
            }
            let taps = if lin.w.k_major { 1 } else { conv_taps(lin.w.cols / (k * k), k) };
            from += pack_layer(lin, taps, compute, ctx, &mut carver)?;
        }
        // What is left is the alignment slack not needed; more means the size function and the
        // layers packed here have drifted apart.
        if compute != Compute::F32 && carver.rest.len() - (region_len - need) > ALIGN {
            return Err(Error::Config { what: "packed_weights_bytes does not match the layers packed" });
        }
        self.packed_from = from;
        Ok(self)
    }

    /// Bytes of the stored weights that [`Self::pack`] repacked: a caller that mapped the file
    /// can release those pages, since the model no longer reads them.
    pub fn packed_source_bytes(&self) -> u64 {
        self.packed_from
    }

    /// The precision the transformer's dense layers run in.
    pub fn compute(&self) -> Compute {
        match self.first_block_layer().and_then(|l| l.packed) {
            Some(PackedGemm::Bf16(..)) => Compute::Bf16,
            Some(PackedGemm::I8(..)) => Compute::Int8,
            None => Compute::F32,
        }
    }

    /// The kernel the transformer's dense layers run on (`"amx-bf16"`, `"avx512"`, ...).
    pub fn gemm_kernel(&self) -> &'static str {
        match self.first_block_layer() {
            Some(l) => crate::kernels::linear::kernel_name(l),
            None => crate::kernels::gemm::GemmPath::best().name(),
        }
    }

    /// The attention every transformer block runs ([`Self::pack`] sets the context's choice
    /// for the precision; f32 when not packed).
    pub fn attention_kernel(&self) -> crate::kernels::attention::AttentionKernel {
        self.dino.blocks().first().map_or(crate::kernels::attention::AttentionKernel::F32, Block::attention_kernel)
    }

    /// Bytes per stored value of the model's weight matrices (4 f32, 2 f16/bf16, 1 int8): the
    /// `elem` of [`packed_source_bytes`].
    pub fn matrix_elem_bytes(&self) -> usize {
        match self.first_block_layer().map(|l| l.w.dtype()) {
            Some(crate::weights::DType::F16 | crate::weights::DType::BF16) => 2,
            Some(crate::weights::DType::I8) => 1,
            _ => 4,
        }
    }

    /// True when the model's weight matrices are stored as int8 (an int8 model file).
    pub fn int8_weights(&self) -> bool {
        self.first_block_layer().is_some_and(|l| matches!(l.w.data, WeightData::I8 { .. }))
    }

    /// The kernel the convolutions run on (the patch embedding's).
    pub fn conv_kernel(&self) -> &'static str {
        crate::kernels::linear::kernel_name(self.dino.patch())
    }

    /// The kernel the DPT heads' transposed convolutions run on (the depth head's ×4).
    pub fn conv_transpose_kernel(&self) -> &'static str {
        crate::kernels::linear::kernel_name(self.depth.up4())
    }

    fn first_block_layer(&self) -> Option<&Linear<'a>> {
        self.dino.blocks().first().map(Block::qkv)
    }
}
