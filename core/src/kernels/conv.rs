//! Convolutions on HWC feature maps, all lowered onto [`gemm::matmul`](super::gemm::matmul):
//! a `k x k` convolution reads its input through an im2col [`RowSource`] (gathered while the
//! GEMM packs, never materialised); a stride-`k` transposed convolution is one GEMM followed by
//! a scatter of each input pixel's `k x k` output patch.
//!
//! The im2col columns run tap-major, `(ky, kx, ci)`, whenever a pixel's channels are at least
//! as many as a kernel row's taps (every DPT convolution): each run is then one contiguous
//! slice of the HWC map, and the GEMM permutes the weights' K while it packs them. With fewer
//! channels (the RGB patch embedding) the columns keep torch's `(ci, ky, kx)` order, whose runs
//! are a kernel row of one channel.
//!
//! The `*_relu_in` forms convolve `relu(x)`, applying the ReLU as rows are gathered, so the DPT
//! residual units need no pass over their maps to activate them.
//!
//! A layer whose weights were packed for bf16 or int8 compute (`Linear::packed`, in the order
//! [`conv_taps`] names) runs on the low-precision driver instead, reading the same im2col rows.
//! [`conv2d_staged`] gives such a layer a stage for its input map: bf16 converts the map once
//! (not once per tap, 9 times) and copies the converted taps (`lowp::matmul_bf16_taps`), int8
//! takes each pixel's maximum once and reads each row once (not twice); products narrower than
//! a column block per thread split their rows over the threads instead. Both bit-identical to
//! [`conv2d`].
//!
//! A narrow stride-1 layer (outputs at most one column block, the DPT's 128 → 32 at full
//! resolution) is packed with its taps as output rows instead, `[tap][cout] × cin`
//! ([`packs_taps_as_outputs`]): [`conv2d_tap_outputs`] converts each input pixel once into a
//! 1×1 product of `k·k·cout` columns and adds each output's taps from its neighbours' columns,
//! where the im2col mapping converted `k·k·cin` values per output row for one column block.

use super::gemm::{gemm_scratch_len, matmul, matmul_tap_major, Dense, RowSource};
use super::lowp::{self, PackedGemm, MR, NR};
use crate::error::{Error, Result};
use crate::parallel::{split_range, Parallel, Sequential, SharedMut};
use crate::weights::Linear;

/// Geometry of a square-kernel convolution on an `h x w x cin` HWC map.
#[derive(Clone, Copy, Debug)]
pub struct ConvShape {
    pub h: usize,
    pub w: usize,
    pub cin: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
}

impl ConvShape {
    pub const fn out_hw(&self) -> (usize, usize) {
        (
            (self.h + 2 * self.pad - self.k) / self.stride + 1,
            (self.w + 2 * self.pad - self.k) / self.stride + 1,
        )
    }
}

/// The im2col view with columns `(ci, ky, kx)`, as torch lays out the weights.
struct Im2col<'a> {
    x: &'a [f32],
    s: ConvShape,
    ow: usize,
    rows: usize,
}

/// The im2col view with columns `(ky, kx, ci)`: runs are contiguous channel slices.
struct Im2colTapMajor<'a>(Im2col<'a>);

/// Another source's rows with ReLU applied as they are gathered: a convolution of `relu(x)`
/// without a pass over the map to write it (the DPT residual units' activations).
struct Relu<S>(S);

impl<S: RowSource> RowSource for Relu<S> {
    fn rows(&self) -> usize {
        self.0.rows()
    }
    fn cols(&self) -> usize {
        self.0.cols()
    }
    fn row_segment(&self, r: usize, k0: usize, dst: &mut [f32]) {
        self.0.row_segment(r, k0, dst);
        super::act::relu(dst);
    }
    fn pack_rows(&self, r0: usize, rows: usize, k0: usize, kc: usize, dst: &mut [f32], ld: usize) {
        self.0.pack_rows(r0, rows, k0, kc, dst, ld);
        for i in 0..rows {
            super::act::relu(&mut dst[i * ld..i * ld + kc]);
        }
    }
    fn validate(&self) -> Result<()> {
        self.0.validate()
    }
}

impl RowSource for Im2colTapMajor<'_> {
    fn rows(&self) -> usize {
        self.0.rows
    }
    fn cols(&self) -> usize {
        self.0.cols()
    }
    /// One run per kernel tap: the tap's input pixel is found once, and the run is either a
    /// plain copy of its channels or zeros (padding).
    fn row_segment(&self, r: usize, k0: usize, dst: &mut [f32]) {
        let Im2col { x, s, ow, .. } = self.0;
        let (k, cin) = (s.k, s.cin);
        let (oy, ox) = (r / ow, r % ow);
        let (mut tap, mut ci) = (k0 / cin, k0 % cin);
        let mut i = 0;
        while i < dst.len() {
            let run = (cin - ci).min(dst.len() - i);
            let out = &mut dst[i..i + run];
            // Padded coordinates: the image pixel is (iy - pad, ix - pad).
            let (iy, ix) = (oy * s.stride + tap / k, ox * s.stride + tap % k);
            if iy < s.pad || iy - s.pad >= s.h || ix < s.pad || ix - s.pad >= s.w {
                out.fill(0.0);
            } else {
                let at = ((iy - s.pad) * s.w + ix - s.pad) * cin + ci;
                out.copy_from_slice(&x[at..at + run]);
            }
            i += run;
            ci = 0;
            tap += 1;
        }
    }
    fn validate(&self) -> Result<()> {
        self.0.validate()
    }
}

impl RowSource for Im2col<'_> {
    fn rows(&self) -> usize {
        self.rows
    }
    fn cols(&self) -> usize {
        self.s.cin * self.s.k * self.s.k
    }
    /// Walks the columns as runs of consecutive `kx` (one kernel row of one channel): the run's
    /// input row is found once, and only its ends can fall into the padding, so the inner loop
    /// is a plain strided copy with no division or bounds test per element.
    fn row_segment(&self, r: usize, k0: usize, dst: &mut [f32]) {
        let s = &self.s;
        let (k, cin, w) = (s.k, s.cin, s.w);
        let (oy, ox) = (r / self.ow, r % self.ow);
        let (mut ci, rem) = (k0 / (k * k), k0 % (k * k));
        let (mut ky, mut kx) = (rem / k, rem % k);
        // Input coordinates of kernel tap (0, 0), shifted by the padding so they stay unsigned.
        let y0 = oy * s.stride;
        let x0 = ox * s.stride;
        let mut i = 0;
        while i < dst.len() {
            let run = (k - kx).min(dst.len() - i);
            let out = &mut dst[i..i + run];
            let iy = y0 + ky; // padded coordinate: the image row is iy - pad
            if iy < s.pad || iy - s.pad >= s.h {
                out.fill(0.0);
            } else {
                let row = &self.x[(iy - s.pad) * w * cin..(iy - s.pad + 1) * w * cin];
                // Taps j of the run read padded column x0 + kx + j; in-image ones are lo..hi.
                let first = x0 + kx;
                let lo = s.pad.saturating_sub(first).min(run);
                let hi = (s.pad + w).saturating_sub(first).clamp(lo, run);
                out[..lo].fill(0.0);
                out[hi..].fill(0.0);
                if hi > lo {
                    let start = (first + lo - s.pad) * cin + ci;
                    let src = row[start..].iter().step_by(cin);
                    for (d, v) in out[lo..hi].iter_mut().zip(src) {
                        *d = *v;
                    }
                }
            }
            i += run;
            kx = 0;
            ky += 1;
            if ky == k {
                ky = 0;
                ci += 1;
            }
        }
    }
    fn validate(&self) -> Result<()> {
        if self.x.len() < self.s.h * self.s.w * self.s.cin {
            return Err(Error::BadInput {
                what: "conv2d: input shorter than h*w*cin",
            });
        }
        Ok(())
    }
}

/// `out[oy, ox, co] = conv(x)`, `out` HWC with `conv.out_dim()` channels.
pub fn conv2d(
    par: &dyn Parallel,
    x: &[f32],
    s: ConvShape,
    conv: &Linear<'_>,
    out: &mut [f32],
    scratch: &mut [f32],
) -> Result<()> {
    conv2d_impl(par, x, s, conv, out, scratch, false)
}

/// [`conv2d`] of `relu(x)`, the ReLU applied while the rows are gathered (`x` is not written):
/// bit-identical to a ReLU pass followed by [`conv2d`].
pub fn conv2d_relu_in(par: &dyn Parallel, x: &[f32], s: ConvShape, conv: &Linear<'_>, out: &mut [f32], scratch: &mut [f32]) -> Result<()> {
    conv2d_impl(par, x, s, conv, out, scratch, true)
}

/// Sends `src` (ReLU'd as gathered if `relu`) to the packed driver or the f32 GEMM; `taps` is
/// the f32 GEMM's K permutation (0: none, torch's order).
#[allow(clippy::too_many_arguments)] // the convolution's operands plus its two gather choices
fn run_rows<S: RowSource>(par: &dyn Parallel, src: S, conv: &Linear<'_>, taps: usize, out: &mut [f32], scratch: &mut [f32], relu: bool) -> Result<()> {
    if relu {
        run_src(par, &Relu(src), conv, taps, out, scratch)
    } else {
        run_src(par, &src, conv, taps, out, scratch)
    }
}

fn run_src(par: &dyn Parallel, src: &dyn RowSource, conv: &Linear<'_>, taps: usize, out: &mut [f32], scratch: &mut [f32]) -> Result<()> {
    match (&conv.packed, taps) {
        // Packed weights (bf16 / int8 compute) were packed in the order `conv_taps` names.
        (Some(p), _) => p.matmul_rows(par, src, conv.b, out, conv.out_dim(), scratch),
        (None, 0) => matmul(par, src, &conv.w, conv.b, out, conv.out_dim(), scratch),
        (None, t) => matmul_tap_major(par, src, &conv.w, t, conv.b, out, conv.out_dim(), scratch),
    }
}

fn check_conv(x: &[f32], s: ConvShape, conv: &Linear<'_>) -> Result<()> {
    if x.len() < s.h * s.w * s.cin
        || s.k == 0
        || s.cin == 0
        || conv.in_dim() != s.cin * s.k * s.k
        || s.stride == 0
        || s.h + 2 * s.pad < s.k
        || s.w + 2 * s.pad < s.k
    {
        return Err(Error::BadInput {
            what: "conv2d: input does not match the convolution",
        });
    }
    Ok(())
}

fn conv2d_impl(par: &dyn Parallel, x: &[f32], s: ConvShape, conv: &Linear<'_>, out: &mut [f32], scratch: &mut [f32], relu: bool) -> Result<()> {
    check_conv(x, s, conv)?;
    let (oh, ow) = s.out_hw();
    let src = Im2col {
        x,
        s,
        ow,
        rows: oh * ow,
    };
    if gathers_tap_major(s.cin, s.k) && !conv.w.k_major {
        run_rows(par, Im2colTapMajor(src), conv, s.k * s.k, out, scratch, relu)
    } else {
        run_rows(par, src, conv, 0, out, scratch, relu)
    }
}

/// Stage (f32 elements) that [`conv2d_staged`] uses for an `h × w × cin` input: the map in
/// bf16 (whose int8 per-pixel maxima are fewer).
pub const fn conv_stage_len(h: usize, w: usize, cin: usize) -> usize {
    (h * w * cin).div_ceil(2)
}

/// [`conv2d`] (of `relu(x)` if `relu`) with `stage` for a packed layer's input map. bf16: the
/// map converted once (ReLU'd first), the im2col rows gathered from it already converted;
/// int8: each pixel's maximum taken once, so a row's quantiser maximum is the maximum of its
/// taps' (exactly the maximum over the row) and its values are read once, not twice. Outputs
/// fewer than two column blocks wide (32 channels) split their rows over the threads, since
/// the driver splits columns. Bit-identical to [`conv2d`] / [`conv2d_relu_in`]; a layer that
/// is not packed, gathers in torch's order, has channels that are not whole 64-byte segments,
/// or a `stage` shorter than [`conv_stage_len`] runs as they do. An f32 (unpacked) stride-1
/// layer with channels enough runs Winograd F(2×2, 3×3) in the stage when it holds
/// `winograd::work_len(cin, cout, 64)` ([`super::winograd`]: not bit-identical, within the
/// bound `tests/winograd.rs` derives).
#[allow(clippy::too_many_arguments)] // conv2d's operands plus the stage and the input ReLU
pub fn conv2d_staged(par: &dyn Parallel, x: &[f32], s: ConvShape, conv: &Linear<'_>, out: &mut [f32], scratch: &mut [f32], stage: &mut [f32], relu: bool) -> Result<()> {
    check_conv(x, s, conv)?;
    let tap_major = gathers_tap_major(s.cin, s.k) && !conv.w.k_major;
    let (cin, kk, px) = (s.cin, s.k * s.k, s.h * s.w);
    let (oh, ow) = s.out_hw();
    let (m, n, k) = (oh * ow, conv.out_dim(), cin * kk);
    // The input pixel of output row `r`'s tap `t`, or None in the padding.
    let pixel = |r: usize, t: usize| -> Option<usize> {
        let (iy, ix) = ((r / ow) * s.stride + t / s.k, (r % ow) * s.stride + t % s.k);
        (iy >= s.pad && iy - s.pad < s.h && ix >= s.pad && ix - s.pad < s.w).then(|| (iy - s.pad) * s.w + ix - s.pad)
    };
    match &conv.packed {
        Some(PackedGemm::Bf16(w, kern)) if tap_major && cin.is_multiple_of(32) && stage.len() >= conv_stage_len(s.h, s.w, cin) => {
            let map: &mut [u16] = &mut bytemuck::cast_slice_mut(stage)[..px * cin];
            let cv = kern.converter();
            crate::parallel::for_row_chunks(par, map, cin, &|pixels, dst| {
                let mut seg = [0f32; 64];
                for (src, dst) in x[pixels.start * cin..pixels.end * cin].chunks(64).zip(dst.chunks_mut(64)) {
                    let seg = &mut seg[..src.len()];
                    seg.copy_from_slice(src);
                    if relu {
                        super::act::relu(seg);
                    }
                    cv.bf16_segment(seg, dst);
                }
            });
            let map: &[u16] = map;
            let tap = |r: usize, t: usize| pixel(r, t).map(|p| &map[p * cin..(p + 1) * cin]);
            row_blocks(par, m, n, lowp::bf16_scratch_len(MR, k), out, scratch, &|par, r0, rows, y, scratch| {
                lowp::matmul_bf16_taps(par, kern, rows, cin, &|r, t| tap(r0 + r, t), w, conv.b, y, n, scratch)
            })
        }
        Some(PackedGemm::I8(w, kern)) if tap_major && cin.is_multiple_of(64) && stage.len() >= px => {
            let cv = kern.converter();
            // Each pixel's maximum, as the driver takes a row's: of 64-value segments, from 0.
            // Split by image rows whatever the map's size: the work is `cin` values a pixel,
            // which `for_row_chunks`' threshold (counting the maxima) would not see.
            let amax = SharedMut::new(&mut stage[..px]);
            let tasks = par.threads().clamp(1, s.h);
            par.run(tasks, &|t| {
                let rows = split_range(s.h, tasks, t);
                // SAFETY: the tasks' image rows, hence pixels, are disjoint.
                let dst = unsafe { amax.slice(rows.start * s.w..rows.end * s.w) };
                let mut seg = [0f32; 64];
                for (p, d) in (rows.start * s.w..rows.end * s.w).zip(dst.iter_mut()) {
                    let mut a = 0f32;
                    for src in x[p * cin..(p + 1) * cin].chunks(64) {
                        let seg = &mut seg[..src.len()];
                        seg.copy_from_slice(src);
                        if relu {
                            super::act::relu(seg);
                        }
                        a = a.max(cv.amax(seg));
                    }
                    *d = a;
                }
            });
            let amax: &[f32] = &stage[..px];
            let amax: &[f32] = amax;
            const ZEROS: [i8; 64] = [0; 64];
            let row = |r: usize, emit: &mut dyn FnMut(usize, &[i8])| -> f32 {
                let a = (0..kk).fold(0f32, |a, t| a.max(pixel(r, t).map_or(0.0, |p| amax[p])));
                let (scale, inv) = lowp::row_scales(a);
                let mut q = [0i8; 64];
                for t in 0..kk {
                    match pixel(r, t) {
                        Some(p) => {
                            for (j, src) in x[p * cin..(p + 1) * cin].chunks(64).enumerate() {
                                // Quantised from the map itself, the ReLU after: `inv >= 0`, so
                                // q(max(x, 0)) = max(q(x), 0) (NaN: both 0), without a copy.
                                cv.quantise_segment(src, inv, &mut q);
                                if relu {
                                    q.iter_mut().for_each(|v| *v = (*v).max(0));
                                }
                                emit(t * cin + 64 * j, &q[..src.len()]);
                            }
                        }
                        None => (0..cin).step_by(64).for_each(|c| emit(t * cin + c, &ZEROS)),
                    }
                }
                scale
            };
            row_blocks(par, m, n, lowp::i8_scratch_len(MR, k), out, scratch, &|par, r0, rows, y, scratch| {
                lowp::matmul_i8_emitted(par, kern, rows, &|r, emit| row(r0 + r, emit), w, conv.b, y, n, scratch)
            })
        }
        // f32, stride 1: Winograd F(2×2, 3×3) in the stage (its weights transformed there),
        // when it holds them and a block of tiles, and the channels are enough that the
        // products it saves (∝ cin·cout a tile) outweigh its transforms (∝ cin + cout).
        None if super::winograd::applies(&s, conv) && cin * n >= WINOGRAD_MIN_CHANNELS * (cin + n) && stage.len() >= super::winograd::work_len(cin, n, WINOGRAD_MIN_TILES) => {
            super::winograd::conv2d(par, x, s, conv, relu, out, stage, scratch)
        }
        _ => conv2d_impl(par, x, s, conv, out, scratch, relu),
    }
}

/// The fewest tiles a Winograd block may have: below this its 16 GEMMs are too short to
/// amortise their packing.
const WINOGRAD_MIN_TILES: usize = 64;

/// The least `cin·cout / (cin + cout)` for which Winograd beats the direct convolution: on
/// Sapphire Rapids 256→256 and 256→128 gain 1.3-1.5×, 128→32 (518x392, the output conv)
/// loses 1.4× (`benches/winograd.rs`).
const WINOGRAD_MIN_CHANNELS: usize = 64;

/// Whether a stride-1 `k × k` convolution to `cout` channels is packed with its taps as output
/// rows (see [`conv2d_tap_outputs`]): outputs of at most one column block, on which the im2col
/// mapping converts `k·k·cin` values per row for a single block of the tile unit's N.
pub const fn packs_taps_as_outputs(cout: usize, k: usize) -> bool {
    k > 1 && cout <= NR
}

/// Whether `conv` (a `k × k` layer) carries weights packed with its taps as output rows: its
/// packed shape is `k·k·cout × cin`.
pub fn packed_as_tap_outputs(conv: &Linear<'_>, k: usize) -> bool {
    let kk = k * k;
    kk > 1 && conv.packed.as_ref().is_some_and(|p| p.shape() == (kk * conv.out_dim(), conv.in_dim() / kk))
}

/// Stage (f32 elements) that [`conv2d_tap_outputs`] needs on `threads` threads for `s` (stride
/// 1) to `cout` channels: per thread, `k` input rows of tap products and one row's operand.
pub const fn tap_outputs_stage_len(threads: usize, s: ConvShape, cout: usize) -> usize {
    let per_mr = max_usize(lowp::bf16_scratch_len(MR, s.cin), lowp::i8_scratch_len(MR, s.cin));
    threads * (s.k * s.w * s.k * s.k * cout + s.w.div_ceil(MR) * per_mr)
}

const fn max_usize(a: usize, b: usize) -> usize {
    if a > b {
        a
    } else {
        b
    }
}

/// Largest kernel [`conv2d_tap_outputs`] takes (its per-row table of input rows is on the stack).
const MAX_K: usize = 8;

/// A stride-1 convolution (of `relu(x)` if `relu`) whose packed weights hold its taps as output
/// rows, `W'[t·cout + co][ci] = W[co][ci][t]` ([`packed_as_tap_outputs`]): per input image row,
/// the product `P = x_row · W'ᵀ` (each pixel converted once, `k·k·cout` columns), then
/// `out[oy, ox] = ((b + P₀) + P₁) + …` over the taps `t = (ky, kx)` in order, `P_t` read at
/// input pixel `(oy + ky − pad, ox + kx − pad)` when it is in the image (zero padding adds
/// nothing). The image rows of the output are split over the threads, each keeping the last `k`
/// input rows' products in its part of `stage` ([`tap_outputs_stage_len`]).
///
/// Not bit-identical to [`conv2d_staged`]: bf16 sums each tap's `cin` products on the tile
/// unit, then the taps in f32 (within the same `γ · Σ|a·b|` bound, with `cin + k·k + 1` terms
/// for `k·k·cin`); int8 quantises each input pixel with its own scale instead of each im2col
/// row with its window's largest one (a finer grid: a pixel's maximum is at most its window's).
#[allow(clippy::too_many_arguments)] // conv2d's operands plus the stage and the input ReLU
pub fn conv2d_tap_outputs(par: &dyn Parallel, x: &[f32], s: ConvShape, conv: &Linear<'_>, out: &mut [f32], stage: &mut [f32], relu: bool) -> Result<()> {
    check_conv(x, s, conv)?;
    let (k, kk, cin, n) = (s.k, s.k * s.k, s.cin, conv.out_dim());
    let p = match &conv.packed {
        Some(p) if s.stride == 1 && k <= MAX_K && packed_as_tap_outputs(conv, k) => p,
        _ => return Err(Error::BadInput { what: "conv2d_tap_outputs: needs stride 1, k <= 8 and weights packed with their taps as outputs" }),
    };
    if conv.b.is_some_and(|b| b.len() < n) {
        return Err(Error::BadInput { what: "conv2d_tap_outputs: bias shorter than the outputs" });
    }
    let (oh, ow) = s.out_hw();
    if out.len() < oh * ow * n {
        return Err(Error::BufferTooSmall { what: "conv output", needed: (oh * ow * n) as u64, got: out.len() as u64 });
    }
    let per_task = tap_outputs_stage_len(1, s, n);
    if stage.len() < per_task {
        return Err(Error::BufferTooSmall { what: "conv: tap-output stage", needed: per_task as u64, got: stage.len() as u64 });
    }
    const MAX_TASKS: usize = 8;
    let tasks = par.threads().min(oh).min(stage.len() / per_task).clamp(1, MAX_TASKS);
    let (nn, w) = (kk * n, s.w);
    let row_len = w * nn;
    let (outs, parts) = (SharedMut::new(&mut out[..oh * ow * n]), SharedMut::new(stage));
    let mut errs: [Option<Error>; MAX_TASKS] = [const { None }; MAX_TASKS];
    let errors = SharedMut::new(&mut errs[..]);
    par.run(tasks, &|t| {
        let rows = split_range(oh, tasks, t);
        // SAFETY: task `t` owns its output rows, its part of the stage and its error slot.
        let (out, part, err) = unsafe { (outs.slice(rows.start * ow * n..rows.end * ow * n), parts.slice(t * per_task..(t + 1) * per_task), errors.slice(t..t + 1)) };
        let (ring, gs) = part.split_at_mut(k * row_len);
        // Input row `iy`'s products, in ring slot `iy % k`: `k` consecutive rows are live.
        let product = |iy: usize, ring: &mut [f32], gs: &mut [f32]| -> Result<()> {
            let xs = &x[iy * w * cin..(iy + 1) * w * cin];
            let dst = &mut ring[(iy % k) * row_len..][..row_len];
            if relu {
                p.matmul_rows(&Sequential, &Relu(Dense::new(xs, w, cin)), None, dst, nn, gs)
            } else {
                p.matmul(&Sequential, xs, w, None, dst, nn, gs)
            }
        };
        let mut run = || -> Result<()> {
            // Padded input rows `oy .. oy + k` feed output row `oy`; `next`: the first image row
            // without products yet.
            let mut next = rows.start.saturating_sub(s.pad);
            for (oy, orow) in rows.clone().zip(out.chunks_exact_mut(ow * n)) {
                while next < (oy + k).saturating_sub(s.pad).min(s.h) {
                    product(next, ring, gs)?;
                    next += 1;
                }
                // Ring offsets of kernel row ky's input row (None: padding), once per output
                // row rather than a division per tap.
                let mut base = [None; MAX_K];
                for (ky, b) in base.iter_mut().enumerate().take(k) {
                    let iy = oy + ky;
                    *b = (iy >= s.pad && iy - s.pad < s.h).then(|| ((iy - s.pad) % k) * row_len + ky * k * n);
                }
                for (ox, o) in orow.chunks_exact_mut(n).enumerate() {
                    match conv.b {
                        Some(b) => o.copy_from_slice(&b[..n]),
                        None => o.fill(0.0),
                    }
                    // Taps in order: kernel rows, then columns in the image.
                    let (kx0, kx1) = (s.pad.saturating_sub(ox), (s.w + s.pad).saturating_sub(ox).min(k));
                    for b in base[..k].iter().flatten() {
                        for kx in kx0..kx1 {
                            let at = b + (ox + kx - s.pad) * nn + kx * n;
                            for (o, v) in o.iter_mut().zip(&ring[at..at + n]) {
                                *o += *v;
                            }
                        }
                    }
                }
            }
            Ok(())
        };
        if let Err(e) = run() {
            err[0] = Some(e);
        }
    });
    match errs.into_iter().flatten().next() {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// A product's `m` rows of `n` outputs into `out` (stride `n`) by `run(par, r0, rows, y,
/// scratch)` on blocks of as many rows as `scratch` holds (`per_mr` per [`MR`] rows). The
/// driver splits the columns over the threads; outputs narrower than one block per thread get
/// a row range per thread instead (each with its part of `scratch`, run on that thread).
type BlockRun<'a> = dyn Fn(&dyn Parallel, usize, usize, &mut [f32], &mut [f32]) -> Result<()> + Sync + 'a;

fn row_blocks(par: &dyn Parallel, m: usize, n: usize, per_mr: usize, out: &mut [f32], scratch: &mut [f32], run: &BlockRun<'_>) -> Result<()> {
    if scratch.len() < per_mr {
        return Err(Error::BufferTooSmall { what: "conv: row-block scratch", needed: per_mr as u64, got: scratch.len() as u64 });
    }
    if out.len() < m * n {
        return Err(Error::BufferTooSmall { what: "conv output", needed: (m * n) as u64, got: out.len() as u64 });
    }
    let serial = |par: &dyn Parallel, rows: core::ops::Range<usize>, out: &mut [f32], scratch: &mut [f32]| -> Result<()> {
        let block = (scratch.len() / per_mr).max(1) * MR;
        let mut r0 = rows.start;
        while r0 < rows.end {
            let len = block.min(rows.end - r0);
            run(par, r0, len, &mut out[(r0 - rows.start) * n..(r0 - rows.start + len) * n], scratch)?;
            r0 += len;
        }
        Ok(())
    };
    const MAX_TASKS: usize = 8;
    let tasks = par.threads().min(m.div_ceil(MR)).min(scratch.len() / per_mr).min(MAX_TASKS);
    if n.div_ceil(NR) >= par.threads() || tasks < 2 {
        return serial(par, 0..m, out, scratch);
    }
    let part = scratch.len() / tasks;
    let (outs, parts) = (SharedMut::new(&mut out[..m * n]), SharedMut::new(scratch));
    let mut errs: [Option<Error>; MAX_TASKS] = [const { None }; MAX_TASKS];
    let errors = SharedMut::new(&mut errs[..]);
    par.run(tasks, &|t| {
        let blocks = split_range(m.div_ceil(MR), tasks, t);
        let rows = (blocks.start * MR).min(m)..(blocks.end * MR).min(m);
        // SAFETY: task `t` owns its rows of `out`, its part of the scratch and its error slot.
        let (out, scratch, err) = unsafe { (outs.slice(rows.start * n..rows.end * n), parts.slice(t * part..(t + 1) * part), errors.slice(t..t + 1)) };
        if let Err(e) = serial(&Sequential, rows, out, scratch) {
            err[0] = Some(e);
        }
    });
    match errs.into_iter().flatten().next() {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// A 1×1 convolution on `pixels` HWC pixels (`conv.in_dim()` channels each): a plain product
/// of the map's rows, on the packed weights when the layer has them (bf16 / int8 compute), in
/// row blocks of `scratch`'s size, so the full-resolution maps need no larger scratch.
pub fn conv1x1(par: &dyn Parallel, x: &[f32], pixels: usize, conv: &Linear<'_>, out: &mut [f32], scratch: &mut [f32]) -> Result<()> {
    conv1x1_impl(par, x, pixels, conv, out, scratch, false)
}

/// [`conv1x1`] of `relu(x)`, the ReLU applied while the rows are read (`x` is not written).
pub fn conv1x1_relu_in(par: &dyn Parallel, x: &[f32], pixels: usize, conv: &Linear<'_>, out: &mut [f32], scratch: &mut [f32]) -> Result<()> {
    conv1x1_impl(par, x, pixels, conv, out, scratch, true)
}

fn conv1x1_impl(par: &dyn Parallel, x: &[f32], pixels: usize, conv: &Linear<'_>, out: &mut [f32], scratch: &mut [f32], relu: bool) -> Result<()> {
    if x.len() < pixels * conv.in_dim() {
        return Err(Error::BadInput { what: "conv1x1: input shorter than pixels*cin" });
    }
    let (k, n) = (conv.in_dim(), conv.out_dim());
    let src = Dense::new(&x[..pixels * k], pixels, k);
    match &conv.packed {
        // Packed: in row blocks of the scratch's size (split over the threads by rows when the
        // product is narrower than a column block per thread, as the last output conv's 2 or
        // 4 channels), each converted from the map's rows directly unless ReLU'd on the way.
        Some(p) => {
            let per_mr = match p {
                PackedGemm::Bf16(..) => lowp::bf16_scratch_len(MR, k),
                PackedGemm::I8(..) => lowp::i8_scratch_len(MR, k),
            };
            row_blocks(par, pixels, n, per_mr, out, scratch, &|par, r0, rows, y, scratch| {
                let part = &x[r0 * k..(r0 + rows) * k];
                if relu {
                    p.matmul_rows(par, &Relu(Dense::new(part, rows, k)), conv.b, y, n, scratch)
                } else {
                    p.matmul(par, part, rows, conv.b, y, n, scratch)
                }
            })
        }
        None => run_rows(par, src, conv, 0, out, scratch, relu),
    }
}

/// Whether [`conv2d`] gathers a `k × k` convolution over `cin` channels tap-major, `(ky, kx,
/// ci)`: then each run is a contiguous slice of the HWC map (for few channels, as the RGB patch
/// embedding, torch's `(ci, ky, kx)` order gathers longer runs).
pub const fn gathers_tap_major(cin: usize, k: usize) -> bool {
    cin >= k && k > 1
}

/// The K permutation a `k × k` convolution's weights are packed with for [`conv2d`]: its taps
/// when it gathers tap-major, else 1 (torch's order).
pub const fn conv_taps(cin: usize, k: usize) -> usize {
    if gathers_tap_major(cin, k) {
        k * k
    } else {
        1
    }
}

/// Scratch for [`conv_transpose`]: the GEMM's plus the unscattered product.
pub const fn conv_transpose_scratch_len(
    threads: usize,
    h: usize,
    w: usize,
    cout: usize,
    k: usize,
) -> usize {
    gemm_scratch_len(threads) + h * w * cout * k * k
}

/// `ConvTranspose2d` with `stride == kernel == k`, no padding: `out` is `(h*k) x (w*k) x cout`.
#[allow(clippy::too_many_arguments)] // the operation's own parameters, as torch names them
pub fn conv_transpose(
    par: &dyn Parallel,
    x: &[f32],
    h: usize,
    w: usize,
    ct: &Linear<'_>,
    k: usize,
    out: &mut [f32],
    scratch: &mut [f32],
) -> Result<()> {
    let cin = ct.in_dim();
    let n = ct.out_dim();
    if k == 0 || !n.is_multiple_of(k * k) || x.len() < h * w * cin {
        return Err(Error::BadInput {
            what: "conv_transpose: input does not match the layer",
        });
    }
    let cout = n / (k * k);
    if ct.b.is_some_and(|b| b.len() < cout) {
        return Err(Error::BadInput {
            what: "conv_transpose: bias shorter than cout",
        });
    }
    if out.len() < h * w * n {
        return Err(Error::BufferTooSmall {
            what: "conv_transpose output",
            needed: (h * w * n) as u64,
            got: out.len() as u64,
        });
    }
    if scratch.len() < h * w * n {
        return Err(Error::BufferTooSmall {
            what: "conv_transpose scratch",
            needed: (h * w * n) as u64,
            got: scratch.len() as u64,
        });
    }
    let (prod, gs) = scratch.split_at_mut(h * w * n);
    let src = Dense::new(&x[..h * w * cin], h * w, cin);
    match &ct.packed {
        Some(p) => p.matmul_rows(par, &src, None, prod, n, gs)?,
        None => matmul(par, &src, &ct.w, None, prod, n, gs)?,
    }
    // Column n of the product is (co, a, b) = weight layout [cin][cout][kh][kw]. Output row
    // (iy*k + a) is written left to right, so the stores are sequential; the rows are split
    // over the executor (it was serial).
    let ow = w * k;
    let kk = k * k;
    let prod: &[f32] = prod;
    crate::parallel::for_row_chunks(par, &mut out[..h * k * ow * cout], ow * cout, &|rows, chunk| {
        for (orow, oy) in chunk.chunks_exact_mut(ow * cout).zip(rows) {
            let (iy, a) = (oy / k, oy % k);
            for ix in 0..w {
                let p = &prod[(iy * w + ix) * n..(iy * w + ix + 1) * n];
                for b in 0..k {
                    let o = &mut orow[(ix * k + b) * cout..(ix * k + b + 1) * cout];
                    let taps = p[a * k + b..].iter().step_by(kk);
                    match ct.b {
                        Some(bias) => {
                            for ((o, t), bv) in o.iter_mut().zip(taps).zip(bias) {
                                *o = t + bv;
                            }
                        }
                        None => {
                            for (o, t) in o.iter_mut().zip(taps) {
                                *o = *t;
                            }
                        }
                    }
                }
            }
        }
    });
    Ok(())
}
