//! Blockwise attention over int8 KV pages on the CPU's int8 dot-product units (`vpdpbusd`:
//! AVX512-VNNI, AVX-VNNI; `sdot`/`udot`: aarch64 FEAT_DotProd), the same online-softmax
//! recurrence as [`super`] with the K and V pages read as bytes.
//!
//! The arithmetic (every path computes exactly this, so all agree bit for bit):
//! - Each query row of a head is quantised once per call like the KV rows
//!   ([`crate::kernels::kv_int8::quantise_row`]: `q ≈ q8 · s_q`), and the scores are exact integers:
//!   `x_ij = (Σ_e q8_ie · k8_je) as f32 · (s_q,i · c) · s_k,j` with `c = log2 e / √d` (base-2
//!   softmax, as the f32 kernel).
//! - Softmax statistics (running max, sum, the rescale) and the output accumulator stay f32.
//! - P·V, [`Pv::Int8`] (the default): the V row scales are folded into the weights, `p'_ij =
//!   p_ij · s_v,j`, which are quantised per (query, chunk of 64 keys) to u8 with their own scale
//!   `σ_i = max_j p'_ij / 255`; the chunk's sum `Σ_j u8(p'_ij) · v8_je` is an exact integer,
//!   added to the accumulator as `acc · σ_i`. [`Pv::F32`]: V dequantised per chunk, f32 P·V.
//!
//! Layouts: queries query-lane major as in the f32 kernel, in the VNNI layout `[d/4][16
//! lanes][4 bytes]`, so one vector holds a 4-byte group of 16 queries and meets one broadcast
//! 4-byte group of a key row. `vpdpbusd` multiplies unsigned by signed bytes, so on x86 the
//! queries are stored offset (`q8 + 128`) and `128 · Σ_e k8_je` (summed per chunk) is taken
//! back out; `sdot` is signed × signed and needs no offset. For P·V the weights are the vector
//! (`[j/4][16][4]`, u8) and the V chunk is regrouped to `[j/4][e][4]`; on aarch64, which has
//! no unsigned × signed dot without I8MM, V is offset to unsigned (`udot`) and `128 · Σ_j u8(p')`
//! taken out. All sums fit i32 exactly (|Σ| ≤ 64 · 255 · 127 per chunk, d · 255 · 127 for QK).
//!
//! Only the dot products are per instruction set; the f32 steps are one portable code path,
//! inlined into each instruction set's function (Rust never fuses `a * b + c`, so every path
//! rounds identically). [`attention_i8`] runs a chosen path (`DotIsa::Scalar` anywhere);
//! [`super::attention`] calls [`dispatch`] first, which takes int8 calls when the
//! CPU has a dot-product path and leaves everything else to the f32 kernel (which then also
//! reports every error).

use super::{exp2_lane, Heads, KvBlock, KvBlocks, KvData, RawOut};
use crate::kernels::kv_int8::quantise_row;
use crate::error::{Error, Result};
use crate::parallel::{split_range, Parallel};
use core::sync::atomic::{AtomicBool, Ordering};

/// Queries per tile: one lane each (a zmm of i32, two ymm, four NEON registers).
const LANES: usize = 16;
/// Tiles of one head that share each K/V chunk.
const TILES: usize = 4;
/// Queries per work item.
const GROUP: usize = LANES * TILES;
/// Keys per step of the recurrence (also the span of one P quantisation scale).
const KT: usize = 64;
/// Key groups of 4 per chunk.
const KQ: usize = KT / 4;
/// Largest head dimension: the QK sums (`d · 255 · 127` with the x86 offset) stay in i32.
const MAX_HEAD_DIM: usize = 65_536;
/// Largest quantised weight: u8.
const PMAX: f32 = 255.0;

/// How P·V is computed (QK always uses the int8 dot products).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pv {
    /// Weights quantised to u8 per (query, chunk), V rows' scales folded in, i32 dot products.
    Int8,
    /// V dequantised per chunk, f32 multiply-adds.
    F32,
}

/// The int8 dot-product paths.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DotIsa {
    /// Plain Rust integer loops, any target: the reference the others are tested against.
    Scalar,
    /// x86-64 AVX512-VNNI (`vpdpbusd` on zmm, 16 queries per vector), with AVX512-BW.
    Avx512Vnni,
    /// x86-64 AVX-VNNI (`vpdpbusd` on ymm, two vectors per 16 queries), with AVX2.
    AvxVnni,
    /// aarch64 `sdot` / `udot` (FEAT_DotProd), compiled in when the build enables `dotprod`.
    Sdot,
}

impl DotIsa {
    /// Every path, the reference first.
    pub const ALL: [DotIsa; 4] = [DotIsa::Scalar, DotIsa::Avx512Vnni, DotIsa::AvxVnni, DotIsa::Sdot];

    /// Whether this CPU (x86-64: detected at run time) or build (aarch64) has the path.
    pub fn is_available(self) -> bool {
        match self {
            DotIsa::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            DotIsa::Avx512Vnni => x86::features().0,
            #[cfg(target_arch = "x86_64")]
            DotIsa::AvxVnni => x86::features().1,
            #[cfg(all(target_arch = "aarch64", target_feature = "dotprod"))]
            DotIsa::Sdot => true,
            #[allow(unreachable_patterns)]
            _ => false,
        }
    }

    /// The fastest dot-product instructions this CPU has, or `None` (then int8 pages are
    /// dequantised per chunk by the f32 kernel; the scalar path is a reference, not faster).
    pub fn best() -> Option<DotIsa> {
        [DotIsa::Avx512Vnni, DotIsa::Sdot, DotIsa::AvxVnni].into_iter().find(|i| i.is_available())
    }

    /// The kernel's name, as `info` prints it.
    pub fn name(self) -> &'static str {
        match self {
            DotIsa::Scalar => "int8-scalar",
            DotIsa::Avx512Vnni => "avx512-vnni",
            DotIsa::AvxVnni => "avx-vnni",
            DotIsa::Sdot => "neon-sdot",
        }
    }
}

/// Scratch (f32 elements) of one task, `None` if it overflows. Within
/// [`super::attention_scratch_len`] for every `head_dim` ≥ 8, so callers size
/// scratch once for both kernels.
const fn per_task(d: usize) -> Option<usize> {
    // Queries (bytes) and their scales, accumulators, max and sum, scores, key sums and scales,
    // regrouped V (bytes), quantised weights (bytes), a dequantised V chunk (or V's scales),
    // one query row (bytes), alignment slack.
    let Some(gd) = GROUP.checked_mul(d) else { return None };
    let Some(kd) = KT.checked_mul(d) else { return None };
    let fixed = 3 * GROUP + KT * LANES + 2 * KT + KT * LANES / 4 + 16;
    // gd/4 + gd + kd/4 + kd + d/4 + 1, without overflow: each term is at most gd + kd.
    let Some(var) = (gd / 4 + kd / 4 + d / 4 + 1).checked_add(gd) else { return None };
    let Some(var) = var.checked_add(kd) else { return None };
    var.checked_add(fixed)
}

/// Scratch (f32 elements) [`attention_i8`] needs for `threads` tasks.
pub const fn attention_i8_scratch_len(threads: usize, head_dim: usize) -> usize {
    match per_task(head_dim) {
        Some(p) => threads.saturating_mul(p),
        None => usize::MAX,
    }
}

/// The hook of [`super::AttentionKernel::run`]: runs the call on `isa` (the path the kernel
/// named, `None` where the CPU has none) and returns its result when every block is int8 and
/// the call is well formed; `None` otherwise (the f32 kernel then runs it, or reports what is
/// wrong).
#[allow(clippy::too_many_arguments)]
pub fn dispatch(
    isa: Option<DotIsa>,
    par: &dyn Parallel,
    shape: Heads,
    q: &[f32],
    q_stride: usize,
    kv: &dyn KvBlocks,
    out: &mut [f32],
    out_stride: usize,
    scratch: &mut [f32],
) -> Option<Result<()>> {
    let isa = isa?;
    if shape.n == 0 || shape.heads == 0 || shape.head_dim == 0 {
        return None;
    }
    let mut int8 = true;
    let mut keys = 0usize;
    kv.for_each_block(&mut |b| {
        int8 &= matches!(b.k, KvData::I8 { .. });
        keys = keys.saturating_add(b.len);
    });
    if !int8 || keys == 0 || check(shape, q, q_stride, kv, out, out_stride, scratch.len(), par.threads()).is_err() {
        return None;
    }
    Some(attention_i8(isa, Pv::Int8, par, shape, q, q_stride, kv, out, out_stride, scratch))
}

/// Why a call cannot run here (the f32 kernel's messages, so both kernels refuse alike).
#[allow(clippy::too_many_arguments)]
fn check(
    shape: Heads,
    q: &[f32],
    q_stride: usize,
    kv: &dyn KvBlocks,
    out: &[f32],
    out_stride: usize,
    scratch: usize,
    threads: usize,
) -> Result<()> {
    let Heads { n, heads, head_dim: d } = shape;
    let bad = |what| Err(Error::BadInput { what });
    if !d.is_multiple_of(4) || d > MAX_HEAD_DIM {
        return bad("attention_i8: head_dim must be a multiple of 4, at most 65536");
    }
    super::check_rows(shape, q.len(), q_stride, out.len(), out_stride)?;
    let mut ok = true;
    kv.for_each_block(&mut |b| ok &= block_ok(b, heads, d));
    if !ok {
        return bad("attention_i8: KV block is not int8 or shorter than its strides imply");
    }
    let items = n.div_ceil(GROUP).saturating_mul(heads);
    let tasks = threads.max(1).min(items);
    let needed = attention_i8_scratch_len(tasks, d);
    if scratch < needed {
        return Err(Error::BufferTooSmall { what: "attention_i8 scratch", needed: needed as u64, got: scratch as u64 });
    }
    Ok(())
}

/// An int8 block whose every row lies inside its slices, starts on a multiple of `d` and has
/// its scale.
fn block_ok(b: &KvBlock<'_>, heads: usize, d: usize) -> bool {
    let (KvData::I8 { q: kq, scale: ks }, KvData::I8 { q: vq, scale: vs }) = (b.k, b.v) else {
        return false;
    };
    if b.len == 0 {
        return true;
    }
    let last = (b.len - 1)
        .checked_mul(b.token_stride)
        .and_then(|v| v.checked_add((heads - 1).checked_mul(b.head_stride)?))
        .and_then(|v| v.checked_add(d));
    let rows = |q: &[i8], s: &[f32]| s.len().checked_mul(d).is_some_and(|n| q.len() <= n);
    last.is_some_and(|v| v <= kq.len() && v <= vq.len())
        && b.token_stride.is_multiple_of(d)
        && b.head_stride.is_multiple_of(d)
        && rows(kq, ks)
        && rows(vq, vs)
}

/// `out = softmax(q · kᵀ / √d) · v` per head over int8 blocks, on a chosen dot-product path
/// (fails if the CPU lacks it) with a chosen P·V arithmetic. Same arguments and layout as
/// [`super::attention`]; `head_dim` must be a multiple of 4 and every block int8;
/// scratch is [`attention_i8_scratch_len`] (at most the f32 kernel's for `head_dim` ≥ 8).
#[allow(clippy::too_many_arguments)]
pub fn attention_i8(
    isa: DotIsa,
    pv: Pv,
    par: &dyn Parallel,
    shape: Heads,
    q: &[f32],
    q_stride: usize,
    kv: &dyn KvBlocks,
    out: &mut [f32],
    out_stride: usize,
    scratch: &mut [f32],
) -> Result<()> {
    let Heads { n, heads, head_dim: d } = shape;
    if n == 0 || heads == 0 || d == 0 {
        return Ok(());
    }
    if !isa.is_available() {
        return Err(Error::BadInput { what: "attention_i8: instruction set not supported by this CPU" });
    }
    check(shape, q, q_stride, kv, out, out_stride, scratch.len(), par.threads())?;
    let groups = n.div_ceil(GROUP);
    let items = groups * heads; // no overflow: checked in `check`
    let tasks = par.threads().max(1).min(items);
    let per = attention_i8_scratch_len(1, d);
    let ctx = Ctx {
        n,
        heads,
        d,
        q,
        q_stride,
        out: RawOut(out.as_mut_ptr()),
        out_stride,
        scale: core::f32::consts::LOG2_E / libm::sqrtf(d as f32),
        pv,
        chunk: chunk_fn(isa),
        offsets: offsets(isa),
        failed: AtomicBool::new(false),
    };
    let scr = RawOut(scratch.as_mut_ptr());
    par.run(tasks, &|t| {
        // SAFETY: task t alone uses elements [t*per, (t+1)*per) of scratch, which is at least
        // tasks*per long (checked); the borrow outlives `run`.
        let s = unsafe { core::slice::from_raw_parts_mut(scr.ptr().add(t * per), per) };
        for item in split_range(items, tasks, t) {
            // Head-major, as the f32 kernel: consecutive items reuse one head's pages.
            ctx.item(item % groups, item / groups, kv, s);
        }
    });
    if ctx.failed.load(Ordering::Relaxed) {
        return Err(Error::BadInput { what: "attention: KV blocks changed during the call" });
    }
    Ok(())
}


struct Ctx<'a> {
    n: usize,
    heads: usize,
    d: usize,
    q: &'a [f32],
    q_stride: usize,
    out: RawOut,
    out_stride: usize,
    scale: f32,
    pv: Pv,
    chunk: ChunkFn,
    /// The (query, V) byte offsets of the path (see [`offsets`]).
    offsets: (u8, u8),
    failed: AtomicBool,
}

/// One task's buffers for one item (see [`per_task`]).
struct Bufs {
    /// Queries, `[tile][d/4][LANES][4]` bytes (offset per [`Dot::Q_XOR`]).
    qt: *mut u8,
    /// `s_q · c` per query.
    sq: *mut f32,
    /// Accumulators `[tile][d][LANES]`, running max and sum `[tile][LANES]`.
    ot: *mut f32,
    m: *mut f32,
    l: *mut f32,
    /// Scores of one tile, `[KT][LANES]`: i32 dot products, then f32 weights in place.
    s: *mut f32,
    /// Per key of the chunk: `Σ_e k8` and the row scale.
    ksum: *mut i32,
    kscale: *mut f32,
    /// V chunk as groups of 4 keys, `[KQ][d][4]` bytes (offset per [`offsets`]); or V
    /// dequantised, `[KT][d]` f32.
    vt: *mut u8,
    vf: *mut f32,
    /// Quantised weights `[KQ][LANES][4]`.
    pq: *mut u8,
}

/// One chunk of `len` keys of one head: the block's int8 rows from element `first`, `stride`
/// apart (in bounds and starting on multiples of `d`: `block_ok`), and the V byte offset.
#[derive(Clone, Copy)]
struct Chunk<'a> {
    kq: &'a [i8],
    ks: &'a [f32],
    vq: &'a [i8],
    vs: &'a [f32],
    first: usize,
    stride: usize,
    len: usize,
    vx: u32,
}

type ChunkFn = unsafe fn(&Bufs, usize, usize, Pv, Chunk<'_>);

/// Stages one chunk in `b`: key sums and scales, and V as P·V reads it (regrouped bytes and
/// scales, or dequantised rows). Inlined into each path's function, so it is compiled for that
/// instruction set.
///
/// # Safety
/// `b` holds the buffers of `Ctx::item`; `c` is in bounds.
#[inline(always)]
unsafe fn stage(b: &Bufs, d: usize, pv: Pv, c: &Chunk<'_>) {
    let (len, first, stride) = (c.len, c.first, c.stride);
    // Rows start on multiples of d (block_ok): row r's scale is at r / d.
    let (srow, sstep) = (first / d, stride / d);
    for j in 0..len {
        let o = first + j * stride;
        // SAFETY: j < len <= KT, the length of ksum and kscale.
        unsafe {
            *b.ksum.add(j) = row_sum(&c.kq[o..o + d]);
            *b.kscale.add(j) = c.ks[srow + j * sstep];
        }
    }
    // SAFETY: the region holds KT*d f32; nothing else refers to it during staging.
    let vf32 = unsafe { core::slice::from_raw_parts_mut(b.vf, KT * d) };
    match pv {
        Pv::Int8 => {
            // SAFETY: the region holds KT*d bytes = KQ*d u32, 4-byte aligned (carved from f32).
            let vt32 = unsafe { core::slice::from_raw_parts_mut(b.vt.cast::<u32>(), KQ * d) };
            for g in 0..len.div_ceil(4) {
                // Rows past the chunk's end are padding: weight 0, any value (row 0).
                let row = |r: usize| {
                    let j = if 4 * g + r < len { 4 * g + r } else { 0 };
                    &c.vq[first + j * stride..][..d]
                };
                regroup(&[row(0), row(1), row(2), row(3)], c.vx, &mut vt32[g * d..(g + 1) * d]);
            }
            // The V row scales, folded into the weights by the chunk step.
            for (j, v) in vf32[..len].iter_mut().enumerate() {
                *v = c.vs[srow + j * sstep];
            }
        }
        Pv::F32 => {
            for j in 0..len {
                let o = first + j * stride;
                crate::kernels::kv_int8::dequantise_row(&c.vq[o..o + d], c.vs[srow + j * sstep], &mut vf32[j * d..(j + 1) * d]);
            }
        }
    }
}

impl Ctx<'_> {
    /// Queries `[g*GROUP, ...)` of head `h` against every key.
    fn item(&self, g: usize, h: usize, kv: &dyn KvBlocks, scratch: &mut [f32]) {
        let d = self.d;
        let q0 = g * GROUP;
        let nq = GROUP.min(self.n - q0);
        let tiles = nq.div_ceil(LANES);
        let off = scratch.as_ptr().align_offset(64).min(16);
        let rest = &mut scratch[off..];
        // Byte regions are carved as f32 runs (lengths multiples of 4 bytes: d % 4 == 0).
        let (qt, rest) = rest.split_at_mut(GROUP * d / 4);
        let (sq, rest) = rest.split_at_mut(GROUP);
        let (ot, rest) = rest.split_at_mut(GROUP * d);
        let (m, rest) = rest.split_at_mut(GROUP);
        let (l, rest) = rest.split_at_mut(GROUP);
        let (s, rest) = rest.split_at_mut(KT * LANES);
        let (ksum, rest) = rest.split_at_mut(KT);
        let (kscale, rest) = rest.split_at_mut(KT);
        let (vt, rest) = rest.split_at_mut(KQ * d);
        let (pq, rest) = rest.split_at_mut(KT * LANES / 4);
        let (vf, rest) = rest.split_at_mut(KT * d);
        let row = &mut rest[..d / 4 + 1];
        // SAFETY: `row` holds d / 4 + 1 f32, i.e. at least d bytes, and is not used otherwise.
        let row8 = unsafe { core::slice::from_raw_parts_mut(row.as_mut_ptr().cast::<i8>(), d) };
        // SAFETY: `qt` holds GROUP*d bytes; viewed as bytes only from here on.
        let qt8 = unsafe { core::slice::from_raw_parts_mut(qt.as_mut_ptr().cast::<u8>(), GROUP * d) };

        // Padding lanes are zero (score 0, finite) and never written out.
        let qxor = self.offsets.0;
        qt8.fill(qxor);
        sq.fill(0.0);
        for i in 0..nq {
            let src = &self.q[(q0 + i) * self.q_stride + h * d..][..d];
            sq[i] = quantise_row(src, row8) * self.scale;
            let dst = &mut qt8[(i / LANES) * LANES * d + (i % LANES) * 4..];
            for (e, &x) in row8.iter().enumerate() {
                dst[(e / 4) * LANES * 4 + e % 4] = x as u8 ^ qxor;
            }
        }
        ot.fill(0.0);
        m.fill(f32::NEG_INFINITY);
        l.fill(0.0);
        let bufs = Bufs {
            qt: qt8.as_mut_ptr(),
            sq: sq.as_mut_ptr(),
            ot: ot.as_mut_ptr(),
            m: m.as_mut_ptr(),
            l: l.as_mut_ptr(),
            s: s.as_mut_ptr(),
            ksum: ksum.as_mut_ptr().cast::<i32>(),
            kscale: kscale.as_mut_ptr(),
            vt: vt.as_mut_ptr().cast::<u8>(),
            vf: vf.as_mut_ptr(),
            pq: pq.as_mut_ptr().cast::<u8>(),
        };
        kv.for_each_block(&mut |b| {
            if !block_ok(b, self.heads, d) {
                self.failed.store(true, Ordering::Relaxed);
                return;
            }
            let (KvData::I8 { q: kq, scale: ks }, KvData::I8 { q: vq, scale: vs }) = (b.k, b.v) else {
                return;
            };
            let base = h * b.head_stride;
            let mut t0 = 0;
            while t0 < b.len {
                let len = KT.min(b.len - t0);
                let first = base + t0 * b.token_stride;
                let c = Chunk { kq, ks, vq, vs, first, stride: b.token_stride, len, vx: u32::from_ne_bytes([self.offsets.1; 4]) };
                // SAFETY: the chunk's rows are `len` rows of d bytes at `stride` (checked by
                // block_ok), the buffers are as split above, and `chunk` was chosen for a path
                // this CPU has.
                unsafe { (self.chunk)(&bufs, tiles, d, self.pv, c) };
                t0 += len;
            }
        });

        // SAFETY: the rows were checked against `out` (`check`), and (query, head) pairs are
        // split among tasks without overlap.
        unsafe { super::write_group(self.out, self.out_stride, q0, nq, h, d, d, ot, l) };
    }
}

/// `out[e]` = the bytes `rows[0..4][e]` as one little-endian u32, xor `x`: four V rows
/// regrouped for the P·V dot products. Blocks of 16 as arrays, which LLVM turns into vector
/// shuffles (per element it stays scalar).
#[inline(always)]
fn regroup(rows: &[&[i8]; 4], x: u32, out: &mut [u32]) {
    const B: usize = 16;
    let d = out.len();
    let mut e = 0;
    while e + B <= d {
        let r: [[i8; B]; 4] = core::array::from_fn(|k| rows[k][e..e + B].try_into().unwrap_or([0; B]));
        let mut o = [0u32; B];
        for i in 0..B {
            o[i] = u32::from_le_bytes([r[0][i] as u8, r[1][i] as u8, r[2][i] as u8, r[3][i] as u8]) ^ x;
        }
        out[e..e + B].copy_from_slice(&o);
        e += B;
    }
    for (i, o) in out.iter_mut().enumerate().skip(e) {
        *o = u32::from_le_bytes([rows[0][i] as u8, rows[1][i] as u8, rows[2][i] as u8, rows[3][i] as u8]) ^ x;
    }
}

/// `Σ row` in i32, in blocks of 16 (vectorised).
#[inline(always)]
fn row_sum(row: &[i8]) -> i32 {
    let mut acc = [0i32; 16];
    let mut blocks = row.chunks_exact(16);
    for b in &mut blocks {
        for (a, &v) in acc.iter_mut().zip(b) {
            *a += v as i32;
        }
    }
    acc.iter().sum::<i32>() + blocks.remainder().iter().map(|&v| v as i32).sum::<i32>()
}

/// The offsets (xor 0x80: signed to unsigned) each path stores queries and transposed V with:
/// `vpdpbusd` wants the left operand unsigned (queries in QK; the weights, already unsigned,
/// in P·V), `udot` both operands (V in P·V), `sdot` neither.
fn offsets(isa: DotIsa) -> (u8, u8) {
    match isa {
        DotIsa::Avx512Vnni | DotIsa::AvxVnni => (0x80, 0),
        DotIsa::Sdot => (0, 0x80),
        DotIsa::Scalar => (0, 0),
    }
}

fn chunk_fn(isa: DotIsa) -> ChunkFn {
    match isa {
        #[cfg(target_arch = "x86_64")]
        DotIsa::Avx512Vnni => x86::chunk_avx512,
        #[cfg(target_arch = "x86_64")]
        DotIsa::AvxVnni => x86::chunk_avx,
        #[cfg(all(target_arch = "aarch64", target_feature = "dotprod"))]
        DotIsa::Sdot => arm::chunk_sdot,
        _ => chunk_scalar,
    }
}

/// The dot products of one path. Both write exact integers, `LANES` per row.
///
/// # Safety
/// Implementations may use CPU extensions: only called from functions compiled with them and
/// dispatched on CPUs that have them.
unsafe trait Dot {
    /// `dots[j][lane] = Σ_e q8[lane][e] · k8[j][e]` for `j < n`: `qt` one tile's queries
    /// (`[d/4][LANES][4]`), key row `j` at `k + j * stride`, `ksum[j] = Σ_e k8[j][e]`.
    ///
    /// # Safety
    /// Pointers valid for those extents.
    unsafe fn qk(qt: *const u8, k: *const i8, stride: usize, ksum: *const i32, n: usize, d: usize, dots: *mut i32);
    /// `ot[e][lane] = ot[e][lane] · corr[lane] + (Σ_j pq[j][lane] · v8[j][e]) as f32 ·
    /// ps[lane]` for `e < d` (two products, then the sum: no fused multiply-add, so every path
    /// rounds as the scalar one), over `kq` groups of 4 keys: `pq` (`[kq][LANES][4]`), key
    /// group `g`'s 4 values of element `e` at `vt + (g · stride + e) · 4`.
    ///
    /// The fold into the accumulators is the paths' own: written as portable loops over
    /// `[f32; LANES]` rows, LLVM vectorised the loop over `e` instead of the lanes, with
    /// gathers and scatters (a third of the AVX512-VNNI call's time on Zen 5).
    ///
    /// # Safety
    /// Pointers valid for those extents.
    #[allow(clippy::too_many_arguments)]
    unsafe fn pv(pq: *const u8, vt: *const u8, stride: usize, kq: usize, d: usize, ot: *mut [f32; LANES], corr: &[f32; LANES], ps: &[f32; LANES]);
}

struct Scalar;

// SAFETY: plain Rust.
unsafe impl Dot for Scalar {
    unsafe fn qk(qt: *const u8, k: *const i8, stride: usize, _ksum: *const i32, n: usize, d: usize, dots: *mut i32) {
        for j in 0..n {
            for lane in 0..LANES {
                let mut acc = 0i32;
                for e in 0..d {
                    // SAFETY: the caller's extents.
                    unsafe {
                        let qv = *qt.add((e / 4) * LANES * 4 + lane * 4 + e % 4) as i8;
                        acc += qv as i32 * *k.add(j * stride + e) as i32;
                    }
                }
                // SAFETY: as above.
                unsafe { *dots.add(j * LANES + lane) = acc };
            }
        }
    }
    unsafe fn pv(pq: *const u8, vt: *const u8, stride: usize, kq: usize, d: usize, ot: *mut [f32; LANES], corr: &[f32; LANES], ps: &[f32; LANES]) {
        for e in 0..d {
            // SAFETY: the caller's extents.
            let o = unsafe { &mut *ot.add(e) };
            for lane in 0..LANES {
                let mut a = 0i32;
                for j in 0..kq * 4 {
                    // SAFETY: the caller's extents.
                    unsafe {
                        let p = *pq.add((j / 4) * LANES * 4 + lane * 4 + j % 4) as i32;
                        a += p * *vt.add(((j / 4) * stride + e) * 4 + j % 4) as i8 as i32;
                    }
                }
                o[lane] = o[lane] * corr[lane] + a as f32 * ps[lane];
            }
        }
    }
}

/// # Safety
/// See [`chunk_generic`].
unsafe fn chunk_scalar(b: &Bufs, tiles: usize, d: usize, pv: Pv, c: Chunk<'_>) {
    // SAFETY: forwarded; Scalar needs no extension.
    unsafe { chunk_generic::<Scalar>(b, tiles, d, pv, c) }
}

/// One chunk for `tiles` tiles: integer scores, the f32 online softmax, P·V.
///
/// # Safety
/// `b` holds the buffers of `Ctx::item`, `c` valid rows, and `D` is usable on this CPU.
#[inline(always)]
unsafe fn chunk_generic<D: Dot>(b: &Bufs, tiles: usize, d: usize, pv: Pv, c: Chunk<'_>) {
    // SAFETY: forwarded.
    unsafe { stage(b, d, pv, &c) };
    let n = c.len;
    let kq = n.div_ceil(4);
    let k = c.kq[c.first..].as_ptr();
    for t in 0..tiles {
        // SAFETY (whole block): every offset stays inside its buffer: qt holds TILES*LANES*d
        // bytes, ot TILES*LANES*d, m/l/sq TILES*LANES, s KT*LANES with n <= KT, pq KT*LANES
        // bytes, vt/vf KT*d, ksum/kscale KT; the dot products' contracts hold.
        unsafe {
            let m = &mut *b.m.add(t * LANES).cast::<[f32; LANES]>();
            let l = &mut *b.l.add(t * LANES).cast::<[f32; LANES]>();
            let sq = &*b.sq.add(t * LANES).cast::<[f32; LANES]>();
            D::qk(b.qt.add(t * LANES * d), k, c.stride, b.ksum, n, d, b.s.cast::<i32>());
            // The i32 dot products become base-2 scores in place: (dot · s_q c) · s_k. Rows
            // are handled as `[f32; LANES]` arrays so that LLVM sees whole vectors.
            let rows = b.s.cast::<[f32; LANES]>();
            let mut mx = *m;
            for j in 0..n {
                let dots = *rows.add(j).cast::<[i32; LANES]>();
                let kscale = *b.kscale.add(j);
                let mut x = [0.0f32; LANES];
                for i in 0..LANES {
                    x[i] = dots[i] as f32 * sq[i] * kscale;
                    mx[i] = if x[i] > mx[i] { x[i] } else { mx[i] };
                }
                rows.add(j).write(x);
            }
            let mut corr = [0.0f32; LANES];
            for i in 0..LANES {
                corr[i] = exp2_lane(m[i] - mx[i]);
            }
            let mut sum = [0.0f32; LANES];
            for j in 0..n {
                let mut x = *rows.add(j);
                for i in 0..LANES {
                    x[i] = exp2_lane(x[i] - mx[i]);
                    sum[i] += x[i];
                }
                rows.add(j).write(x);
            }
            for i in 0..LANES {
                l[i] = l[i] * corr[i] + sum[i];
            }
            *m = mx;
            let ot = b.ot.add(t * LANES * d).cast::<[f32; LANES]>();
            match pv {
                Pv::Int8 => {
                    // Weights with the V scales folded in, their per-query max and scale. A NaN
                    // (a faulty V row) reaches the scale through `nan` (NaN · 0 is NaN, x · 0 is
                    // 0), so it reaches the output as with f32 storage.
                    let mut pmax = [0.0f32; LANES];
                    let mut nan = [0.0f32; LANES];
                    for j in 0..n {
                        let v = *b.vf.add(j);
                        let mut x = *rows.add(j);
                        for i in 0..LANES {
                            x[i] *= v;
                            pmax[i] = if x[i] > pmax[i] { x[i] } else { pmax[i] };
                            nan[i] += x[i] * 0.0;
                        }
                        rows.add(j).write(x);
                    }
                    let mut ps = [0.0f32; LANES];
                    let mut inv = [0.0f32; LANES];
                    for i in 0..LANES {
                        ps[i] = pmax[i] / PMAX + nan[i];
                        inv[i] = if pmax[i] > 0.0 { PMAX / pmax[i] } else { 0.0 };
                    }
                    // Weights past the chunk's end are 0; four keys' bytes pack into one u32
                    // per lane (the `[j/4][LANES][4]` layout).
                    for j in n..kq * 4 {
                        rows.add(j).write([0.0; LANES]);
                    }
                    let pq = b.pq.cast::<[u32; LANES]>();
                    for g in 0..kq {
                        let w = *rows.add(4 * g).cast::<[[f32; LANES]; 4]>();
                        let mut o = [0u32; LANES];
                        for i in 0..LANES {
                            // p' >= 0: rounding half up (255.5 at most, truncated to 255). The
                            // clamp (NaN to 0) makes the unchecked conversion sound, and lets it
                            // vectorise where the saturating `as` does not.
                            let u = |r: usize| {
                                #[allow(clippy::manual_clamp)] // clamp keeps NaN; this maps it to 0
                                let x = (w[r][i] * inv[i] + 0.5).max(0.0).min(255.0);
                                // SAFETY (the enclosing block's): x is finite, in [0, 255].
                                x.to_int_unchecked::<i32>() as u32
                            };
                            o[i] = u(0) | u(1) << 8 | u(2) << 16 | u(3) << 24;
                        }
                        pq.add(g).write(o);
                    }
                    D::pv(b.pq, b.vt, d, kq, d, ot, &corr, &ps);
                }
                Pv::F32 => {
                    let mut e = 0;
                    while e + 8 <= d {
                        pv_f32::<8>(ot, &corr, rows, b.vf, n, d, e);
                        e += 8;
                    }
                    while e < d {
                        pv_f32::<4>(ot, &corr, rows, b.vf, n, d, e);
                        e += 4;
                    }
                }
            }
        }
    }
}

/// `ot[e..e + EB] = ot · corr + Σ_j p_j · v_j[e..e + EB]` for one tile: `EB` accumulator
/// vectors held over the chunk (f32 P·V on V dequantised into `vf`, `[n][d]`).
///
/// # Safety
/// `ot` holds rows `e..e + EB`, `p` `n` rows, `vf` `n · d` values, `e + EB <= d`.
#[inline(always)]
unsafe fn pv_f32<const EB: usize>(ot: *mut [f32; LANES], corr: &[f32; LANES], p: *const [f32; LANES], vf: *const f32, n: usize, d: usize, e: usize) {
    // SAFETY (whole body): the caller's extents.
    unsafe {
        let mut a = [[0.0f32; LANES]; EB];
        for (r, a) in a.iter_mut().enumerate() {
            let o = *ot.add(e + r);
            for i in 0..LANES {
                a[i] = o[i] * corr[i];
            }
        }
        for j in 0..n {
            let p = *p.add(j);
            for (r, a) in a.iter_mut().enumerate() {
                let v = *vf.add(j * d + e + r);
                for i in 0..LANES {
                    a[i] += p[i] * v;
                }
            }
        }
        for (r, a) in a.iter().enumerate() {
            ot.add(e + r).write(*a);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    //! `vpdpbusd` on zmm (AVX512-VNNI) and ymm (AVX-VNNI), detected once at run time.
    use super::{chunk_generic, Bufs, Chunk, Dot, Pv, LANES};
    use crate::kernels::attention::Isa;
    use crate::kernels::cpu::Cpu;
    use core::arch::x86_64::*;
    use core::sync::atomic::{AtomicU8, Ordering};

    /// 0: not probed yet; else bit 0 set, bit 1 AVX512-VNNI, bit 2 AVX-VNNI (with AVX2).
    static FEATURES: AtomicU8 = AtomicU8::new(0);

    /// (AVX512-VNNI with BW usable, AVX-VNNI with AVX2 usable).
    pub(super) fn features() -> (bool, bool) {
        let mut f = FEATURES.load(Ordering::Relaxed);
        if f == 0 {
            // The tile permission is irrelevant here: no AMX.
            let cpu = Cpu::detect(false);
            let avx2 = Isa::Avx2.is_available();
            f = 1 | (cpu.avx512_vnni as u8) << 1 | ((cpu.avx_vnni && avx2) as u8) << 2;
            FEATURES.store(f, Ordering::Relaxed);
        }
        (f & 2 != 0, f & 4 != 0)
    }

    /// A 4-byte group, broadcast.
    #[inline(always)]
    unsafe fn quad(p: *const u8) -> i32 {
        // SAFETY: 4 readable bytes (caller).
        unsafe { p.cast::<i32>().read_unaligned() }
    }

    /// `KB` keys from `j` against one tile (zmm): `KB` accumulators over the whole `d`.
    ///
    /// # Safety
    /// [`Dot::qk`]'s extents for keys `j..j + KB`; AVX512-VNNI.
    #[inline(always)]
    unsafe fn qk_zmm<const KB: usize>(qt: *const u8, k: *const u8, stride: usize, ksum: *const i32, j: usize, d: usize, dots: *mut i32) {
        // SAFETY (whole body): the caller's extents; unaligned loads and stores.
        unsafe {
            let mut acc = [_mm512_setzero_si512(); KB];
            for p in 0..d / 4 {
                let qv = _mm512_loadu_si512(qt.add(p * 4 * LANES).cast());
                for (r, a) in acc.iter_mut().enumerate() {
                    *a = _mm512_dpbusd_epi32(*a, qv, _mm512_set1_epi32(quad(k.add((j + r) * stride + 4 * p))));
                }
            }
            for (r, a) in acc.iter().enumerate() {
                // The queries were offset by 128: take 128 · Σ k back out (wrapping, as the
                // sums did).
                let off = _mm512_set1_epi32(ksum.add(j + r).read().wrapping_shl(7));
                _mm512_storeu_si512(dots.add((j + r) * LANES).cast(), _mm512_sub_epi32(*a, off));
            }
        }
    }

    /// `EB` output elements from `e` (zmm): `EB` accumulators over the chunk's key groups.
    ///
    /// # Safety
    /// [`Dot::pv`]'s extents for elements `e..e + EB`; AVX512-VNNI.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)] // Dot::pv's operands, the fold's factors in registers
    unsafe fn pv_zmm<const EB: usize>(pq: *const u8, vt: *const u8, stride: usize, kq: usize, e: usize, ot: *mut [f32; LANES], corr: __m512, ps: __m512) {
        // SAFETY (whole body): the caller's extents.
        unsafe {
            let mut a = [_mm512_setzero_si512(); EB];
            for g in 0..kq {
                let pv = _mm512_loadu_si512(pq.add(g * 4 * LANES).cast());
                for (r, a) in a.iter_mut().enumerate() {
                    *a = _mm512_dpbusd_epi32(*a, pv, _mm512_set1_epi32(quad(vt.add((g * stride + e + r) * 4))));
                }
            }
            for (r, a) in a.iter().enumerate() {
                let o = ot.add(e + r).cast::<f32>();
                let x = _mm512_add_ps(_mm512_mul_ps(_mm512_loadu_ps(o), corr), _mm512_mul_ps(_mm512_cvtepi32_ps(*a), ps));
                _mm512_storeu_ps(o, x);
            }
        }
    }

    struct Zmm;

    // SAFETY: only instantiated by `chunk_avx512`, compiled with and dispatched on AVX512-VNNI.
    unsafe impl Dot for Zmm {
        #[inline(always)]
        unsafe fn qk(qt: *const u8, k: *const i8, stride: usize, ksum: *const i32, n: usize, d: usize, dots: *mut i32) {
            let (k, mut j) = (k.cast::<u8>(), 0);
            // SAFETY: blocks within the trait's extents (j + KB <= n).
            unsafe {
                while j + 8 <= n {
                    qk_zmm::<8>(qt, k, stride, ksum, j, d, dots);
                    j += 8;
                }
                while j < n {
                    qk_zmm::<1>(qt, k, stride, ksum, j, d, dots);
                    j += 1;
                }
            }
        }
        #[inline(always)]
        unsafe fn pv(pq: *const u8, vt: *const u8, stride: usize, kq: usize, d: usize, ot: *mut [f32; LANES], corr: &[f32; LANES], ps: &[f32; LANES]) {
            let mut e = 0;
            // SAFETY: blocks within the trait's extents (e + EB <= d).
            unsafe {
                let (c, s) = (_mm512_loadu_ps(corr.as_ptr()), _mm512_loadu_ps(ps.as_ptr()));
                while e + 8 <= d {
                    pv_zmm::<8>(pq, vt, stride, kq, e, ot, c, s);
                    e += 8;
                }
                while e < d {
                    pv_zmm::<1>(pq, vt, stride, kq, e, ot, c, s);
                    e += 1;
                }
            }
        }
    }

    /// [`qk_zmm`] on ymm pairs (16 lanes = two vectors); AVX-VNNI.
    ///
    /// # Safety
    /// As for [`qk_zmm`], with AVX-VNNI.
    #[inline(always)]
    unsafe fn qk_ymm<const KB: usize>(qt: *const u8, k: *const u8, stride: usize, ksum: *const i32, j: usize, d: usize, dots: *mut i32) {
        // SAFETY (whole body): the caller's extents; unaligned loads and stores.
        unsafe {
            let mut acc = [[_mm256_setzero_si256(); 2]; KB];
            for p in 0..d / 4 {
                let q0 = _mm256_loadu_si256(qt.add(p * 4 * LANES).cast());
                let q1 = _mm256_loadu_si256(qt.add(p * 4 * LANES + 32).cast());
                for (r, a) in acc.iter_mut().enumerate() {
                    let kv = _mm256_set1_epi32(quad(k.add((j + r) * stride + 4 * p)));
                    a[0] = _mm256_dpbusd_avx_epi32(a[0], q0, kv);
                    a[1] = _mm256_dpbusd_avx_epi32(a[1], q1, kv);
                }
            }
            for (r, a) in acc.iter().enumerate() {
                let off = _mm256_set1_epi32(ksum.add(j + r).read().wrapping_shl(7));
                let o = dots.add((j + r) * LANES);
                _mm256_storeu_si256(o.cast(), _mm256_sub_epi32(a[0], off));
                _mm256_storeu_si256(o.add(8).cast(), _mm256_sub_epi32(a[1], off));
            }
        }
    }

    /// [`pv_zmm`] on ymm pairs; AVX-VNNI.
    ///
    /// # Safety
    /// As for [`pv_zmm`], with AVX-VNNI.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)] // Dot::pv's operands, the fold's factors in registers
    unsafe fn pv_ymm<const EB: usize>(pq: *const u8, vt: *const u8, stride: usize, kq: usize, e: usize, ot: *mut [f32; LANES], corr: [__m256; 2], ps: [__m256; 2]) {
        // SAFETY (whole body): the caller's extents.
        unsafe {
            let mut a = [[_mm256_setzero_si256(); 2]; EB];
            for g in 0..kq {
                let p0 = _mm256_loadu_si256(pq.add(g * 4 * LANES).cast());
                let p1 = _mm256_loadu_si256(pq.add(g * 4 * LANES + 32).cast());
                for (r, a) in a.iter_mut().enumerate() {
                    let vv = _mm256_set1_epi32(quad(vt.add((g * stride + e + r) * 4)));
                    a[0] = _mm256_dpbusd_avx_epi32(a[0], p0, vv);
                    a[1] = _mm256_dpbusd_avx_epi32(a[1], p1, vv);
                }
            }
            for (r, a) in a.iter().enumerate() {
                let o = ot.add(e + r).cast::<f32>();
                for h in 0..2 {
                    let x = _mm256_add_ps(_mm256_mul_ps(_mm256_loadu_ps(o.add(8 * h)), corr[h]), _mm256_mul_ps(_mm256_cvtepi32_ps(a[h]), ps[h]));
                    _mm256_storeu_ps(o.add(8 * h), x);
                }
            }
        }
    }

    struct Ymm;

    // SAFETY: only instantiated by `chunk_avx`, compiled with and dispatched on AVX-VNNI + AVX2.
    unsafe impl Dot for Ymm {
        #[inline(always)]
        unsafe fn qk(qt: *const u8, k: *const i8, stride: usize, ksum: *const i32, n: usize, d: usize, dots: *mut i32) {
            let (k, mut j) = (k.cast::<u8>(), 0);
            // SAFETY: blocks within the trait's extents.
            unsafe {
                while j + 4 <= n {
                    qk_ymm::<4>(qt, k, stride, ksum, j, d, dots);
                    j += 4;
                }
                while j < n {
                    qk_ymm::<1>(qt, k, stride, ksum, j, d, dots);
                    j += 1;
                }
            }
        }
        #[inline(always)]
        unsafe fn pv(pq: *const u8, vt: *const u8, stride: usize, kq: usize, d: usize, ot: *mut [f32; LANES], corr: &[f32; LANES], ps: &[f32; LANES]) {
            let mut e = 0;
            // SAFETY: blocks within the trait's extents.
            unsafe {
                let halves = |x: &[f32; LANES]| [_mm256_loadu_ps(x.as_ptr()), _mm256_loadu_ps(x.as_ptr().add(8))];
                let (c, s) = (halves(corr), halves(ps));
                while e + 4 <= d {
                    pv_ymm::<4>(pq, vt, stride, kq, e, ot, c, s);
                    e += 4;
                }
                while e < d {
                    pv_ymm::<1>(pq, vt, stride, kq, e, ot, c, s);
                    e += 1;
                }
            }
        }
    }

    /// # Safety
    /// See `chunk_generic`; the CPU has AVX512-VNNI and AVX512-BW.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni,avx2,fma")]
    pub(super) unsafe fn chunk_avx512(b: &Bufs, tiles: usize, d: usize, pv: Pv, c: Chunk<'_>) {
        // SAFETY: forwarded; this function has the features Zmm needs.
        unsafe { chunk_generic::<Zmm>(b, tiles, d, pv, c) }
    }

    /// # Safety
    /// See `chunk_generic`; the CPU has AVX-VNNI and AVX2.
    #[target_feature(enable = "avxvnni,avx2,fma")]
    pub(super) unsafe fn chunk_avx(b: &Bufs, tiles: usize, d: usize, pv: Pv, c: Chunk<'_>) {
        // SAFETY: forwarded; this function has the features Ymm needs.
        unsafe { chunk_generic::<Ymm>(b, tiles, d, pv, c) }
    }
}

#[cfg(all(target_arch = "aarch64", target_feature = "dotprod"))]
mod arm {
    //! `sdot` (QK, signed × signed) and `udot` (P·V: u8 weights × V offset to u8), compiled in
    //! when the build enables `dotprod`. Inline asm: the `vdotq_*` intrinsics are not stable.
    use super::{chunk_generic, Bufs, Chunk, Dot, Pv, LANES};
    use core::arch::aarch64::*;
    use core::arch::asm;

    #[inline(always)]
    fn sdot(acc: int32x4_t, a: int8x16_t, b: int8x16_t) -> int32x4_t {
        let mut acc = acc;
        // SAFETY: a register-only instruction, present because the build enables dotprod.
        unsafe {
            asm!("sdot {acc:v}.4s, {a:v}.16b, {b:v}.16b", acc = inout(vreg) acc, a = in(vreg) a,
                 b = in(vreg) b, options(pure, nomem, nostack, preserves_flags));
        }
        acc
    }

    #[inline(always)]
    fn udot(acc: uint32x4_t, a: uint8x16_t, b: uint8x16_t) -> uint32x4_t {
        let mut acc = acc;
        // SAFETY: as for `sdot`.
        unsafe {
            asm!("udot {acc:v}.4s, {a:v}.16b, {b:v}.16b", acc = inout(vreg) acc, a = in(vreg) a,
                 b = in(vreg) b, options(pure, nomem, nostack, preserves_flags));
        }
        acc
    }

    /// A 4-byte group, broadcast.
    #[inline(always)]
    unsafe fn quad(p: *const u8) -> uint32x4_t {
        // SAFETY: 4 readable bytes (caller); NEON is baseline.
        unsafe { vdupq_n_u32(p.cast::<u32>().read_unaligned()) }
    }

    struct Neon;

    // SAFETY: dotprod and NEON are enabled for the whole build (this module is cfg'd on them).
    unsafe impl Dot for Neon {
        #[inline(always)]
        unsafe fn qk(qt: *const u8, k: *const i8, stride: usize, _ksum: *const i32, n: usize, d: usize, dots: *mut i32) {
            const KB: usize = 4;
            let k = k.cast::<u8>();
            let mut j = 0;
            // SAFETY (whole body): the trait's extents.
            unsafe {
                while j < n {
                    let kb = KB.min(n - j);
                    let mut acc = [[vdupq_n_s32(0); 4]; KB];
                    for p in 0..d / 4 {
                        let qv = [0, 1, 2, 3].map(|x| vld1q_s8(qt.add(p * 4 * LANES + 16 * x).cast()));
                        for r in 0..KB {
                            if r < kb {
                                let kv = vreinterpretq_s8_u32(quad(k.add((j + r) * stride + 4 * p)));
                                for x in 0..4 {
                                    acc[r][x] = sdot(acc[r][x], qv[x], kv);
                                }
                            }
                        }
                    }
                    for r in 0..kb {
                        for x in 0..4 {
                            vst1q_s32(dots.add((j + r) * LANES + 4 * x), acc[r][x]);
                        }
                    }
                    j += kb;
                }
            }
        }
        #[inline(always)]
        unsafe fn pv(pq: *const u8, vt: *const u8, stride: usize, kq: usize, d: usize, ot: *mut [f32; LANES], corr: &[f32; LANES], ps: &[f32; LANES]) {
            const EB: usize = 4;
            // SAFETY (whole body): the trait's extents.
            unsafe {
                // V was offset by 128: Σ p·(v+128) − 128·Σ p, the weights' sums per query.
                let mut psum = [vdupq_n_u32(0); 4];
                let ones = vdupq_n_u8(1);
                for g in 0..kq {
                    for x in 0..4 {
                        psum[x] = udot(psum[x], vld1q_u8(pq.add(g * 4 * LANES + 16 * x)), ones);
                    }
                }
                let off = psum.map(|p| vreinterpretq_s32_u32(vshlq_n_u32::<7>(p)));
                let quarters = |x: &[f32; LANES]| [0, 1, 2, 3].map(|i| vld1q_f32(x.as_ptr().add(4 * i)));
                let (c, s) = (quarters(corr), quarters(ps));
                let mut e = 0;
                while e < d {
                    let eb = EB.min(d - e);
                    let mut a = [[vdupq_n_u32(0); 4]; EB];
                    for g in 0..kq {
                        let pv = [0, 1, 2, 3].map(|x| vld1q_u8(pq.add(g * 4 * LANES + 16 * x)));
                        for r in 0..EB {
                            if r < eb {
                                let vv = vreinterpretq_u8_u32(quad(vt.add((g * stride + e + r) * 4)));
                                for x in 0..4 {
                                    a[r][x] = udot(a[r][x], pv[x], vv);
                                }
                            }
                        }
                    }
                    for r in 0..eb {
                        let o = ot.add(e + r).cast::<f32>();
                        for x in 0..4 {
                            let v = vcvtq_f32_s32(vsubq_s32(vreinterpretq_s32_u32(a[r][x]), off[x]));
                            let y = vaddq_f32(vmulq_f32(vld1q_f32(o.add(4 * x)), c[x]), vmulq_f32(v, s[x]));
                            vst1q_f32(o.add(4 * x), y);
                        }
                    }
                    e += eb;
                }
            }
        }
    }

    /// # Safety
    /// See `chunk_generic`.
    pub(super) unsafe fn chunk_sdot(b: &Bufs, tiles: usize, d: usize, pv: Pv, c: Chunk<'_>) {
        // SAFETY: forwarded; dotprod is enabled for the build.
        unsafe { chunk_generic::<Neon>(b, tiles, d, pv, c) }
    }
}
