//! Blockwise online-softmax attention (the FlashAttention recurrence): keys and values are
//! visited chunk by chunk with a running max and running sum per query, so the `Nq x Nk` score
//! matrix never exists and scratch is O(tile), whatever the cache length.
//!
//! How it is fast: queries are processed as tiles of [`LANES`] (one SIMD lane per query), so
//! each key or value element loaded from memory is broadcast once and used by 16 queries. Up to
//! [`TILES`] tiles of one head share every K/V chunk while it is hot in L1/L2. Scores, the
//! softmax statistics and the output accumulator all live "query-lane major", so the row max,
//! the exponentials and the rescaling are plain vector operations with no horizontal reductions.
//! The exponent uses base 2 (log2(e) is folded into the query scale) and a branch-free
//! polynomial, so it vectorises too. f16 chunks are widened once per chunk into scratch.
//!
//! The inner loops are written once, generically over a 16-lane vector type ([`Lanes`]), and
//! instantiated for a portable array type (autovectorised by LLVM: NEON on aarch64, SSE2 on
//! x86-64) and, on x86-64, for AVX2+FMA+F16C and AVX-512F, picked at run time via CPUID.

use crate::error::{Error, Result};
use crate::parallel::{split_range, Parallel};
use core::sync::atomic::{AtomicBool, Ordering};
use half::f16;

/// Storage of one K or V block.
#[derive(Clone, Copy)]
pub enum KvData<'a> {
    F32(&'a [f32]),
    F16(&'a [f16]),
    /// Symmetric int8 rows ([`super::kv_int8`]): the row of `head_dim` values starting at
    /// element `o` (a multiple of `head_dim`) is `q[o..o + head_dim] · scale[o / head_dim]`.
    I8 { q: &'a [i8], scale: &'a [f32] },
}

impl KvData<'_> {
    fn len(&self) -> usize {
        match self {
            KvData::F32(d) => d.len(),
            KvData::F16(d) => d.len(),
            KvData::I8 { q, .. } => q.len(),
        }
    }
}

/// `len` tokens of keys and values; element `d` of head `h` of token `t` is at
/// `t * token_stride + h * head_stride + d` in both `k` and `v`.
#[derive(Clone, Copy)]
pub struct KvBlock<'a> {
    pub k: KvData<'a>,
    pub v: KvData<'a>,
    pub len: usize,
    pub token_stride: usize,
    pub head_stride: usize,
}

/// A sequence of KV blocks, visited in order.
pub trait KvBlocks: Sync {
    fn for_each_block(&self, f: &mut dyn FnMut(&KvBlock<'_>));
}

impl KvBlocks for KvBlock<'_> {
    fn for_each_block(&self, f: &mut dyn FnMut(&KvBlock<'_>)) {
        f(self)
    }
}

impl KvBlocks for [KvBlock<'_>] {
    fn for_each_block(&self, f: &mut dyn FnMut(&KvBlock<'_>)) {
        for b in self {
            f(b)
        }
    }
}

// A slice reference is sized, so it (unlike `[KvBlock]`) can be passed as `&dyn KvBlocks`.
impl KvBlocks for &[KvBlock<'_>] {
    fn for_each_block(&self, f: &mut dyn FnMut(&KvBlock<'_>)) {
        (**self).for_each_block(f)
    }
}

impl<const N: usize> KvBlocks for [KvBlock<'_>; N] {
    fn for_each_block(&self, f: &mut dyn FnMut(&KvBlock<'_>)) {
        self[..].for_each_block(f)
    }
}

/// Queries per tile: one vector lane each.
pub const LANES: usize = 16;
/// Tiles of one head that share each K/V chunk.
pub const TILES: usize = 4;
/// Queries per work item (one head of `GROUP` consecutive queries).
const GROUP: usize = LANES * TILES;
/// Keys scored per step of the recurrence.
const KT: usize = 64;
/// Slack so each task's scratch can start on a 64-byte boundary.
const ALIGN: usize = 16;

/// Scratch (f32 elements) of one task: transposed queries and accumulators of a group, its
/// running max and sum, one tile's scores, and a widened K and V chunk for f16 storage.
const fn per_task(head_dim: usize) -> usize {
    2 * GROUP * head_dim + 2 * GROUP + KT * LANES + 2 * KT * head_dim + ALIGN
}

/// Scratch (f32 elements) for [`attention`] with `threads` tasks and heads of `head_dim`.
/// Independent of the number of keys and queries.
pub const fn attention_scratch_len(threads: usize, head_dim: usize) -> usize {
    threads * per_task(head_dim)
}

/// The queries' shape: `n` tokens, `heads` heads of `head_dim`, query `i` head `h` at
/// `i * stride + h * head_dim`. The output uses the same layout with its own stride.
#[derive(Clone, Copy, Debug)]
pub struct Heads {
    pub n: usize,
    pub heads: usize,
    pub head_dim: usize,
}

/// Instruction sets the attention kernel has code for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// Plain Rust on 16-element arrays, autovectorised for the build target's baseline.
    Portable,
    /// x86-64 AVX2 + FMA + F16C.
    Avx2,
    /// x86-64 AVX-512F (with AVX2, FMA, F16C).
    Avx512,
    /// aarch64 NEON (baseline there) with fused multiply-adds.
    Neon,
}

impl Isa {
    /// Every variant, fastest last.
    pub const ALL: [Isa; 4] = [Isa::Portable, Isa::Avx2, Isa::Avx512, Isa::Neon];

    /// The fastest variant this CPU runs.
    pub fn best() -> Isa {
        if Isa::Neon.is_available() {
            Isa::Neon
        } else if Isa::Avx512.is_available() {
            Isa::Avx512
        } else if Isa::Avx2.is_available() {
            Isa::Avx2
        } else {
            Isa::Portable
        }
    }

    /// Whether this CPU (and OS) supports the variant.
    pub fn is_available(self) -> bool {
        match self {
            Isa::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => x86::features().0,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => x86::features().1,
            #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
            Isa::Neon => true,
            #[allow(unreachable_patterns)]
            _ => false,
        }
    }
}

/// `out = softmax(q · kᵀ / √d) · v` per head, over every block of `kv`.
///
/// With no keys at all the output is zero. `out_stride` must be at least `heads * head_dim`
/// when `n > 1` (rows of different tasks must not overlap).
#[allow(clippy::too_many_arguments)]
pub fn attention(
    par: &dyn Parallel,
    shape: Heads,
    q: &[f32],
    q_stride: usize,
    kv: &dyn KvBlocks,
    out: &mut [f32],
    out_stride: usize,
    scratch: &mut [f32],
) -> Result<()> {
    if let Some(r) = super::attention_i8::dispatch(par, shape, q, q_stride, kv, out, out_stride, scratch) {
        return r; // int8 pages on a CPU with int8 dot products
    }
    attention_isa(
        Isa::best(),
        par,
        shape,
        q,
        q_stride,
        kv,
        out,
        out_stride,
        scratch,
    )
}

/// [`attention`] on a chosen instruction set (for tests and benchmarks); fails if the CPU
/// lacks it.
#[allow(clippy::too_many_arguments)]
pub fn attention_isa(
    isa: Isa,
    par: &dyn Parallel,
    shape: Heads,
    q: &[f32],
    q_stride: usize,
    kv: &dyn KvBlocks,
    out: &mut [f32],
    out_stride: usize,
    scratch: &mut [f32],
) -> Result<()> {
    let Heads {
        n,
        heads,
        head_dim: d,
    } = shape;
    if n == 0 || heads == 0 || d == 0 {
        return Ok(());
    }
    if !isa.is_available() {
        return Err(Error::BadInput {
            what: "attention: instruction set not supported by this CPU",
        });
    }
    let width = heads.checked_mul(d).ok_or(Error::BadInput {
        what: "attention: shape overflows",
    })?;
    let q_need = (n - 1)
        .checked_mul(q_stride)
        .and_then(|v| v.checked_add(width));
    let o_need = (n - 1)
        .checked_mul(out_stride)
        .and_then(|v| v.checked_add(width));
    if q_need.is_none_or(|v| q.len() < v) || o_need.is_none_or(|v| out.len() < v) {
        return Err(Error::BadInput {
            what: "attention: query or output buffer too short",
        });
    }
    if n > 1 && out_stride < width {
        return Err(Error::BadInput {
            what: "attention: output rows overlap",
        });
    }
    let mut bad = false;
    kv.for_each_block(&mut |b| bad |= !block_ok(b, heads, d));
    if bad {
        return Err(Error::BadInput {
            what: "attention: KV block shorter than its strides imply",
        });
    }
    let groups = n.div_ceil(GROUP);
    let items = groups.checked_mul(heads).ok_or(Error::BadInput {
        what: "attention: shape overflows",
    })?;
    let tasks = par.threads().max(1).min(items);
    // Checked: on 32-bit targets a huge head_dim could wrap the size and pass the test below.
    let need = d
        .checked_mul(2 * GROUP + 2 * KT)
        .and_then(|v| v.checked_add(per_task(0)))
        .and_then(|per| per.checked_mul(tasks));
    if need.is_none_or(|n| scratch.len() < n) {
        return Err(Error::BufferTooSmall {
            what: "attention scratch",
            needed: (tasks as u64).saturating_mul(
                (d as u64).saturating_mul((2 * GROUP + 2 * KT) as u64) + per_task(0) as u64,
            ),
            got: scratch.len() as u64,
        });
    }
    let per = per_task(d); // cannot overflow: checked just above
    let ctx = Ctx {
        n,
        heads,
        d,
        q,
        q_stride,
        out: RawOut(out.as_mut_ptr()),
        out_stride,
        // The scores are kept in base 2: exp(x) = 2^(x·log2 e).
        scale: core::f32::consts::LOG2_E / libm::sqrtf(d as f32),
        kern: Kernels::for_isa(isa),
        failed: AtomicBool::new(false),
    };
    let scr = RawOut(scratch.as_mut_ptr());
    par.run(tasks, &|t| {
        // SAFETY: task t alone uses elements [t*per, (t+1)*per) of scratch, which is at least
        // tasks*per long (checked above); the scratch borrow outlives `run`.
        let s = unsafe { core::slice::from_raw_parts_mut(scr.ptr().add(t * per), per) };
        for item in split_range(items, tasks, t) {
            // Head-major order: a task's consecutive items reuse one head's keys and values,
            // which stay in L2 for a frame-sized block.
            ctx.item(item % groups, item / groups, kv, s);
        }
    });
    if ctx.failed.load(Ordering::Relaxed) {
        return Err(Error::BadInput {
            what: "attention: KV blocks changed during the call",
        });
    }
    Ok(())
}

/// Whether every element the kernel reads from `b` lies inside its slices.
fn block_ok(b: &KvBlock<'_>, heads: usize, d: usize) -> bool {
    if b.len == 0 {
        return true;
    }
    let need = (b.len - 1)
        .checked_mul(b.token_stride)
        .and_then(|v| v.checked_add((heads - 1).checked_mul(b.head_stride)?))
        .and_then(|v| v.checked_add(d));
    let same = matches!(
        (b.k, b.v),
        (KvData::F32(_), KvData::F32(_)) | (KvData::F16(_), KvData::F16(_)) | (KvData::I8 { .. }, KvData::I8 { .. })
    );
    same && need.is_some_and(|v| v <= b.k.len() && v <= b.v.len()) && int8_rows_ok(b, d)
}

/// For int8 blocks: every row starts on a multiple of `d` (so it has one scale) and every row
/// has its scale.
fn int8_rows_ok(b: &KvBlock<'_>, d: usize) -> bool {
    let rows_ok = |x: &KvData<'_>| match x {
        KvData::I8 { q, scale } => scale.len().checked_mul(d).is_some_and(|n| q.len() <= n),
        _ => true,
    };
    let aligned = !matches!(b.k, KvData::I8 { .. }) || (b.token_stride.is_multiple_of(d) && b.head_stride.is_multiple_of(d));
    aligned && rows_ok(&b.k) && rows_ok(&b.v)
}

/// A raw pointer tasks write through at disjoint elements.
#[derive(Clone, Copy)]
struct RawOut(*mut f32);
impl RawOut {
    // A method, so closures capture the Sync wrapper rather than its raw-pointer field.
    fn ptr(&self) -> *mut f32 {
        self.0
    }
}
// SAFETY: every use writes elements no other task touches (see `attention_isa` and `Ctx::item`).
unsafe impl Sync for RawOut {}
unsafe impl Send for RawOut {}

struct Ctx<'a> {
    n: usize,
    heads: usize,
    d: usize,
    q: &'a [f32],
    q_stride: usize,
    out: RawOut,
    out_stride: usize,
    scale: f32,
    kern: Kernels,
    failed: AtomicBool,
}

/// Views of one task's scratch, 64-byte aligned where the vector code reads.
struct Bufs {
    qt: *mut f32,
    ot: *mut f32,
    m: *mut f32,
    l: *mut f32,
    s: *mut f32,
    kbuf: *mut f32,
    vbuf: *mut f32,
}

/// One chunk of at most `KT` keys of one head: rows of `d` contiguous elements.
#[derive(Clone, Copy)]
struct Chunk {
    k: *const f32,
    k_stride: usize,
    v: *const f32,
    v_stride: usize,
    len: usize,
}

/// The per-instruction-set entry points.
#[derive(Clone, Copy)]
struct Kernels {
    /// Updates `tiles` tiles of the group with one chunk.
    chunk: unsafe fn(&Bufs, usize, usize, Chunk),
    /// Widens `n` f16 values into f32.
    widen: unsafe fn(*const f16, *mut f32, usize),
}

impl Kernels {
    fn for_isa(isa: Isa) -> Kernels {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => Kernels {
                chunk: x86::chunk_avx512,
                widen: x86::widen_avx512,
            },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => Kernels {
                chunk: x86::chunk_avx2,
                widen: x86::widen_f16c,
            },
            #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
            Isa::Neon => Kernels {
                chunk: arm::chunk_neon,
                widen: widen_portable,
            },
            _ => Kernels {
                chunk: chunk_portable,
                widen: widen_portable,
            },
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
        let off = scratch.as_ptr().align_offset(64).min(ALIGN);
        let (qt, rest) = scratch[off..].split_at_mut(GROUP * d);
        let (ot, rest) = rest.split_at_mut(GROUP * d);
        let (m, rest) = rest.split_at_mut(GROUP);
        let (l, rest) = rest.split_at_mut(GROUP);
        let (s, rest) = rest.split_at_mut(KT * LANES);
        let (kbuf, vbuf) = rest.split_at_mut(KT * d);

        // Transposed, pre-scaled queries: tile t, element e, lane i at t*LANES*d + e*LANES + i.
        // Padding lanes are zero, so they score 0 and stay finite; they are never written out.
        qt.fill(0.0);
        for i in 0..nq {
            let src = &self.q[(q0 + i) * self.q_stride + h * d..][..d];
            let dst = &mut qt[(i / LANES) * LANES * d + i % LANES..];
            for (e, x) in src.iter().enumerate() {
                dst[e * LANES] = x * self.scale;
            }
        }
        ot.fill(0.0);
        m.fill(f32::NEG_INFINITY);
        l.fill(0.0);
        let bufs = Bufs {
            qt: qt.as_mut_ptr(),
            ot: ot.as_mut_ptr(),
            m: m.as_mut_ptr(),
            l: l.as_mut_ptr(),
            s: s.as_mut_ptr(),
            kbuf: kbuf.as_mut_ptr(),
            vbuf: vbuf.as_mut_ptr(),
        };
        kv.for_each_block(&mut |b| {
            if !block_ok(b, self.heads, d) {
                self.failed.store(true, Ordering::Relaxed);
                return;
            }
            let base = h * b.head_stride;
            let mut t0 = 0;
            while t0 < b.len {
                let len = KT.min(b.len - t0);
                let first = base + t0 * b.token_stride;
                let c = match (b.k, b.v) {
                    // Contiguous rows (the arena's pages) are read in place. Strided rows (the
                    // fused qkv buffer, 3*width apart) are copied first: at a stride that is a
                    // multiple of 4 KiB every row of a chunk maps to the same L1 sets.
                    (KvData::F32(k), KvData::F32(v)) if b.token_stride == d => Chunk {
                        // In bounds: block_ok checked the last element of the block.
                        k: k[first..].as_ptr(),
                        k_stride: b.token_stride,
                        v: v[first..].as_ptr(),
                        v_stride: b.token_stride,
                        len,
                    },
                    (KvData::F32(k), KvData::F32(v)) => {
                        for j in 0..len {
                            let o = first + j * b.token_stride;
                            let (ks, vs) = (&k[o..o + d], &v[o..o + d]);
                            // SAFETY: row j < KT of kbuf and vbuf (KT*d each) has room for d
                            // values; written through the same pointers the kernel reads.
                            unsafe {
                                core::ptr::copy_nonoverlapping(
                                    ks.as_ptr(),
                                    bufs.kbuf.add(j * d),
                                    d,
                                );
                                core::ptr::copy_nonoverlapping(
                                    vs.as_ptr(),
                                    bufs.vbuf.add(j * d),
                                    d,
                                );
                            }
                        }
                        Chunk {
                            k: bufs.kbuf,
                            k_stride: d,
                            v: bufs.vbuf,
                            v_stride: d,
                            len,
                        }
                    }
                    (KvData::F16(k), KvData::F16(v)) => {
                        for j in 0..len {
                            let o = first + j * b.token_stride;
                            // SAFETY: o + d <= len of k and v (block_ok), and row j of kbuf and
                            // vbuf (KT*d each) has room for d values.
                            unsafe {
                                (self.kern.widen)(k[o..o + d].as_ptr(), bufs.kbuf.add(j * d), d);
                                (self.kern.widen)(v[o..o + d].as_ptr(), bufs.vbuf.add(j * d), d);
                            }
                        }
                        Chunk {
                            k: bufs.kbuf,
                            k_stride: d,
                            v: bufs.vbuf,
                            v_stride: d,
                            len,
                        }
                    }
                    (KvData::I8 { q: kq, scale: ks }, KvData::I8 { q: vq, scale: vs }) => {
                        // SAFETY: kbuf and vbuf are KT*d long each (split off above), len <= KT,
                        // and nothing else refers to them while the chunk is widened.
                        let (kd, vd) = unsafe {
                            (
                                core::slice::from_raw_parts_mut(bufs.kbuf, len * d),
                                core::slice::from_raw_parts_mut(bufs.vbuf, len * d),
                            )
                        };
                        super::kv_int8::dequantise_rows(kq, ks, vq, vs, first, b.token_stride, d, kd, vd);
                        Chunk {
                            k: bufs.kbuf,
                            k_stride: d,
                            v: bufs.vbuf,
                            v_stride: d,
                            len,
                        }
                    }
                    _ => return,
                };
                // SAFETY: the chunk's rows are `len` rows of d readable elements at their
                // strides (checked above), the buffers have the sizes split off above, and the
                // kernel was chosen for an instruction set this CPU has.
                unsafe { (self.kern.chunk)(&bufs, tiles, d, c) };
                t0 += len;
            }
        });

        for i in 0..nq {
            let (t, lane) = (i / LANES, i % LANES);
            let sum = l[t * LANES + lane];
            let inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
            let row = (q0 + i) * self.out_stride + h * d;
            for e in 0..d {
                let v = ot[t * LANES * d + e * LANES + lane] * inv;
                // SAFETY: row + e < (n-1)*out_stride + width <= out.len() (checked in
                // attention_isa); (query, head) pairs are split among tasks without overlap, and
                // out_stride >= width keeps different rows' heads apart.
                unsafe { self.out.ptr().add(row + e).write(v) };
            }
        }
    }
}

/// A vector of [`LANES`] f32, one per query of a tile.
///
/// # Safety
/// Implementations may use CPU extensions: callers must only run them on CPUs that have them,
/// and only from code compiled with those features (see [`Kernels::for_isa`]).
unsafe trait Lanes: Copy {
    /// # Safety
    /// `p` points at LANES readable f32.
    unsafe fn load(p: *const f32) -> Self;
    /// # Safety
    /// `p` points at LANES writable f32.
    unsafe fn store(self, p: *mut f32);
    fn splat(x: f32) -> Self;
    /// `self * b + c`.
    fn mul_add(self, b: Self, c: Self) -> Self;
    fn mul(self, b: Self) -> Self;
    fn add(self, b: Self) -> Self;
    fn sub(self, b: Self) -> Self;
    fn max(self, b: Self) -> Self;
    /// `2^x` for `x <= 0` (see [`exp2_lane`]).
    fn exp2(self) -> Self;
}

/// Coefficients of 2^f on [-1/2, 1/2] (Taylor series of e^(f ln 2) to degree 7; error < 1e-8,
/// below f32 rounding).
const EXP2_C: [f32; 7] = [
    core::f32::consts::LN_2,
    0.240_226_5,
    0.055_504_11,
    0.009_618_129,
    0.001_333_355_8,
    0.000_154_035_3,
    0.000_015_252_734,
];
/// 1.5 · 2^23: adding it rounds an f32 of magnitude < 2^22 to an integer in the low mantissa bits.
const ROUND_MAGIC: f32 = 12_582_912.0;
/// Inputs below this give 2^-100 instead (< 1e-30, negligible next to the max's weight of 1):
/// keeps the result normal and maps the initial -inf running max to a zero correction.
const EXP2_MIN: f32 = -100.0;

/// Branch-free `2^x` for `x <= 0` (inputs below -100 give 2^-100), written so that loops over
/// lanes vectorise. Also used by the GELU.
#[inline(always)]
pub(crate) fn exp2_lane(x: f32) -> f32 {
    let x = x.max(EXP2_MIN);
    let t = x + ROUND_MAGIC;
    let f = x - (t - ROUND_MAGIC);
    let mut p = EXP2_C[6];
    for c in EXP2_C[..6].iter().rev() {
        p = p * f + c;
    }
    p = p * f + 1.0;
    // The integer part n sits in t's low mantissa bits: 2^n has exponent field n + 127.
    let n = (t.to_bits() as i32).wrapping_sub(ROUND_MAGIC.to_bits() as i32);
    p * f32::from_bits(((n + 127) << 23) as u32)
}

/// The updates of one chunk for `tiles` tiles: scores, online-softmax rescale, P·V.
///
/// `KB` keys are scored at once and `EB` output elements accumulated at once (register
/// blocking: `KB` and `EB` vector accumulators).
///
/// # Safety
/// As for [`Kernels::chunk`]: `b` holds the buffers split off in `Ctx::item`, `c` valid rows,
/// and `L` must be usable on this CPU.
// Index loops over the register blocks are meant to be fully unrolled.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
unsafe fn chunk_generic<L: Lanes, const KB: usize, const EB: usize>(
    b: &Bufs,
    tiles: usize,
    d: usize,
    c: Chunk,
) {
    let n = c.len;
    for t in 0..tiles {
        // SAFETY (whole block): every offset below stays inside the buffer it indexes: qt/ot
        // hold TILES*LANES*d, m/l TILES*LANES, s KT*LANES with n <= KT, and K/V rows j < n
        // hold d elements at j*stride.
        unsafe {
            let qt = b.qt.add(t * LANES * d);
            let ot = b.ot.add(t * LANES * d);
            let s = b.s;
            // Scores for this tile, key-major: s[j*LANES + lane].
            let mut mx = L::splat(f32::NEG_INFINITY);
            let mut j = 0;
            while j + KB <= n {
                let mut acc = [L::splat(0.0); KB];
                let mut krow = [core::ptr::null(); KB];
                for r in 0..KB {
                    krow[r] = c.k.add((j + r) * c.k_stride);
                }
                for e in 0..d {
                    let qv = L::load(qt.add(e * LANES));
                    for r in 0..KB {
                        acc[r] = qv.mul_add(L::splat(*krow[r].add(e)), acc[r]);
                    }
                }
                for r in 0..KB {
                    acc[r].store(s.add((j + r) * LANES));
                    mx = mx.max(acc[r]);
                }
                j += KB;
            }
            while j < n {
                let krow = c.k.add(j * c.k_stride);
                let mut acc = L::splat(0.0);
                for e in 0..d {
                    acc = L::load(qt.add(e * LANES)).mul_add(L::splat(*krow.add(e)), acc);
                }
                acc.store(s.add(j * LANES));
                mx = mx.max(acc);
                j += 1;
            }

            // Online softmax: new running max, rescale factor of everything so far, weights.
            let m_old = L::load(b.m.add(t * LANES));
            let m_new = m_old.max(mx);
            let corr = m_old.sub(m_new).exp2();
            let mut sum = L::splat(0.0);
            for j in 0..n {
                let p = L::load(s.add(j * LANES)).sub(m_new).exp2();
                p.store(s.add(j * LANES));
                sum = sum.add(p);
            }
            L::load(b.l.add(t * LANES))
                .mul_add(corr, sum)
                .store(b.l.add(t * LANES));
            m_new.store(b.m.add(t * LANES));

            // ot[e] = ot[e] * corr + sum_j p[j] * v[j][e].
            let mut e = 0;
            while e + EB <= d {
                let mut acc = [L::splat(0.0); EB];
                for r in 0..EB {
                    acc[r] = L::load(ot.add((e + r) * LANES)).mul(corr);
                }
                for j in 0..n {
                    let p = L::load(s.add(j * LANES));
                    let vrow = c.v.add(j * c.v_stride + e);
                    for r in 0..EB {
                        acc[r] = p.mul_add(L::splat(*vrow.add(r)), acc[r]);
                    }
                }
                for r in 0..EB {
                    acc[r].store(ot.add((e + r) * LANES));
                }
                e += EB;
            }
            while e < d {
                let mut acc = L::load(ot.add(e * LANES)).mul(corr);
                for j in 0..n {
                    acc = L::load(s.add(j * LANES))
                        .mul_add(L::splat(*c.v.add(j * c.v_stride + e)), acc);
                }
                acc.store(ot.add(e * LANES));
                e += 1;
            }
        }
    }
}

/// Portable lanes: plain arrays; LLVM turns the per-lane loops into the target's vectors.
#[derive(Clone, Copy)]
struct Port([f32; LANES]);

#[inline(always)]
// Lane-indexed loops are what LLVM autovectorises here; iterator chains read no better.
#[allow(clippy::needless_range_loop)]
fn zip(a: Port, b: Port, f: impl Fn(f32, f32) -> f32) -> Port {
    let mut r = [0.0; LANES];
    for i in 0..LANES {
        r[i] = f(a.0[i], b.0[i]);
    }
    Port(r)
}

// SAFETY: uses no CPU extension beyond the build target's baseline.
#[allow(clippy::needless_range_loop)] // lane-indexed on purpose, as `zip` above
unsafe impl Lanes for Port {
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        // SAFETY: the caller guarantees LANES readable values.
        Port(unsafe { p.cast::<[f32; LANES]>().read_unaligned() })
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        // SAFETY: the caller guarantees LANES writable values.
        unsafe { p.cast::<[f32; LANES]>().write_unaligned(self.0) }
    }
    #[inline(always)]
    fn splat(x: f32) -> Self {
        Port([x; LANES])
    }
    #[inline(always)]
    fn mul_add(self, b: Self, c: Self) -> Self {
        let mut r = [0.0; LANES];
        for i in 0..LANES {
            r[i] = self.0[i] * b.0[i] + c.0[i];
        }
        Port(r)
    }
    #[inline(always)]
    fn mul(self, b: Self) -> Self {
        zip(self, b, |x, y| x * y)
    }
    #[inline(always)]
    fn add(self, b: Self) -> Self {
        zip(self, b, |x, y| x + y)
    }
    #[inline(always)]
    fn sub(self, b: Self) -> Self {
        zip(self, b, |x, y| x - y)
    }
    #[inline(always)]
    fn max(self, b: Self) -> Self {
        zip(self, b, |x, y| if x > y { x } else { y })
    }
    #[inline(always)]
    fn exp2(self) -> Self {
        let mut r = [0.0; LANES];
        for i in 0..LANES {
            r[i] = exp2_lane(self.0[i]);
        }
        Port(r)
    }
}

/// # Safety
/// See [`chunk_generic`].
unsafe fn chunk_portable(b: &Bufs, tiles: usize, d: usize, c: Chunk) {
    // SAFETY: forwarded contract; Port needs no CPU extension.
    unsafe { chunk_generic::<Port, 4, 4>(b, tiles, d, c) }
}

/// Exact f16 → f32 of one value, branch-free so that loops over it vectorise: the exponent is
/// rebased by a multiply (which also normalises subnormals), then Inf/NaN get their exponent.
#[inline(always)]
pub fn f16_bits_to_f32(h: u16) -> f32 {
    const REBASE: f32 = f32::from_bits((254 - 15) << 23); // 2^112
    const INF_NAN: f32 = f32::from_bits((127 + 16) << 23); // 2^16: the first non-finite f16
    let mag = f32::from_bits(((h & 0x7fff) as u32) << 13) * REBASE;
    let mut bits = mag.to_bits();
    if mag >= INF_NAN {
        bits |= 255 << 23;
    }
    f32::from_bits(bits | (((h & 0x8000) as u32) << 16))
}

/// Widens `src` into `dst` (the portable conversion the kernel uses for f16 storage).
pub fn f16_to_f32(src: &[f16], dst: &mut [f32]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d = f16_bits_to_f32(s.to_bits());
    }
}

/// # Safety
/// `src` has `n` readable values, `dst` room for `n`.
unsafe fn widen_portable(src: *const f16, dst: *mut f32, n: usize) {
    // SAFETY: the caller's contract.
    let (s, d) = unsafe {
        (
            core::slice::from_raw_parts(src, n),
            core::slice::from_raw_parts_mut(dst, n),
        )
    };
    f16_to_f32(s, d)
}

#[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
mod arm {
    //! NEON instantiation: 16 lanes as four 128-bit registers, with fused multiply-adds (which
    //! the portable code cannot get: Rust never contracts `a * b + c`).
    use super::{chunk_generic, Bufs, Chunk, Lanes, EXP2_C, EXP2_MIN, ROUND_MAGIC};
    use core::arch::aarch64::*;

    #[derive(Clone, Copy)]
    struct Neon([float32x4_t; 4]);

    #[inline(always)]
    fn map(a: Neon, f: impl Fn(float32x4_t) -> float32x4_t) -> Neon {
        Neon([f(a.0[0]), f(a.0[1]), f(a.0[2]), f(a.0[3])])
    }

    #[inline(always)]
    fn zip(a: Neon, b: Neon, f: impl Fn(float32x4_t, float32x4_t) -> float32x4_t) -> Neon {
        Neon([
            f(a.0[0], b.0[0]),
            f(a.0[1], b.0[1]),
            f(a.0[2], b.0[2]),
            f(a.0[3], b.0[3]),
        ])
    }

    // SAFETY: NEON is enabled for the whole build (this module is cfg'd on it).
    unsafe impl Lanes for Neon {
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            // SAFETY: 16 readable values (caller).
            unsafe {
                Neon([
                    vld1q_f32(p),
                    vld1q_f32(p.add(4)),
                    vld1q_f32(p.add(8)),
                    vld1q_f32(p.add(12)),
                ])
            }
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f32) {
            // SAFETY: 16 writable values (caller).
            unsafe {
                for i in 0..4 {
                    vst1q_f32(p.add(4 * i), self.0[i]);
                }
            }
        }
        #[inline(always)]
        fn splat(x: f32) -> Self {
            // SAFETY: NEON is baseline here.
            Neon([unsafe { vdupq_n_f32(x) }; 4])
        }
        #[inline(always)]
        fn mul_add(self, b: Self, c: Self) -> Self {
            // SAFETY: NEON is baseline here.
            Neon([0, 1, 2, 3].map(|i| unsafe { vfmaq_f32(c.0[i], self.0[i], b.0[i]) }))
        }
        #[inline(always)]
        fn mul(self, b: Self) -> Self {
            // SAFETY: NEON is baseline here.
            zip(self, b, |x, y| unsafe { vmulq_f32(x, y) })
        }
        #[inline(always)]
        fn add(self, b: Self) -> Self {
            // SAFETY: NEON is baseline here.
            zip(self, b, |x, y| unsafe { vaddq_f32(x, y) })
        }
        #[inline(always)]
        fn sub(self, b: Self) -> Self {
            // SAFETY: NEON is baseline here.
            zip(self, b, |x, y| unsafe { vsubq_f32(x, y) })
        }
        #[inline(always)]
        fn max(self, b: Self) -> Self {
            // SAFETY: NEON is baseline here.
            zip(self, b, |x, y| unsafe { vmaxq_f32(x, y) })
        }
        #[inline(always)]
        fn exp2(self) -> Self {
            // SAFETY: NEON is baseline here. Same algorithm as `exp2_lane`.
            map(self, |x| unsafe {
                let x = vmaxq_f32(x, vdupq_n_f32(EXP2_MIN));
                let t = vaddq_f32(x, vdupq_n_f32(ROUND_MAGIC));
                let f = vsubq_f32(x, vsubq_f32(t, vdupq_n_f32(ROUND_MAGIC)));
                let mut p = vdupq_n_f32(EXP2_C[6]);
                for c in EXP2_C[..6].iter().rev() {
                    p = vfmaq_f32(vdupq_n_f32(*c), p, f);
                }
                p = vfmaq_f32(vdupq_n_f32(1.0), p, f);
                let bias = 127 - ROUND_MAGIC.to_bits() as i32;
                let e = vshlq_n_s32::<23>(vaddq_s32(vreinterpretq_s32_f32(t), vdupq_n_s32(bias)));
                vmulq_f32(p, vreinterpretq_f32_s32(e))
            })
        }
    }

    /// # Safety
    /// See `chunk_generic`.
    pub(super) unsafe fn chunk_neon(b: &Bufs, tiles: usize, d: usize, c: Chunk) {
        // SAFETY: forwarded contract; NEON is baseline. 32 registers: 4 keys x 4 quarters of
        // accumulators plus the query vector.
        unsafe { chunk_generic::<Neon, 4, 4>(b, tiles, d, c) }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    //! AVX2 and AVX-512 instantiations, and run-time feature detection without std.
    use super::{
        chunk_generic, widen_portable, Bufs, Chunk, Lanes, EXP2_C, EXP2_MIN, LANES, ROUND_MAGIC,
    };
    use core::arch::x86_64::*;
    use core::sync::atomic::{AtomicU8, Ordering};
    use half::f16;

    /// 0: not probed yet; otherwise bit 0 set, bit 1 AVX2 set, bit 2 AVX-512 set.
    static FEATURES: AtomicU8 = AtomicU8::new(0);

    /// (AVX2+FMA+F16C usable, AVX-512F usable too).
    pub(super) fn features() -> (bool, bool) {
        let mut f = FEATURES.load(Ordering::Relaxed);
        if f == 0 {
            f = probe();
            FEATURES.store(f, Ordering::Relaxed);
        }
        (f & 2 != 0, f & 4 != 0)
    }

    fn probe() -> u8 {
        // SAFETY: CPUID exists on every x86-64 CPU.
        #[allow(unused_unsafe)]
        let (l0, l1) = unsafe { (__cpuid(0), __cpuid(1)) };
        let fma = l1.ecx & (1 << 12) != 0;
        let osxsave = l1.ecx & (1 << 27) != 0;
        let avx = l1.ecx & (1 << 28) != 0;
        let f16c = l1.ecx & (1 << 29) != 0;
        if !(osxsave && avx && fma && f16c) || l0.eax < 7 {
            return 1;
        }
        // SAFETY: leaf 7 exists (max leaf >= 7); XGETBV is enabled by the OS (OSXSAVE set).
        #[allow(unused_unsafe)]
        let (l7, xcr0) = unsafe { (__cpuid_count(7, 0), xgetbv0()) };
        // The OS must save the YMM state (bits 1, 2), and for AVX-512 also opmask and ZMM (5-7).
        let ymm = xcr0 & 0x6 == 0x6;
        let zmm = xcr0 & 0xe6 == 0xe6;
        let avx2 = ymm && l7.ebx & (1 << 5) != 0;
        let avx512 = avx2 && zmm && l7.ebx & (1 << 16) != 0;
        1 | (avx2 as u8) << 1 | (avx512 as u8) << 2
    }

    #[target_feature(enable = "xsave")]
    unsafe fn xgetbv0() -> u64 {
        // SAFETY: the caller checked OSXSAVE, so XGETBV is enabled.
        unsafe { _xgetbv(0) }
    }

    /// 16 lanes as two AVX registers.
    #[derive(Clone, Copy)]
    struct Avx2([__m256; 2]);

    // SAFETY: only instantiated by `chunk_avx2`, which is compiled with and dispatched on
    // AVX2+FMA+F16C (see `Isa::is_available`).
    unsafe impl Lanes for Avx2 {
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            // SAFETY: 16 readable values (caller); AVX available (trait contract).
            unsafe { Avx2([_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(8))]) }
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f32) {
            // SAFETY: as for load.
            unsafe {
                _mm256_storeu_ps(p, self.0[0]);
                _mm256_storeu_ps(p.add(8), self.0[1]);
            }
        }
        #[inline(always)]
        fn splat(x: f32) -> Self {
            // SAFETY: AVX available (trait contract).
            unsafe { Avx2([_mm256_set1_ps(x); 2]) }
        }
        #[inline(always)]
        fn mul_add(self, b: Self, c: Self) -> Self {
            // SAFETY: FMA available (trait contract).
            unsafe {
                Avx2([
                    _mm256_fmadd_ps(self.0[0], b.0[0], c.0[0]),
                    _mm256_fmadd_ps(self.0[1], b.0[1], c.0[1]),
                ])
            }
        }
        #[inline(always)]
        fn mul(self, b: Self) -> Self {
            // SAFETY: AVX available (trait contract).
            unsafe {
                Avx2([
                    _mm256_mul_ps(self.0[0], b.0[0]),
                    _mm256_mul_ps(self.0[1], b.0[1]),
                ])
            }
        }
        #[inline(always)]
        fn add(self, b: Self) -> Self {
            // SAFETY: AVX available (trait contract).
            unsafe {
                Avx2([
                    _mm256_add_ps(self.0[0], b.0[0]),
                    _mm256_add_ps(self.0[1], b.0[1]),
                ])
            }
        }
        #[inline(always)]
        fn sub(self, b: Self) -> Self {
            // SAFETY: AVX available (trait contract).
            unsafe {
                Avx2([
                    _mm256_sub_ps(self.0[0], b.0[0]),
                    _mm256_sub_ps(self.0[1], b.0[1]),
                ])
            }
        }
        #[inline(always)]
        fn max(self, b: Self) -> Self {
            // SAFETY: AVX available (trait contract).
            unsafe {
                Avx2([
                    _mm256_max_ps(self.0[0], b.0[0]),
                    _mm256_max_ps(self.0[1], b.0[1]),
                ])
            }
        }
        #[inline(always)]
        fn exp2(self) -> Self {
            // SAFETY: AVX2+FMA available (trait contract).
            unsafe { Avx2([exp2_256(self.0[0]), exp2_256(self.0[1])]) }
        }
    }

    /// `exp2_lane` on 8 lanes.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[inline(always)]
    unsafe fn exp2_256(x: __m256) -> __m256 {
        // SAFETY: the caller's contract.
        unsafe {
            let x = _mm256_max_ps(x, _mm256_set1_ps(EXP2_MIN));
            let t = _mm256_add_ps(x, _mm256_set1_ps(ROUND_MAGIC));
            let f = _mm256_sub_ps(x, _mm256_sub_ps(t, _mm256_set1_ps(ROUND_MAGIC)));
            let mut p = _mm256_set1_ps(EXP2_C[6]);
            for c in EXP2_C[..6].iter().rev() {
                p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(*c));
            }
            p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(1.0));
            let bias = 127 - ROUND_MAGIC.to_bits() as i32;
            let e = _mm256_slli_epi32::<23>(_mm256_add_epi32(
                _mm256_castps_si256(t),
                _mm256_set1_epi32(bias),
            ));
            _mm256_mul_ps(p, _mm256_castsi256_ps(e))
        }
    }

    /// 16 lanes in one AVX-512 register.
    #[derive(Clone, Copy)]
    struct Avx512(__m512);

    // SAFETY: only instantiated by `chunk_avx512`, which is compiled with and dispatched on
    // AVX-512F (see `Isa::is_available`).
    unsafe impl Lanes for Avx512 {
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            // SAFETY: 16 readable values (caller); AVX-512F available (trait contract).
            unsafe { Avx512(_mm512_loadu_ps(p)) }
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f32) {
            // SAFETY: as for load.
            unsafe { _mm512_storeu_ps(p, self.0) }
        }
        #[inline(always)]
        fn splat(x: f32) -> Self {
            // SAFETY: AVX-512F available (trait contract).
            unsafe { Avx512(_mm512_set1_ps(x)) }
        }
        #[inline(always)]
        fn mul_add(self, b: Self, c: Self) -> Self {
            // SAFETY: AVX-512F available (trait contract).
            unsafe { Avx512(_mm512_fmadd_ps(self.0, b.0, c.0)) }
        }
        #[inline(always)]
        fn mul(self, b: Self) -> Self {
            // SAFETY: AVX-512F available (trait contract).
            unsafe { Avx512(_mm512_mul_ps(self.0, b.0)) }
        }
        #[inline(always)]
        fn add(self, b: Self) -> Self {
            // SAFETY: AVX-512F available (trait contract).
            unsafe { Avx512(_mm512_add_ps(self.0, b.0)) }
        }
        #[inline(always)]
        fn sub(self, b: Self) -> Self {
            // SAFETY: AVX-512F available (trait contract).
            unsafe { Avx512(_mm512_sub_ps(self.0, b.0)) }
        }
        #[inline(always)]
        fn max(self, b: Self) -> Self {
            // SAFETY: AVX-512F available (trait contract).
            unsafe { Avx512(_mm512_max_ps(self.0, b.0)) }
        }
        #[inline(always)]
        fn exp2(self) -> Self {
            // SAFETY: AVX-512F available (trait contract). Same algorithm as `exp2_lane`.
            unsafe {
                let x = _mm512_max_ps(self.0, _mm512_set1_ps(EXP2_MIN));
                let t = _mm512_add_ps(x, _mm512_set1_ps(ROUND_MAGIC));
                let f = _mm512_sub_ps(x, _mm512_sub_ps(t, _mm512_set1_ps(ROUND_MAGIC)));
                let mut p = _mm512_set1_ps(EXP2_C[6]);
                for c in EXP2_C[..6].iter().rev() {
                    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(*c));
                }
                p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(1.0));
                let bias = 127 - ROUND_MAGIC.to_bits() as i32;
                let e = _mm512_slli_epi32::<23>(_mm512_add_epi32(
                    _mm512_castps_si512(t),
                    _mm512_set1_epi32(bias),
                ));
                Avx512(_mm512_mul_ps(p, _mm512_castsi512_ps(e)))
            }
        }
    }

    /// # Safety
    /// See `chunk_generic`; the CPU must have AVX2, FMA and F16C.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub(super) unsafe fn chunk_avx2(b: &Bufs, tiles: usize, d: usize, c: Chunk) {
        // SAFETY: forwarded contract; this function has the features Avx2 needs. 16 registers:
        // 4 keys x 2 halves of accumulators leaves room for the query vector and broadcasts.
        unsafe { chunk_generic::<Avx2, 4, 4>(b, tiles, d, c) }
    }

    /// # Safety
    /// See `chunk_generic`; the CPU must have AVX-512F.
    #[target_feature(enable = "avx512f,avx2,fma,f16c")]
    pub(super) unsafe fn chunk_avx512(b: &Bufs, tiles: usize, d: usize, c: Chunk) {
        // SAFETY: forwarded contract; this function has the features Avx512 needs.
        unsafe { chunk_generic::<Avx512, 8, 8>(b, tiles, d, c) }
    }

    /// # Safety
    /// `src` has `n` readable values, `dst` room for `n`; the CPU must have F16C.
    #[target_feature(enable = "avx,f16c")]
    pub(super) unsafe fn widen_f16c(src: *const f16, dst: *mut f32, n: usize) {
        let mut i = 0;
        // SAFETY: i + 8 <= n values are read and written; F16C available (caller).
        unsafe {
            while i + 8 <= n {
                let h = _mm_loadu_si128(src.add(i).cast());
                _mm256_storeu_ps(dst.add(i), _mm256_cvtph_ps(h));
                i += 8;
            }
            widen_portable(src.add(i), dst.add(i), n - i);
        }
    }

    /// # Safety
    /// `src` has `n` readable values, `dst` room for `n`; the CPU must have AVX-512F.
    #[target_feature(enable = "avx512f,avx,f16c")]
    pub(super) unsafe fn widen_avx512(src: *const f16, dst: *mut f32, n: usize) {
        let mut i = 0;
        // SAFETY: i + 16 <= n values are read and written; AVX-512F available (caller).
        unsafe {
            while i + 16 <= n {
                let h = _mm256_loadu_si256(src.add(i).cast());
                _mm512_storeu_ps(dst.add(i), _mm512_cvtph_ps(h));
                i += 16;
            }
            widen_f16c(src.add(i), dst.add(i), n - i);
        }
    }

    const _: () = assert!(LANES == 16);
}
