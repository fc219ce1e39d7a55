//! Low-precision GEMM `y[M×N] = x[M×K] · W[N×K]ᵀ + b`: bf16 operands with f32 accumulation,
//! and int8 operands with i32 accumulation and per-row / per-output scales. This module owns
//! the packed layouts, the packing and the one driver loop per precision; the micro-kernels
//! live one file per instruction set and are picked by [`super::dispatch::ComputeContext`].
//! The model's dense layers reach them through [`PackedGemm`], the packed form a `Linear`
//! carries once `model::packing` has packed it (see this folder's README).
//!
//! BLIS-style split: the driver (blocking, packing the activations, threading, the epilogue
//! with bias and scales, ragged edges) never asks which ISA it runs on; a micro-kernel only
//! computes one full `mr × 32` accumulator block over the whole padded K.
//!
//! Packed weights, panels of [`PANEL`] = 16 outputs (N padded to [`NR`] = 32, the width every
//! micro-kernel covers), K padded with zeros to a whole AMX tile row (64 bytes):
//! - bf16: `[panel][k / 2][16 outputs][2]` — the "VNNI" pair layout that both `vdpbf16ps`
//!   (one 64-byte vector per K pair) and `tdpbf16ps` (one 16 × 64-byte B tile per 32 K) read
//!   as they are;
//! - int8: `[panel][k / 4][16 outputs][4]`, likewise for `vpdpbusd` and `tdpbssd`, with each
//!   output's weight sum (for `vpdpbusd`'s unsigned-activation correction).
//!
//! The number of K values an output keeps together (2 and 4 above) is a property of the kernel
//! ([`MicroKernel::kgroup`]): aarch64's `bfmmla` reads 4 bf16 per output (`[k / 4][16][4]`) and
//! `smmla` 8 int8 (`[k / 8][16][8]`). Pack with [`pack_bf16_for`] / [`pack_i8_for`]; a kernel
//! refuses weights packed for another group.
//!
//! Activations are converted into caller scratch (by the kernel's [`convert::RowConverter`],
//! bit-identical to the scalar rounding), rows padded with zeros to [`MR`], row-major or, for
//! AMX, in the tile layout (each 16 rows × 64 bytes of K one contiguous kB, see [`Tile`]):
//! bf16 by round-to-nearest-even; int8 per row, symmetric (`s_r = max|x_r| / 127`, the same
//! quantiser as the SDOT path). Results: bf16 `y = acc + b`; int8 `y = acc · (s_r · s_w) + b`,
//! then an optional [`Epilogue`] (GELU, LayerScale residual) on each finished row segment.

pub mod convert;
pub mod f16;
pub mod operand;
pub mod scalar;
pub mod writeout;

#[cfg(target_arch = "x86_64")]
pub(crate) mod amx;
#[cfg(target_arch = "x86_64")]
mod amx_bf16;
#[cfg(target_arch = "x86_64")]
mod amx_int8;
#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512_bf16;
#[cfg(target_arch = "x86_64")]
mod avx512_vnni;
#[cfg(target_arch = "x86_64")]
mod avx_vnni;
#[cfg(target_arch = "aarch64")]
mod neon_bf16;
#[cfg(target_arch = "aarch64")]
mod neon_fhm;
#[cfg(target_arch = "aarch64")]
mod neon_i8mm;
#[cfg(target_arch = "aarch64")]
mod neon_sdot;

use super::cpu::Cpu;
use super::cache;
use super::epilogue::Epilogue;
use super::gemm::{Dense, RowSource};
use crate::error::{Error, Result};
use crate::parallel::{split_range, Parallel, SharedMut};
use crate::weights::{Matrix, WeightData};
use half::bf16;

/// Outputs per packed weight panel (one 64-byte row of 16 f32/i32 lanes).
pub const PANEL: usize = 16;
/// Outputs one micro-kernel call covers (two panels); packed N is padded to it.
pub const NR: usize = 32;
/// Packed activation rows are padded to it; every micro-kernel's `mr` divides it.
pub const MR: usize = 32;
/// K granularity of the bf16 layout: 32 values = 64 bytes, one AMX tile row.
pub const BF16_KB: usize = 32;
/// K granularity of the int8 layout: 64 values = 64 bytes.
pub const I8_KB: usize = 64;
/// Bytes of packed activations a row block keeps (in L2) while a group of weight panels passes.
const A_BLOCK_BYTES: usize = 512 * 1024;
/// Bytes of K per chunk: 32 rows of it (16 kB) stay in L1 while [`GROUP`] column blocks use them.
pub(crate) const KC_BYTES: usize = 512;
/// Bytes of packed weights a group of column blocks keeps in L2 when K is one chunk (see
/// [`drive`]) on a CPU whose L2 size is unknown. A known L2 gets half of it
/// ([`group_bytes_for`]): measured on Sapphire Rapids (2 MB L2) a working set of 1 MB streams
/// at ~2 TFLOP/s from L2, 2 MB at under half that; on Zen 5 (1 MB L2) 512 kB ran up to 8%
/// faster than 1 MB on most ViT-L shapes (`examples/lowp_blocking.rs`).
pub(super) const B_GROUP_BYTES: usize = 512 * 1024;
/// Output rows whose lines a kernel that prefetches its own output asks for per 64-byte K step.
pub(crate) const OUT_ROWS_PER_STEP: usize = 2;
/// Column blocks whose accumulators a task keeps across the K chunks (16 kB of f32 / i32).
const GROUP: usize = 4;

/// Largest K whose i32 sums cannot overflow: `K · 128 · 127 <= i32::MAX`.
pub const MAX_K: usize = 131_072;

/// The scale of a row whose largest magnitude is `amax`, and its inverse: `(amax / 127, 127 /
/// amax)`, or zeros for a zero or non-finite maximum (a zero row rather than a division by 0).
pub(crate) fn row_scales(amax: f32) -> (f32, f32) {
    if amax > 0.0 && amax.is_finite() {
        (amax / 127.0, 127.0 / amax)
    } else {
        (0.0, 0.0)
    }
}

/// One value quantised: round half to even, saturating (NaN becomes 0). Rounded by adding and
/// subtracting 1.5·2²³, which rounds to nearest even exactly as `rintf` does for |v| < 2²², and
/// `|x · inv| ≤ 127` here (an infinite `x` has `inv = 0`, so NaN): unlike `libm::rintf` (a
/// software routine in `no_std`) the loop vectorises.
#[inline]
fn quantise(x: f32, inv: f32) -> i8 {
    const MAGIC: f32 = 12_582_912.0;
    let v = x * inv;
    (((v + MAGIC) - MAGIC) as i32).clamp(-127, 127) as i8
}

/// Bytes of packed weights a one-chunk group keeps in L2 on `cpu`: half its L2, leaving the
/// other half to the activations and output lines streaming through; [`B_GROUP_BYTES`] when
/// the size is unknown.
pub fn group_bytes_for(cpu: &Cpu) -> usize {
    match cpu.l2_kib as usize {
        0 => B_GROUP_BYTES,
        kib => kib * 1024 / 2,
    }
}

const fn round_up(x: usize, to: usize) -> usize {
    x.div_ceil(to) * to
}

/// One micro-kernel call: `c[mr × NR] (+)= A[mr × kc] · B[kc × NR]` (row stride of `c`: [`NR`])
/// over one K chunk; `accumulate`: add to `c` (later chunks) rather than overwrite it (first).
///
/// `a`: the chunk's first of `mr` packed rows, `lda` elements apart — or, for a kernel that
/// reads the tile layout ([`MicroKernel::tiled`], `mr` = [`MR`]), the chunk's start in its block
/// of `MR` rows stored `[kp / g][MR][g]` (`g` values = 64 bytes of K), so each 64 bytes of K
/// of 16 rows is one contiguous 1 kB tile (rows 0..16 at `a`, 16..32 at `a + 16·g`); `w`: the chunk's start in
/// the first of two packed panels, the second `wpanel` elements further; `kc`: K values in the
/// chunk, a multiple of 64 bytes; `wsum`: the 32 outputs' weight sums (int8 only, else null).
/// All pointers are valid for the whole block.
pub(crate) struct Tile<T, C> {
    pub a: *const T,
    pub lda: usize,
    pub w: *const T,
    pub wpanel: usize,
    pub kc: usize,
    pub accumulate: bool,
    pub c: *mut C,
    /// For a kernel that [`MicroKernel::prefetches_out`]: the block's first output row in `y`
    /// (column `c0`), rows `out_ld` bytes apart, of which the kernel asks for the lines of the
    /// first `out_rows` while it computes (null: none; only the last K chunk carries it).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub out: *const f32,
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub out_ld: usize,
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub out_rows: usize,
    // Read only by the VNNI kernel (x86-64).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub wsum: *const i32,
}

/// A micro-kernel with its per-thread setup (AMX: load / release the tile configuration).
/// Obtained only through [`Bf16Isa::kernel`] / [`I8Isa::kernel`], which check the CPU.
pub struct MicroKernel<T, C> {
    name: &'static str,
    mr: usize,
    kgroup: usize,
    tile: unsafe fn(&Tile<T, C>),
    begin: unsafe fn(),
    end: unsafe fn(),
    /// Reads the activations in the tile layout (see [`Tile`]) rather than row-major.
    tiled: bool,
    /// Bytes of K per call (a multiple of 64: the chunk whose `MR` rows stay in L1), or 0 for
    /// the whole K in one call: the accumulators then stay in registers instead of passing
    /// through the driver's buffer every chunk (see [`drive`]).
    kc_bytes: usize,
    /// With the whole K in one call: bytes of packed weights a group of column blocks keeps in
    /// L2 ([`group_bytes_for`] this CPU).
    group_bytes: usize,
    /// Issues the write prefetches of its block's output rows itself, a few per K step (see
    /// [`Tile::out`]), rather than the driver all at once before the products: a burst of
    /// 288 `prefetchw` per 32 rows filled the fill buffers and stalled the core on each miss
    /// (half the driver's time).
    prefetches_out: bool,
    /// Converts the activations (the fastest the CPU runs; bit-identical to the scalar one).
    convert: convert::RowConverter,
    /// Finishes each output segment (the widest the CPU runs; bit-identical to the scalar one).
    writeout: writeout::WriteOut,
}

impl<T, C> MicroKernel<T, C> {
    /// The kernel's name as reported (`"amx-bf16"`, `"avx512-bf16"`, `"scalar"`, ...).
    pub fn name(&self) -> &'static str {
        self.name
    }
    /// Rows one call covers.
    pub fn mr(&self) -> usize {
        self.mr
    }
    /// K values of one output stored together in its packed panel (the packed layout it reads).
    pub fn kgroup(&self) -> usize {
        self.kgroup
    }
    /// The row converter the driver converts this kernel's activations with (a caller that
    /// converts a whole map once, as the convolutions do, must round as the driver would).
    pub(crate) fn converter(&self) -> &convert::RowConverter {
        &self.convert
    }

    /// The write-out this kernel's driver finishes its outputs with.
    pub fn writeout(&self) -> &writeout::WriteOut {
        &self.writeout
    }

    /// The same kernel with the fastest converter and write-out `cpu` runs, blocked for its L2.
    fn fitted_to(self, cpu: &Cpu) -> Self {
        MicroKernel {
            convert: convert::RowConverter::new(cpu),
            writeout: writeout::WriteOut::new(cpu),
            group_bytes: group_bytes_for(cpu),
            ..self
        }
    }

    /// The same kernel under another blocking of the driver, to compare blockings in one
    /// process (`examples/lowp_blocking.rs`): `kc_bytes` of K per call (a multiple of 64, or 0
    /// for the whole K) and, with the whole K, `group_bytes` of weights kept in L2. Results are
    /// bit-identical under every blocking: each output's sum is still taken in K order.
    pub fn with_blocking(self, kc_bytes: usize, group_bytes: usize) -> Result<Self> {
        if !kc_bytes.is_multiple_of(64) {
            return Err(Error::BadInput { what: "lowp: K chunk not a multiple of 64 bytes" });
        }
        Ok(MicroKernel { kc_bytes, group_bytes, ..self })
    }

    /// The same kernel with the scalar write-out (the reference the tests compare against).
    pub fn with_scalar_writeout(self) -> Self {
        MicroKernel { writeout: writeout::WriteOut::scalar(), ..self }
    }
}

// By hand: a derive would demand `T: Copy` and `C: Copy` for a struct of fn pointers.
impl<T, C> Clone for MicroKernel<T, C> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T, C> Copy for MicroKernel<T, C> {}

impl<T, C> core::fmt::Debug for MicroKernel<T, C> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name)
    }
}

/// bf16 × bf16 → f32 micro-kernel.
pub type Bf16Kernel = MicroKernel<u16, f32>;
/// int8 × int8 → i32 micro-kernel.
pub type I8Kernel = MicroKernel<i8, i32>;

/// No per-thread setup.
pub(crate) unsafe fn no_setup() {}

/// The bf16 micro-kernels, fastest last.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bf16Isa {
    /// Plain Rust, the reference: the same arithmetic as `vdpbf16ps`, in its order.
    Scalar,
    /// AVX512-BF16 `vdpbf16ps`.
    Avx512Bf16,
    /// AMX-BF16 `tdpbf16ps` tiles.
    AmxBf16,
    /// aarch64 FEAT_BF16 `bfmmla` (round-to-odd: its own definition, see `neon_bf16.rs`).
    NeonBfmmla,
}

impl Bf16Isa {
    pub const ALL: [Bf16Isa; 4] = [Bf16Isa::Scalar, Bf16Isa::Avx512Bf16, Bf16Isa::AmxBf16, Bf16Isa::NeonBfmmla];

    pub fn name(self) -> &'static str {
        match self {
            Bf16Isa::Scalar => "scalar",
            Bf16Isa::Avx512Bf16 => "avx512-bf16",
            Bf16Isa::AmxBf16 => "amx-bf16",
            Bf16Isa::NeonBfmmla => "neon-bfmmla",
        }
    }

    /// The kernel, if `cpu` can run it.
    pub fn kernel(self, cpu: &Cpu) -> Option<Bf16Kernel> {
        let kernel = match self {
            Bf16Isa::Scalar => Some(scalar::BF16),
            #[cfg(target_arch = "x86_64")]
            Bf16Isa::Avx512Bf16 if cpu.avx512_bf16 => Some(avx512_bf16::KERNEL),
            #[cfg(target_arch = "x86_64")]
            Bf16Isa::AmxBf16 if cpu.amx_bf16 => Some(amx_bf16::KERNEL),
            #[cfg(target_arch = "aarch64")]
            Bf16Isa::NeonBfmmla if cpu.bf16 => Some(neon_bf16::KERNEL),
            _ => None,
        };
        kernel.map(|k| k.fitted_to(cpu))
    }
}

/// The int8 micro-kernels, fastest last.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum I8Isa {
    /// Plain Rust, the reference (exact i32 sums).
    Scalar,
    /// AVX2 `vpmaddubsw` with the weights' signs moved onto the activations (CPUs without VNNI).
    Avx2,
    /// AVX512-VNNI `vpdpbusd` (activations offset to unsigned, corrected by the weight sums).
    Avx512Vnni,
    /// AMX-INT8 `tdpbssd` tiles.
    AmxInt8,
    /// AVX-VNNI `vpdpbusd` on ymm (VEX; Alder Lake and other CPUs without AVX-512).
    AvxVnni,
    /// aarch64 FEAT_DotProd `sdot`.
    NeonSdot,
    /// aarch64 FEAT_I8MM `smmla`.
    NeonI8mm,
}

impl I8Isa {
    /// Fastest last within each architecture.
    pub const ALL: [I8Isa; 7] =
        [I8Isa::Scalar, I8Isa::Avx2, I8Isa::AvxVnni, I8Isa::Avx512Vnni, I8Isa::AmxInt8, I8Isa::NeonSdot, I8Isa::NeonI8mm];

    pub fn name(self) -> &'static str {
        match self {
            I8Isa::Scalar => "scalar",
            I8Isa::Avx2 => "avx2",
            I8Isa::Avx512Vnni => "avx512-vnni",
            I8Isa::AmxInt8 => "amx-int8",
            I8Isa::AvxVnni => "avx-vnni",
            I8Isa::NeonSdot => "neon-sdot",
            I8Isa::NeonI8mm => "neon-i8mm",
        }
    }

    /// The kernel, if `cpu` can run it.
    pub fn kernel(self, cpu: &Cpu) -> Option<I8Kernel> {
        let kernel = match self {
            I8Isa::Scalar => Some(scalar::I8),
            #[cfg(target_arch = "x86_64")]
            I8Isa::Avx2 if cpu.avx2 => Some(avx2::KERNEL),
            #[cfg(target_arch = "x86_64")]
            I8Isa::Avx512Vnni if cpu.avx512_vnni => Some(avx512_vnni::KERNEL),
            #[cfg(target_arch = "x86_64")]
            I8Isa::AmxInt8 if cpu.amx_int8 => Some(amx_int8::KERNEL),
            #[cfg(target_arch = "x86_64")]
            I8Isa::AvxVnni if cpu.avx_vnni => Some(avx_vnni::KERNEL),
            #[cfg(target_arch = "aarch64")]
            I8Isa::NeonSdot if cpu.dotprod => Some(neon_sdot::KERNEL),
            #[cfg(target_arch = "aarch64")]
            I8Isa::NeonI8mm if cpu.i8mm => Some(neon_i8mm::KERNEL),
            _ => None,
        };
        kernel.map(|k| k.fitted_to(cpu))
    }
}

// ---------------------------------------------------------------------------------------
// Packed weights
// ---------------------------------------------------------------------------------------

/// Weights rounded to bf16 once, in the pair layout (see the module docs).
#[derive(Debug, Clone, Copy)]
pub struct PackedBf16<'a> {
    pub n: usize,
    pub k: usize,
    kgroup: usize,
    data: &'a [u16],
}

/// Elements (u16) of the packed bf16 weights of an `n × k` matrix.
pub const fn packed_bf16_len(n: usize, k: usize) -> usize {
    round_up(n, NR) * round_up(k, BF16_KB)
}

/// Rounds `w` (f32 or f16; rows = outputs) to bf16 into `dst` ([`packed_bf16_len`] elements),
/// in the pair layout of the x86 kernels and the scalar one.
pub fn pack_bf16<'a>(w: &Matrix<'_>, dst: &'a mut [u16]) -> Result<PackedBf16<'a>> {
    pack_bf16_grouped(w, 1, dst, 2)
}

/// [`pack_bf16`] in the layout `kernel` reads.
pub fn pack_bf16_for<'a>(kernel: &Bf16Kernel, w: &Matrix<'_>, dst: &'a mut [u16]) -> Result<PackedBf16<'a>> {
    pack_bf16_grouped(w, 1, dst, kernel.kgroup)
}

/// Torch's K index of element `kk` of a tap-major row (`kk = tap · cin + ci`, torch's
/// `ci · taps + tap`), for convolutions whose im2col rows are gathered tap-major.
const fn torch_k(kk: usize, taps: usize, k: usize) -> usize {
    if taps <= 1 {
        kk
    } else {
        let cin = k / taps;
        (kk % cin) * taps + kk / cin
    }
}

fn check_taps(w: &Matrix<'_>, taps: usize, what: &'static str) -> Result<()> {
    if taps == 0 || (taps > 1 && (w.k_major || !w.cols.is_multiple_of(taps))) {
        return Err(Error::BadInput { what });
    }
    Ok(())
}

/// [`pack_bf16_for`] with K permuted from torch's `(ci, tap)` order to `(tap, ci)` (`taps`
/// kernel taps; 1: no permutation), for convolutions whose rows are gathered tap-major.
pub fn pack_bf16_taps<'a>(kernel: &Bf16Kernel, w: &Matrix<'_>, taps: usize, dst: &'a mut [u16]) -> Result<PackedBf16<'a>> {
    pack_bf16_grouped(w, taps, dst, kernel.kgroup)
}

/// `[panel][k / g][16][g]`; `g` divides [`BF16_KB`]; K permuted over `taps` (1: none).
fn pack_bf16_grouped<'a>(w: &Matrix<'_>, taps: usize, dst: &'a mut [u16], g: usize) -> Result<PackedBf16<'a>> {
    if matches!(w.data, WeightData::I8 { .. }) {
        return Err(Error::BadInput { what: "lowp::pack_bf16: int8 weights run on the int8 path" });
    }
    check_taps(w, taps, "lowp::pack_bf16: tap-major weights must be row-major with K a multiple of the taps")?;
    let (n, k) = (w.rows, w.cols);
    let len = packed_bf16_len(n, k);
    check_len("lowp::pack_bf16: destination", len, dst.len())?;
    let kp = round_up(k, BF16_KB);
    let dst = &mut dst[..len];
    match (w.data, taps, w.k_major) {
        (WeightData::F32(d), 1, false) if d.len() >= n * k => {
            pack_bf16_rows(d, |x| x, n, k, kp, g, dst);
            return Ok(PackedBf16 { n, k, kgroup: g, data: dst });
        }
        (WeightData::F16(d), 1, false) if d.len() >= n * k => {
            pack_bf16_rows(d, |x| x.to_f32(), n, k, kp, g, dst);
            return Ok(PackedBf16 { n, k, kgroup: g, data: dst });
        }
        _ => {}
    }
    // `max(1)`: with K = 0 there is nothing to pack (and a chunk size must not be 0).
    for (p, panel) in dst.chunks_exact_mut((kp * PANEL).max(1)).enumerate() {
        for (j, pair) in panel.chunks_exact_mut(g).enumerate() {
            // `pair` holds K values g·(j / 16) .. +g of output 16·p + j % 16.
            let (col, kk) = (p * PANEL + j % PANEL, g * (j / PANEL));
            for (i, v) in pair.iter_mut().enumerate() {
                let inside = col < n && kk + i < k;
                *v = if inside { bf16::from_f32(w.at(col, torch_k(kk + i, taps, k))).to_bits() } else { 0 };
            }
        }
    }
    Ok(PackedBf16 { n, k, kgroup: g, data: dst })
}

/// [`pack_bf16_grouped`] for row-major f32 / f16 weights in torch's K order (the transformer blocks':
/// ~95% of a model's values): each output row read as a slice, `g` values at a time, instead of
/// one `Matrix::at` dispatch per value — packing is what `ivggt run --compute bf16` waits for
/// before the first frame (~1.2 G values for the published model; ~5 ns a value that way). The
/// same values in the same slots, so the same bits.
fn pack_bf16_rows<T: Copy>(d: &[T], widen: impl Fn(T) -> f32, n: usize, k: usize, kp: usize, g: usize, dst: &mut [u16]) {
    for (p, panel) in dst.chunks_exact_mut((kp * PANEL).max(1)).enumerate() {
        for r in 0..PANEL {
            let col = p * PANEL + r;
            let row = if col < n { &d[col * k..(col + 1) * k] } else { &[] };
            for (kb, slot) in panel.chunks_exact_mut(PANEL * g).enumerate() {
                let src = row.get(kb * g..).unwrap_or(&[]);
                for (i, v) in slot[r * g..(r + 1) * g].iter_mut().enumerate() {
                    *v = src.get(i).map_or(0, |x| bf16::from_f32(widen(*x)).to_bits());
                }
            }
        }
    }
}

/// int8 weights in the quad layout, their per-output sums and scales.
#[derive(Debug, Clone, Copy)]
pub struct PackedI8<'a> {
    pub n: usize,
    pub k: usize,
    kgroup: usize,
    q: &'a [i8],
    sums: &'a [i32],
    scale: &'a [f32],
}

/// Bytes of the packed int8 weights of an `n × k` matrix, and entries of its sums.
pub const fn packed_i8_len(n: usize, k: usize) -> (usize, usize) {
    (round_up(n, NR) * round_up(k, I8_KB), round_up(n, NR))
}

/// Repacks int8 weights (either orientation) into `q` and `sums` ([`packed_i8_len`]), in the
/// quad layout of the x86 kernels, the scalar one and SDOT.
pub fn pack_i8<'a>(w: &Matrix<'a>, q: &'a mut [i8], sums: &'a mut [i32]) -> Result<PackedI8<'a>> {
    pack_i8_grouped(w, 1, q, sums, 4)
}

/// [`pack_i8`] in the layout `kernel` reads.
pub fn pack_i8_for<'a>(kernel: &I8Kernel, w: &Matrix<'a>, q: &'a mut [i8], sums: &'a mut [i32]) -> Result<PackedI8<'a>> {
    pack_i8_grouped(w, 1, q, sums, kernel.kgroup)
}

/// [`pack_i8_for`] with K permuted to tap-major order (see [`pack_bf16_taps`]).
pub fn pack_i8_taps<'a>(kernel: &I8Kernel, w: &Matrix<'a>, taps: usize, q: &'a mut [i8], sums: &'a mut [i32]) -> Result<PackedI8<'a>> {
    pack_i8_grouped(w, taps, q, sums, kernel.kgroup)
}

/// `[panel][k / g][16][g]`; `g` divides [`I8_KB`]; K permuted over `taps` (1: none).
fn pack_i8_grouped<'a>(w: &Matrix<'a>, taps: usize, q: &'a mut [i8], sums: &'a mut [i32], g: usize) -> Result<PackedI8<'a>> {
    let WeightData::I8 { q: src, scale } = w.data else {
        return Err(Error::BadInput { what: "lowp::pack_i8: weights must be int8" });
    };
    check_taps(w, taps, "lowp::pack_i8: tap-major weights must be row-major with K a multiple of the taps")?;
    let (n, k) = (w.rows, w.cols);
    if k > MAX_K {
        return Err(Error::BadInput { what: "lowp::pack_i8: K above 131072 could overflow i32" });
    }
    let (len, nsum) = packed_i8_len(n, k);
    check_len("lowp::pack_i8: destination", len, q.len())?;
    check_len("lowp::pack_i8: sums", nsum, sums.len())?;
    check_len("lowp::pack_i8: weight scales", n, scale.len())?;
    check_len("lowp::pack_i8: weight values", n * k, src.len())?;
    let kp = round_up(k, I8_KB);
    let (q, sums) = (&mut q[..len], &mut sums[..nsum]);
    sums.fill(0);
    for (p, panel) in q.chunks_exact_mut((kp * PANEL).max(1)).enumerate() {
        for (j, quad) in panel.chunks_exact_mut(g).enumerate() {
            let (col, kk) = (p * PANEL + j % PANEL, g * (j / PANEL));
            for (i, v) in quad.iter_mut().enumerate() {
                let inside = col < n && kk + i < k;
                let tk = torch_k(kk + i, taps, k);
                let at = if w.k_major { tk * n + col } else { col * k + tk };
                *v = if inside { src[at] } else { 0 };
                sums[col] += *v as i32;
            }
        }
    }
    Ok(PackedI8 { n, k, kgroup: g, q, sums, scale })
}

/// A weight matrix packed for one precision, with the micro-kernel it runs on: what a packed
/// `Linear` carries, so that a call site need not know the precision.
#[derive(Debug, Clone, Copy)]
pub enum PackedGemm<'a> {
    Bf16(PackedBf16<'a>, Bf16Kernel),
    I8(PackedI8<'a>, I8Kernel),
}

impl PackedGemm<'_> {
    /// The micro-kernel's name (`"amx-bf16"`, ...).
    pub fn kernel_name(&self) -> &'static str {
        match self {
            PackedGemm::Bf16(_, k) => k.name(),
            PackedGemm::I8(_, k) => k.name(),
        }
    }

    /// Outputs and inputs of the matrix.
    pub fn shape(&self) -> (usize, usize) {
        match self {
            PackedGemm::Bf16(w, _) => (w.n, w.k),
            PackedGemm::I8(w, _) => (w.n, w.k),
        }
    }

    /// `y = x · Wᵀ + b` ([`matmul_bf16`] or [`matmul_i8`]).
    #[allow(clippy::too_many_arguments)]
    pub fn matmul(&self, par: &dyn Parallel, x: &[f32], m: usize, bias: Option<&[f32]>, y: &mut [f32], ldy: usize, scratch: &mut [f32]) -> Result<()> {
        self.matmul_then(par, x, m, bias, &Epilogue::None, y, ldy, scratch)
    }

    /// `y = x · Wᵀ + b`, each finished row segment then finished by `ep` while it is in L1
    /// (bit-identical to [`Self::matmul`] followed by [`Epilogue::apply_rows`]).
    #[allow(clippy::too_many_arguments)]
    pub fn matmul_then(
        &self,
        par: &dyn Parallel,
        x: &[f32],
        m: usize,
        bias: Option<&[f32]>,
        ep: &Epilogue<'_>,
        y: &mut [f32],
        ldy: usize,
        scratch: &mut [f32],
    ) -> Result<()> {
        match self {
            PackedGemm::Bf16(w, k) => matmul_bf16_then(par, k, x, m, w, bias, ep, y, ldy, scratch),
            PackedGemm::I8(w, k) => matmul_i8_then(par, k, x, m, w, bias, ep, y, ldy, scratch),
        }
    }

    /// The same on rows from `src` (an im2col gather), in blocks of as many rows as `scratch`
    /// holds converted (at least [`MR`]), so a convolution's large M needs no more scratch
    /// than the f32 GEMM's.
    pub fn matmul_rows(&self, par: &dyn Parallel, src: &dyn RowSource, bias: Option<&[f32]>, y: &mut [f32], ldy: usize, scratch: &mut [f32]) -> Result<()> {
        let (m, k) = (src.rows(), src.cols());
        let per_block = |rows| match self {
            PackedGemm::Bf16(..) => bf16_scratch_len(rows, k),
            PackedGemm::I8(..) => i8_scratch_len(rows, k),
        };
        // The scratch of a block grows linearly in its rows (a multiple of MR).
        let per_mr = per_block(MR).max(1);
        let block = (scratch.len() / per_mr).max(1) * MR;
        check_len("lowp: row-block scratch", per_mr, scratch.len())?;
        src.validate()?;
        let mut r0 = 0;
        while r0 < m {
            let rows = block.min(m - r0);
            let part = Offset { src, r0, rows };
            let y = &mut y[r0 * ldy..];
            match self {
                PackedGemm::Bf16(w, kern) => matmul_bf16_rows(par, kern, &part, w, bias, y, ldy, scratch)?,
                PackedGemm::I8(w, kern) => matmul_i8_rows(par, kern, &part, w, bias, y, ldy, scratch)?,
            }
            r0 += rows;
        }
        Ok(())
    }
}

/// Rows `r0 .. r0 + rows` of another source.
struct Offset<'s> {
    src: &'s dyn RowSource,
    r0: usize,
    rows: usize,
}

impl RowSource for Offset<'_> {
    fn rows(&self) -> usize {
        self.rows
    }
    fn cols(&self) -> usize {
        self.src.cols()
    }
    fn row_segment(&self, r: usize, k0: usize, dst: &mut [f32]) {
        self.src.row_segment(self.r0 + r, k0, dst)
    }
}

/// f32 values a row is read in: one segment per call of [`RowSource::row_segment`].
const SEGMENT: usize = 64;

// ---------------------------------------------------------------------------------------
// Drivers
// ---------------------------------------------------------------------------------------

/// Scratch (f32 elements) for [`matmul_bf16`]: the `m` rows converted to bf16.
pub const fn bf16_scratch_len(m: usize, k: usize) -> usize {
    (round_up(m, MR) * round_up(k, BF16_KB)).div_ceil(2)
}

/// Scratch (f32 elements) for [`matmul_i8`]: the quantised rows and their scales.
pub const fn i8_scratch_len(m: usize, k: usize) -> usize {
    (round_up(m, MR) * round_up(k, I8_KB)).div_ceil(4) + m
}

/// Fills the `mp` operand rows of `a` (`kp` elements each) in parallel, `row(r, dst)` once per
/// row: the activation conversion both precisions run before their loop nest.
fn pack_rows<T: Send>(par: &dyn Parallel, a: &mut [T], mp: usize, kp: usize, row: &(dyn Fn(usize, &mut [T]) + Sync)) {
    let rows = SharedMut::new(a);
    let tasks = par.threads().clamp(1, mp);
    par.run(tasks, &|t| {
        for r in split_range(mp, tasks, t) {
            // SAFETY: task `t` owns rows `split_range(.., t)`, disjoint across tasks.
            row(r, unsafe { rows.slice(r * kp..(r + 1) * kp) });
        }
    });
}

/// A driver's conversion of one row: `row(r, emit)` (see [`pack_segments`]); also how a
/// caller hands rows it quantised itself ([`matmul_i8_emitted`]).
pub type RowWriter<'a, T> = dyn Fn(usize, &mut dyn FnMut(usize, &[T])) + Sync + 'a;

/// Fills the `mp` operand rows of `a` (`kp` elements each; row-major, or the tile layout of
/// [`Tile`] if `tiled`) in parallel over blocks of [`MR`] rows (contiguous in both layouts):
/// `row(r, emit)` hands row `r`'s values by `emit(k0, values)` in consecutive segments from
/// `k0 = 0`, each a multiple of 64 bytes long except the row's last; the rest up to `kp` is
/// zeroed (all of it for a row that emits nothing: the padding rows).
fn pack_segments<T: Copy + Default + Send>(
    par: &dyn Parallel,
    a: &mut [T],
    mp: usize,
    kp: usize,
    tiled: bool,
    row: &RowWriter<'_, T>,
) {
    let g = 64 / core::mem::size_of::<T>();
    // Where 64 bytes of K of row `rr` of a block start, from K index `kk` (a multiple of `g`).
    let at = |rr: usize, kk: usize| if tiled { kk * MR + rr * g } else { rr * kp + kk };
    let nb = mp / MR;
    let blocks = SharedMut::new(a);
    let tasks = par.threads().clamp(1, nb);
    par.run(tasks, &|t| {
        for b in split_range(nb, tasks, t) {
            // SAFETY: task `t` owns blocks `split_range(.., t)`, disjoint across tasks.
            let blk = unsafe { blocks.slice(b * MR * kp..(b + 1) * MR * kp) };
            for rr in 0..MR {
                let mut done = 0;
                row(b * MR + rr, &mut |k0: usize, vals: &[T]| {
                    // Recomputed here, not captured: this closure is called through `dyn`, so a
                    // captured `g` is a load and the 64-byte copies below became `memcpy` calls.
                    let g = 64 / core::mem::size_of::<T>();
                    for (j, part) in vals.chunks(g).enumerate() {
                        let kk = k0 + j * g;
                        if kk >= kp {
                            break;
                        }
                        let dst = &mut blk[at(rr, kk)..][..g];
                        if part.len() == g {
                            // Both lengths the constant `g`: inlined moves, not a `memmove` call.
                            dst.copy_from_slice(part);
                        } else {
                            dst[..part.len()].copy_from_slice(part);
                            dst[part.len()..].fill(T::default());
                        }
                        done = kk + g;
                    }
                });
                for kk in (done..kp).step_by(g) {
                    blk[at(rr, kk)..][..g].fill(T::default());
                }
            }
        }
    });
}

/// `y = bf16(x) · Wᵀ + b` on `kernel`: `x` is `m` dense f32 rows of `w.k`, `y` rows at stride
/// `ldy`. Rows are converted in parallel, then the column blocks are split over `par`.
#[allow(clippy::too_many_arguments)]
pub fn matmul_bf16(
    par: &dyn Parallel,
    kernel: &Bf16Kernel,
    x: &[f32],
    m: usize,
    w: &PackedBf16<'_>,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    matmul_bf16_then(par, kernel, x, m, w, bias, &Epilogue::None, y, ldy, scratch)
}

/// [`matmul_bf16`] with `ep` applied to each finished row segment in the driver's write-out
/// (bias first, then `ep`: the same arithmetic as `ep.apply_rows` after the product).
#[allow(clippy::too_many_arguments)]
pub fn matmul_bf16_then(
    par: &dyn Parallel,
    kernel: &Bf16Kernel,
    x: &[f32],
    m: usize,
    w: &PackedBf16<'_>,
    bias: Option<&[f32]>,
    ep: &Epilogue<'_>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    check_len("lowp: input rows", m * w.k, x.len())?;
    bf16_rows(par, kernel, &Dense::new(x, m, w.k), Some(x), w, bias, ep, y, ldy, scratch)
}

/// [`matmul_bf16`] on the rows of `src` (all of them converted into `scratch` at once).
#[allow(clippy::too_many_arguments)]
pub fn matmul_bf16_rows(
    par: &dyn Parallel,
    kernel: &Bf16Kernel,
    src: &dyn RowSource,
    w: &PackedBf16<'_>,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    bf16_rows(par, kernel, src, None, w, bias, &Epilogue::None, y, ldy, scratch)
}

#[allow(clippy::too_many_arguments)]
/// `dense`: `src`'s rows as one slice when they are, converted from there (a `row_segment`
/// copy cost 5% of the GEMM's time).
fn bf16_rows(
    par: &dyn Parallel,
    kernel: &Bf16Kernel,
    src: &dyn RowSource,
    dense: Option<&[f32]>,
    w: &PackedBf16<'_>,
    bias: Option<&[f32]>,
    ep: &Epilogue<'_>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    let (n, k, m) = (w.n, w.k, src.rows());
    check_io(src, k, n, bias, y, ldy)?;
    ep.validate(m, n)?;
    if !bf16_ready(kernel, w, m, scratch)? {
        return Ok(());
    }
    let kp = round_up(k, BF16_KB);
    let mp = round_up(m, MR);
    let a: &mut [u16] = &mut bytemuck::cast_slice_mut(scratch)[..mp * kp];
    let conv = kernel.convert;
    pack_segments(par, a, mp, kp, kernel.tiled, &|r, emit| {
        let (mut seg, mut out) = ([0f32; SEGMENT], [0u16; SEGMENT]);
        for k0 in (0..if r < m { k } else { 0 }).step_by(SEGMENT) {
            let len = SEGMENT.min(k - k0);
            let vals = match dense {
                Some(x) => &x[r * k + k0..][..len],
                None => {
                    src.row_segment(r, k0, &mut seg[..len]);
                    &seg[..len]
                }
            };
            conv.bf16_segment(vals, &mut out);
            emit(k0, &out[..len]);
        }
    });
    bf16_product(par, kernel, a, m, w, bias, ep, y, ldy);
    Ok(())
}

/// A convolution's im2col row `r` at tap `t`: its `cin` bf16 channels, or `None` (padding).
pub type TapRows<'a> = dyn Fn(usize, usize) -> Option<&'a [u16]> + Sync + 'a;

/// [`matmul_bf16_rows`] on `m` im2col rows of `taps` runs of `cin` (a multiple of 32) bf16
/// values each, `tap(r, t)` (from a map converted once): the runs are copied into the operand
/// layout as they are, with no conversion per tap.
#[allow(clippy::too_many_arguments)]
pub fn matmul_bf16_taps(
    par: &dyn Parallel,
    kernel: &Bf16Kernel,
    m: usize,
    cin: usize,
    tap: &TapRows<'_>,
    w: &PackedBf16<'_>,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    let (n, k) = (w.n, w.k);
    if cin == 0 || !cin.is_multiple_of(BF16_KB) || !k.is_multiple_of(cin) {
        return Err(Error::BadInput { what: "lowp::matmul_bf16_taps: taps are not whole 64-byte runs of K" });
    }
    check_out(m, n, bias, y, ldy)?;
    if !bf16_ready(kernel, w, m, scratch)? {
        return Ok(());
    }
    // A padding tap is `cin` zeros, emitted 64 bytes at a time (`pack_segments` zero-fills only
    // after a row's last run, so the gap must be written).
    const ZEROS: [u16; BF16_KB] = [0; BF16_KB];
    let (kp, mp, taps) = (round_up(k, BF16_KB), round_up(m, MR), k / cin);
    let a: &mut [u16] = &mut bytemuck::cast_slice_mut(scratch)[..mp * kp];
    pack_segments(par, a, mp, kp, kernel.tiled, &|r, emit| {
        if r >= m {
            return;
        }
        for tp in 0..taps {
            match tap(r, tp) {
                Some(run) => emit(tp * cin, &run[..cin]),
                None => (0..cin).step_by(BF16_KB).for_each(|c| emit(tp * cin + c, &ZEROS)),
            }
        }
    });
    bf16_product(par, kernel, a, m, w, bias, &Epilogue::None, y, ldy);
    Ok(())
}

/// A caller's quantisation of one int8 row: `row(r, emit)` emits row `r`'s values (segments as
/// [`RowWriter`]'s, multiples of 64) and returns its scale `s_r`.
pub type I8RowWriter<'a> = dyn Fn(usize, &mut dyn FnMut(usize, &[i8])) -> f32 + Sync + 'a;

/// [`matmul_i8_rows`] on `m` rows of `w.k` values that the caller quantises itself (a
/// convolution taking each im2col row's maximum from per-pixel maxima instead of a second
/// gather): `row(r, emit)` as [`I8RowWriter`].
#[allow(clippy::too_many_arguments)]
pub fn matmul_i8_emitted(
    par: &dyn Parallel,
    kernel: &I8Kernel,
    m: usize,
    row: &I8RowWriter<'_>,
    w: &PackedI8<'_>,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    let (n, k) = (w.n, w.k);
    check_out(m, n, bias, y, ldy)?;
    if !i8_ready(kernel, w, m, scratch)? {
        return Ok(());
    }
    let (a, sa) = i8_operands(scratch, m, k);
    {
        let scales = SharedMut::new(&mut *sa);
        pack_segments(par, a, round_up(m, MR), round_up(k, I8_KB), kernel.tiled, &|r, emit| {
            if r < m {
                let s = row(r, emit);
                // SAFETY: `pack_segments` hands each row `r` to exactly one call, so scale `r` too.
                unsafe { scales.slice(r..r + 1)[0] = s };
            }
        });
    }
    i8_product(par, kernel, a, sa, m, w, bias, &Epilogue::None, y, ldy);
    Ok(())
}

/// `y = quant(x) · Wᵀ + b` with int8 arithmetic on `kernel` (see the module docs).
#[allow(clippy::too_many_arguments)]
pub fn matmul_i8(
    par: &dyn Parallel,
    kernel: &I8Kernel,
    x: &[f32],
    m: usize,
    w: &PackedI8<'_>,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    matmul_i8_then(par, kernel, x, m, w, bias, &Epilogue::None, y, ldy, scratch)
}

/// [`matmul_i8`] with `ep` applied to each finished row segment (as [`matmul_bf16_then`]).
#[allow(clippy::too_many_arguments)]
pub fn matmul_i8_then(
    par: &dyn Parallel,
    kernel: &I8Kernel,
    x: &[f32],
    m: usize,
    w: &PackedI8<'_>,
    bias: Option<&[f32]>,
    ep: &Epilogue<'_>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    check_len("lowp: input rows", m * w.k, x.len())?;
    let (n, k) = (w.n, w.k);
    check_io(&Dense::new(x, m, k), k, n, bias, y, ldy)?;
    ep.validate(m, n)?;
    if !i8_ready(kernel, w, m, scratch)? {
        return Ok(());
    }
    let (a, sa) = i8_operands(scratch, m, k);
    quantise_dense_rows(par, kernel, x, m, k, a, sa, &|_, row| kernel.convert.amax(row));
    i8_product(par, kernel, a, sa, m, w, bias, ep, y, ldy);
    Ok(())
}

/// Quantises `m` dense rows of `k` values (`x`) into the operand `a`, in `kernel`'s layout, and
/// their scales into `sa`; row `r`'s quantiser maximum is `row_max(r, row)` (the row's own
/// maximum, or one its producer recorded).
#[allow(clippy::too_many_arguments)]
pub(super) fn quantise_dense_rows(
    par: &dyn Parallel,
    kernel: &I8Kernel,
    x: &[f32],
    m: usize,
    k: usize,
    a: &mut [i8],
    sa: &mut [f32],
    row_max: &(dyn Fn(usize, &[f32]) -> f32 + Sync),
) {
    let scales = SharedMut::new(sa);
    let conv = kernel.convert;
    pack_segments(par, a, round_up(m, MR), round_up(k, I8_KB), kernel.tiled, &|r, emit| {
        if r >= m {
            return;
        }
        let row = &x[r * k..(r + 1) * k];
        let (s, inv) = row_scales(row_max(r, row));
        let mut out = [0i8; SEGMENT];
        for (j, seg) in row.chunks(SEGMENT).enumerate() {
            conv.quantise_segment(seg, inv, &mut out);
            emit(j * SEGMENT, &out[..seg.len()]);
        }
        // SAFETY: `pack_segments` hands each row `r` to exactly one call, so scale `r` too.
        unsafe { scales.slice(r..r + 1)[0] = s };
    });
}

/// [`matmul_i8`] on the rows of `src`: each row read twice in segments (its maximum, then its
/// quantised values), so no f32 copy of a row is needed.
#[allow(clippy::too_many_arguments)]
pub fn matmul_i8_rows(
    par: &dyn Parallel,
    kernel: &I8Kernel,
    src: &dyn RowSource,
    w: &PackedI8<'_>,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    let (n, k, m) = (w.n, w.k, src.rows());
    check_io(src, k, n, bias, y, ldy)?;
    if !i8_ready(kernel, w, m, scratch)? {
        return Ok(());
    }
    let (a, sa) = i8_operands(scratch, m, k);
    {
        let scales = SharedMut::new(&mut *sa);
        let conv = kernel.convert;
        pack_segments(par, a, round_up(m, MR), round_up(k, I8_KB), kernel.tiled, &|r, emit| {
            if r >= m {
                return;
            }
            let (mut seg, mut out) = ([0f32; SEGMENT], [0i8; SEGMENT]);
            // The maximum of the partial maxima (NaN-free) is the row's, exactly.
            let mut amax = 0f32;
            for k0 in (0..k).step_by(SEGMENT) {
                let seg = &mut seg[..SEGMENT.min(k - k0)];
                src.row_segment(r, k0, seg);
                amax = amax.max(conv.amax(seg));
            }
            let (s, inv) = row_scales(amax);
            for k0 in (0..k).step_by(SEGMENT) {
                let seg = &mut seg[..SEGMENT.min(k - k0)];
                src.row_segment(r, k0, seg);
                conv.quantise_segment(seg, inv, &mut out);
                emit(k0, &out[..seg.len()]);
            }
            // SAFETY: `pack_segments` hands each row `r` to exactly one call, so scale `r` too.
            unsafe { scales.slice(r..r + 1)[0] = s };
        });
    }
    i8_product(par, kernel, a, sa, m, w, bias, &Epilogue::None, y, ldy);
    Ok(())
}

/// The quantised rows and their scales, carved from the scratch.
fn i8_operands(scratch: &mut [f32], m: usize, k: usize) -> (&mut [i8], &mut [f32]) {
    let (kp, mp) = (round_up(k, I8_KB), round_up(m, MR));
    let (qa, sa) = scratch.split_at_mut((mp * kp).div_ceil(4));
    (&mut bytemuck::cast_slice_mut(qa)[..mp * kp], &mut sa[..m])
}

/// The product of packed bf16 activations with `w`, each finished segment written by the
/// kernel's write-out (bias, then `ep`).
#[allow(clippy::too_many_arguments)]
fn bf16_product(
    par: &dyn Parallel,
    kernel: &Bf16Kernel,
    a: &[u16],
    m: usize,
    w: &PackedBf16<'_>,
    bias: Option<&[f32]>,
    ep: &Epilogue<'_>,
    y: &mut [f32],
    ldy: usize,
) {
    let wo = kernel.writeout;
    // SAFETY: the caller validated `ep` for this shape; `drive` hands each row segment to one
    // task only.
    let epilogue = |r: usize, c0: usize, acc: &[f32], dst: &mut [f32]| unsafe { wo.bf16(bias, ep, r, c0, acc, dst) };
    drive(par, kernel, a, m, round_up(w.k, BF16_KB), w.data, &[], w.n, ep, epilogue, y, ldy);
}

/// The int8 loop nest and its epilogue `y = acc · (s_r · s_w) + b`, then `ep` (validated by
/// the caller).
#[allow(clippy::too_many_arguments)]
fn i8_product(
    par: &dyn Parallel,
    kernel: &I8Kernel,
    a: &[i8],
    sa: &[f32],
    m: usize,
    w: &PackedI8<'_>,
    bias: Option<&[f32]>,
    ep: &Epilogue<'_>,
    y: &mut [f32],
    ldy: usize,
) {
    let (sw, wo) = (w.scale, kernel.writeout);
    // SAFETY: the caller validated `ep` for this shape; `drive` hands each row segment to one
    // task only.
    let epilogue = |r: usize, c0: usize, acc: &[i32], dst: &mut [f32]| unsafe { wo.i8(bias, sw, sa[r], ep, r, c0, acc, dst) };
    drive(par, kernel, a, m, round_up(w.k, I8_KB), w.q, w.sums, w.n, ep, epilogue, y, ldy);
}

/// The loop nest shared by both precisions: per task a range of 32-wide column blocks; per
/// row block, per group of column blocks, per 32 rows, per K chunk of the kernel's `kc_bytes`,
/// every block of the group, every `mr` rows. Two blockings, by whether K is one chunk:
///
/// - several chunks ([`KC_BYTES`]: 32 rows of a chunk in L1, read by every block of the
///   group): row blocks of ~512 kB of packed activations kept in L2, groups of [`GROUP`]
///   blocks whose accumulators live in a 16 kB buffer across the chunks, so the order of each
///   output's additions is still K order (what makes the scalar and NEON paths exact);
/// - one chunk (AMX and the x86 vector kernels: the whole K, C never leaves the registers):
///   the group's weights, ~[`MicroKernel::group_bytes`], stay in L2 while every row of the
///   activations streams past, and each block is written out as soon as it is computed (one
///   4 kB accumulator). Blocking the rows instead keeps a 512 kB activation block in L2, which
///   the stream of `y` through the same L2 evicts: 5–25 % slower on the ViT-L shapes (AMX,
///   `benches/gemm_lowp.rs`).
#[allow(clippy::too_many_arguments)]
fn drive<T: Sync, C: Copy + Default>(
    par: &dyn Parallel,
    kernel: &MicroKernel<T, C>,
    a: &[T],
    m: usize,
    kp: usize,
    w: &[T],
    wsum: &[i32],
    n: usize,
    ep: &Epilogue<'_>,
    epilogue: impl Fn(usize, usize, &[C], &mut [f32]) + Sync,
    y: &mut [f32],
    ldy: usize,
) {
    let mp = round_up(m, MR);
    let blocks = n.div_ceil(NR);
    let elem = core::mem::size_of::<T>();
    // `max(1)`: `step_by` refuses 0 (with K = 0 no chunk runs and `c` stays zero).
    let kc = if kernel.kc_bytes == 0 { kp.max(1) } else { kernel.kc_bytes / elem };
    let one_chunk = kc >= kp;
    let (rows_per_block, group_len) = if one_chunk {
        (mp, (kernel.group_bytes / (NR * kp * elem).max(1)).max(1))
    } else {
        ((A_BLOCK_BYTES / (kp * elem).max(1) / MR * MR).max(MR), GROUP)
    };
    // A kernel that prefetches its own output covers `OUT_ROWS_PER_STEP` rows per K step of
    // its (last) chunk; rows beyond that (small K) are asked for by the driver.
    let own = if kernel.prefetches_out { OUT_ROWS_PER_STEP * ((kp - kp.saturating_sub(1) / kc * kc) * elem / 64) } else { 0 };
    let tasks = par.threads().clamp(1, blocks);
    let out = SharedMut::new(y);
    let kernel = *kernel;
    // `y` dead (`Epilogue::residual_only`): each segment is finished in a buffer in L1 and `y`
    // is neither stored to nor prefetched.
    let store = ep.stores_output();
    par.run(tasks, &|t| {
        let mut c = [C::default(); GROUP * MR * NR];
        let mine = split_range(blocks, tasks, t);
        // Writes block `cb`'s rows r0.. from its accumulators, `c`'s first MR × NR.
        let write_out = |c: &[C], r0: usize, cb: usize| {
            let c0 = cb * NR;
            let cols = NR.min(n - c0);
            let mut sink = [0f32; NR];
            for r in r0..(r0 + MR).min(m) {
                let dst = if store {
                    // SAFETY: columns c0..c0+cols of row r belong to this task only.
                    unsafe { out.slice(r * ldy + c0..r * ldy + c0 + cols) }
                } else {
                    &mut sink[..cols]
                };
                epilogue(r, c0, &c[(r - r0) * NR..][..cols], dst);
            }
        };
        // Asks for the lines of rows r0.. that the write-out stores to in `cols` (and the
        // residual it updates), so their misses overlap the products instead of stalling the
        // epilogue: rows of `y` are `ldy` apart, a stride no hardware prefetcher follows, and
        // the stores were a quarter of the GEMM's time.
        let prefetch = |r0: usize, cols: core::ops::Range<usize>| {
            for r in r0..(r0 + MR).min(m) {
                if store && r - r0 >= own {
                    cache::prefetch_write_range(out.ptr_at(r * ldy + cols.start), cols.len());
                }
                ep.prefetch_segment(r, cols.start, cols.len());
            }
        };
        // SAFETY: `kernel` came from `*Isa::kernel`, which checked that this CPU runs it.
        unsafe { (kernel.begin)() };
        for mb in (0..mp).step_by(rows_per_block) {
            for g0 in mine.clone().step_by(group_len) {
                let group = g0..(g0 + group_len).min(mine.end);
                let cols = group.start * NR..(group.end * NR).min(n);
                for r0 in (mb..(mb + rows_per_block).min(mp)).step_by(MR) {
                    if !one_chunk {
                        prefetch(r0, cols.clone());
                    }
                    // No clearing of `c`: the first chunk of each block overwrites it, and with
                    // K = 0 (no chunk) it keeps its initial zeros.
                    for k0 in (0..kp).step_by(kc) {
                        for (j, cb) in group.clone().enumerate() {
                            // One chunk: every block in the first buffer, written out at once,
                            // and its lines asked for just before (a group's at once were a
                            // burst of up to a thousand prefetches).
                            let at = if one_chunk { 0 } else { j * MR * NR };
                            if one_chunk {
                                prefetch(r0, cb * NR..(cb * NR + NR).min(n));
                            }
                            for rr in (0..MR).step_by(kernel.mr) {
                                let tile = Tile {
                                    a: if kernel.tiled {
                                        a[r0 * kp + k0 * MR..].as_ptr()
                                    } else {
                                        a[(r0 + rr) * kp + k0..].as_ptr()
                                    },
                                    lda: kp,
                                    w: w[cb * NR * kp + k0 * PANEL..].as_ptr(),
                                    wpanel: kp * PANEL,
                                    kc: kc.min(kp - k0),
                                    accumulate: k0 > 0,
                                    c: c[at + rr * NR..].as_mut_ptr(),
                                    out: if kernel.prefetches_out && store && k0 + kc >= kp {
                                        out.ptr_at(r0 * ldy + cb * NR)
                                    } else {
                                        core::ptr::null()
                                    },
                                    out_ld: ldy * core::mem::size_of::<f32>(),
                                    out_rows: (MR.min(m - r0)).min(own),
                                    wsum: if wsum.is_empty() {
                                        core::ptr::null()
                                    } else {
                                        wsum[cb * NR..].as_ptr()
                                    },
                                };
                                // SAFETY: rows r0+rr.. +mr of `a` exist (padded to MR, which mr
                                // divides), the two panels of block cb exist (N padded to NR),
                                // the chunk is within kp (a multiple of 64 bytes, as kc is), and
                                // `c` holds mr × NR from there.
                                unsafe { (kernel.tile)(&tile) };
                            }
                            if one_chunk {
                                write_out(&c, r0, cb);
                            }
                        }
                    }
                    // With K = 0 no chunk ran: every block is its zeros plus the epilogue.
                    if kp == 0 || !one_chunk {
                        for (j, cb) in group.clone().enumerate() {
                            write_out(&c[if one_chunk { 0 } else { j * MR * NR }..], r0, cb);
                        }
                    }
                }
            }
        }
        // SAFETY: pairs with `begin` on this thread.
        unsafe { (kernel.end)() };
    });
}

/// What every bf16 entry checks after its shapes: the scratch for `m` rows, and weights packed
/// in the kernel's layout. `Ok(false)`: nothing to compute (`m` or N is 0).
fn bf16_ready(kernel: &Bf16Kernel, w: &PackedBf16<'_>, m: usize, scratch: &[f32]) -> Result<bool> {
    check_len("lowp::matmul_bf16: scratch", bf16_scratch_len(m, w.k), scratch.len())?;
    if w.kgroup != kernel.kgroup {
        return Err(Error::BadInput { what: "lowp::matmul_bf16: weights packed for another kernel's layout" });
    }
    Ok(m > 0 && w.n > 0)
}

/// [`bf16_ready`] for the int8 entries.
fn i8_ready(kernel: &I8Kernel, w: &PackedI8<'_>, m: usize, scratch: &[f32]) -> Result<bool> {
    check_len("lowp::matmul_i8: scratch", i8_scratch_len(m, w.k), scratch.len())?;
    if w.kgroup != kernel.kgroup {
        return Err(Error::BadInput { what: "lowp::matmul_i8: weights packed for another kernel's layout" });
    }
    Ok(m > 0 && w.n > 0)
}

fn check_len(what: &'static str, needed: usize, got: usize) -> Result<()> {
    if got < needed {
        return Err(Error::BufferTooSmall { what, needed: needed as u64, got: got as u64 });
    }
    Ok(())
}

fn check_io(src: &dyn RowSource, k: usize, n: usize, bias: Option<&[f32]>, y: &[f32], ldy: usize) -> Result<()> {
    if src.cols() != k {
        return Err(Error::BadInput { what: "lowp: input width differs from the weights' K" });
    }
    src.validate()?;
    check_out(src.rows(), n, bias, y, ldy)
}

/// The bias and the `m` output rows of `n` at stride `ldy`.
fn check_out(m: usize, n: usize, bias: Option<&[f32]>, y: &[f32], ldy: usize) -> Result<()> {
    if let Some(b) = bias {
        check_len("lowp: bias", n, b.len())?;
    }
    if ldy < n {
        return Err(Error::BadInput { what: "lowp: output stride below the output width" });
    }
    if m > 0 {
        check_len("lowp: output", (m - 1) * ldy + n, y.len())?;
    }
    Ok(())
}
