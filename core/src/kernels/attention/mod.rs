//! Blockwise online-softmax attention (the FlashAttention recurrence): keys and values are
//! visited chunk by chunk with a running max and running sum per query, so the `Nq x Nk` score
//! matrix never exists and scratch is O(tile), whatever the cache length.
//!
//! How it is fast: queries are processed as tiles of [`LANES`] (one SIMD lane per query), and
//! up to [`TILES`] tiles of one head (a whole 1041-token frame) share every K/V chunk, so a
//! chunk comes from memory once and from L1/L2 for the rest of the group. The micro-kernel is register-blocked like a
//! GEMM's, across up to `BLOCK_TILES` (4) tiles and several keys (or output elements) at once:
//! each broadcast K or V element feeds one FMA per tile. Scores, the softmax statistics and the
//! output accumulator all live "query-lane major", so the row max, the exponentials and the
//! rescaling are plain vector operations with no horizontal reductions. The exponent uses base
//! 2 (log2(e) is folded into the query scale) and a branch-free polynomial, so it vectorises
//! too. f16 chunks are widened once per chunk into scratch; f32 pages are read in place, their
//! value rows prefetched while the keys are scored.
//!
//! The inner loops are written once, generically over a 16-lane vector type ([`Lanes`]), and
//! instantiated for a portable array type (autovectorised by LLVM: NEON on aarch64, SSE2 on
//! x86-64) and, on x86-64, for AVX2+FMA+F16C and AVX-512F, picked at run time via CPUID.
//! One file per instruction set: `portable.rs`, `x86.rs` (AVX2, AVX-512), `arm.rs` (NEON);
//! int8 KV pages on int8 dot products (VNNI, SDOT) in `int8_dot.rs`; bf16 operands with f32
//! sums (for bf16 and int8 compute) in `bf16.rs` (the driver and portable definition),
//! `avx512_bf16.rs` (`vdpbf16ps`, and the zmm steps both x86 bf16 paths share) and
//! `amx_bf16.rs` (AMX-BF16). [`AttentionKernel`], named per precision by the compute context,
//! is the one place that picks the path of a call (and what the reports name).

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
/// Most tiles of one head in a work item; all of an item's tiles share each K/V chunk, so the
/// chunk comes from memory once and from L1/L2 for the rest. A published frame (1041 tokens, 66
/// tiles) is one item per head: each chunk is read (and f16 widened) once per head and call,
/// not once per 256 queries as before, when the pages, far bigger than L2, were swept from
/// memory five times per head. Items get fewer tiles only where the heads alone are fewer
/// than the threads ([`item_queries`]).
pub const TILES: usize = 72;
/// Most tiles the micro-kernel updates at once (its register block; see [`chunk_tiles`]).
const BLOCK_TILES: usize = 4;
/// Most queries per work item (one head of at most `GROUP` consecutive queries).
const GROUP: usize = LANES * TILES;

/// Queries per work item for `n` queries of `heads` heads on `threads` threads: the query
/// tiles spread evenly over as few items per head as [`TILES`] allows, or over enough for
/// every thread to get one where the heads are fewer than the threads. A multiple of
/// [`LANES`], at most `GROUP`, and at least 1 (for `n` ≥ 1).
pub(crate) const fn item_queries(n: usize, heads: usize, threads: usize) -> usize {
    let tiles = n.div_ceil(LANES);
    let mut groups = tiles.div_ceil(TILES);
    if groups.saturating_mul(heads) < threads {
        groups = threads.div_ceil(if heads == 0 { 1 } else { heads });
        if groups > tiles {
            groups = tiles;
        }
    }
    if groups == 0 {
        return LANES;
    }
    tiles.div_ceil(groups) * LANES
}
/// Keys scored per step of the recurrence.
const KT: usize = 64;
/// Slack so each task's scratch can start on a 64-byte boundary.
const ALIGN: usize = 16;

/// Scratch (f32 elements) of one task: transposed queries and accumulators of a group, its
/// running max and sum, every tile's scores, and a widened K and V chunk for f16 storage.
const fn per_task(head_dim: usize) -> usize {
    2 * GROUP * head_dim + 2 * GROUP + BLOCK_TILES * LANES * KT + 2 * KT * head_dim + ALIGN
}

/// Scratch (f32 elements) for [`attention`] (and every [`AttentionKernel`]: the bf16 path's
/// need is included) with `threads` tasks and heads of `head_dim`. Independent of the number
/// of keys and queries.
pub const fn attention_scratch_len(threads: usize, head_dim: usize) -> usize {
    let f32 = threads * per_task(head_dim);
    let bf16 = bf16::attention_bf16_scratch_len(threads, head_dim);
    if bf16 > f32 {
        bf16
    } else {
        f32
    }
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

/// `out = softmax(q · kᵀ / √d) · v` per head, over every block of `kv`, in f32 (int8 pages on
/// the int8 dot products where the CPU has them): [`AttentionKernel::F32`]'s path.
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
    AttentionKernel::F32.run(par, shape, q, q_stride, kv, out, out_stride, scratch)
}

/// The attention a precision runs, as the compute context names it
/// (`ComputeContext::attention`): the one place that decides the path of a call, used by the
/// model's blocks and by the reports (`summary.json`'s `"kernels": {"attention": ..}`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttentionKernel {
    /// f32 arithmetic on [`Isa::best`]; int8 pages on [`int8_dot::DotIsa::best`] where the CPU
    /// has a dot-product path (else dequantised per chunk).
    F32,
    /// bf16 operands with f32 sums ([`bf16`]) over f32 and f16 pages; int8 pages as for `F32`.
    Bf16(bf16::Bf16Attention),
}

/// What a call's KV pages are stored as (the part of a call that picks the path).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KvStorage {
    /// f32 or f16 pages (or the frame's own f32 tokens).
    Float,
    /// int8 pages ([`KvData::I8`]).
    Int8,
}

/// The paths of one [`AttentionKernel`] call, decided by [`AttentionKernel::path`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttentionPath {
    F32(Isa),
    Int8Dot(int8_dot::DotIsa),
    Bf16(bf16::Bf16Attention),
}

impl AttentionPath {
    /// The name `info` and `summary.json` print (`"avx512-f32"`, `"avx512-vnni"`, `"amx-bf16"`).
    pub fn name(&self) -> &'static str {
        match self {
            AttentionPath::F32(Isa::Portable) => "portable-f32",
            AttentionPath::F32(Isa::Avx2) => "avx2-f32",
            AttentionPath::F32(Isa::Avx512) => "avx512-f32",
            AttentionPath::F32(Isa::Neon) => "neon-f32",
            AttentionPath::Int8Dot(isa) => isa.name(),
            AttentionPath::Bf16(k) => k.name(),
        }
    }
}

impl AttentionKernel {
    /// The path a call over pages stored as `kv` takes on this CPU.
    pub fn path(&self, kv: KvStorage) -> AttentionPath {
        match (kv, self) {
            // A bf16 precision reads every page storage (int8 rows widened per chunk, once
            // for all the queries of a head): on AVX512-BF16 / AMX that outruns the int8 dot
            // products, whose softmax is portable code (1041 queries x 10k int8 keys, one Zen 5
            // core: 141-149 ms against 154-237).
            (_, AttentionKernel::Bf16(k)) => AttentionPath::Bf16(*k),
            (KvStorage::Int8, AttentionKernel::F32) => match int8_dot::DotIsa::best() {
                Some(isa) => AttentionPath::Int8Dot(isa),
                None => AttentionPath::F32(Isa::best()),
            },
            (KvStorage::Float, AttentionKernel::F32) => AttentionPath::F32(Isa::best()),
        }
    }

    /// [`attention`]'s contract on the path [`Self::path`] names for `kv`'s pages (blocks of
    /// mixed storage count as int8 if any is: the int8 and f32 paths read every storage).
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &self,
        par: &dyn Parallel,
        shape: Heads,
        q: &[f32],
        q_stride: usize,
        kv: &dyn KvBlocks,
        out: &mut [f32],
        out_stride: usize,
        scratch: &mut [f32],
    ) -> Result<()> {
        let mut int8 = false;
        kv.for_each_block(&mut |b| int8 |= matches!(b.k, KvData::I8 { .. }) || matches!(b.v, KvData::I8 { .. }));
        let storage = if int8 { KvStorage::Int8 } else { KvStorage::Float };
        match self.path(storage) {
            AttentionPath::Bf16(k) => k.run(par, shape, q, q_stride, kv, out, out_stride, scratch),
            AttentionPath::Int8Dot(isa) => {
                if let Some(r) = int8_dot::dispatch(Some(isa), par, shape, q, q_stride, kv, out, out_stride, scratch) {
                    return r;
                }
                attention_isa(Isa::best(), par, shape, q, q_stride, kv, out, out_stride, scratch)
            }
            AttentionPath::F32(isa) => attention_isa(isa, par, shape, q, q_stride, kv, out, out_stride, scratch),
        }
    }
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
    check_rows(shape, q.len(), q_stride, out.len(), out_stride)?;
    let mut bad = false;
    kv.for_each_block(&mut |b| bad |= !block_ok(b, heads, d));
    if bad {
        return Err(Error::BadInput {
            what: "attention: KV block shorter than its strides imply",
        });
    }
    let group = item_queries(n, heads, par.threads().max(1));
    let groups = n.div_ceil(group);
    let items = groups.checked_mul(heads).ok_or(Error::BadInput {
        what: "attention: shape overflows",
    })?;
    let tasks = par.threads().max(1).min(items);
    // Checked: on 32-bit targets a huge head_dim could wrap the size and pass the test below.
    let need = d
        .checked_mul(2 * GROUP + 2 * KT)
        .and_then(|v| v.checked_add(per_task(0)))
        .and_then(|per| per.checked_mul(tasks));
    // Every kernel asks for the one size callers allocate, `attention_scratch_len` (for small
    // heads the bf16 kernel's need, above this kernel's own), so a buffer sized for one kernel
    // is refused or accepted alike by all.
    let shared = bf16::attention_bf16_scratch_len(tasks, d);
    if need.is_none_or(|n| scratch.len() < n.max(shared)) {
        return Err(Error::BufferTooSmall {
            what: "attention scratch",
            needed: (tasks as u64)
                .saturating_mul((d as u64).saturating_mul((2 * GROUP + 2 * KT) as u64) + per_task(0) as u64)
                .max(shared as u64),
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
        group,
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

/// Whether `n` query rows and output rows (of `heads * head_dim` values, `*_stride` apart) fit
/// their buffers without overlapping one another: the checks every attention kernel makes.
fn check_rows(shape: Heads, q_len: usize, q_stride: usize, out_len: usize, out_stride: usize) -> Result<()> {
    let Heads { n, heads, head_dim: d } = shape;
    let bad = |what| Err(Error::BadInput { what });
    let Some(width) = heads.checked_mul(d) else { return bad("attention: shape overflows") };
    let need = |stride: usize| (n - 1).checked_mul(stride).and_then(|v| v.checked_add(width));
    if need(q_stride).is_none_or(|v| q_len < v) || need(out_stride).is_none_or(|v| out_len < v) {
        return bad("attention: query or output buffer too short");
    }
    if n > 1 && out_stride < width {
        return bad("attention: output rows overlap");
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
    /// Queries per work item ([`item_queries`]).
    group: usize,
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
    /// Writes a group's outputs ([`write_group`]'s contract and bits).
    write: WriteGroup,
}

type WriteGroup = unsafe fn(RawOut, usize, usize, usize, usize, usize, usize, &[f32], &[f32]);

impl Kernels {
    fn for_isa(isa: Isa) -> Kernels {
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => Kernels {
                chunk: x86::chunk_avx512,
                widen: x86::widen_avx512,
                write: x86::write_group_avx512,
            },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => Kernels {
                chunk: x86::chunk_avx2,
                widen: x86::widen_f16c,
                write: write_group,
            },
            #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
            Isa::Neon => Kernels {
                chunk: arm::chunk_neon,
                widen: widen_portable,
                write: write_group,
            },
            _ => Kernels {
                chunk: chunk_portable,
                widen: widen_portable,
                write: write_group,
            },
        }
    }
}

impl Ctx<'_> {
    /// Queries `[g*group, ...)` of head `h` against every key.
    fn item(&self, g: usize, h: usize, kv: &dyn KvBlocks, scratch: &mut [f32]) {
        let (d, group) = (self.d, self.group);
        let q0 = g * group;
        let nq = group.min(self.n - q0);
        let tiles = nq.div_ceil(LANES);
        let off = scratch.as_ptr().align_offset(64).min(ALIGN);
        // Carved for this call's group (at most GROUP, which `per_task` counts).
        let (qt, rest) = scratch[off..].split_at_mut(group * d);
        let (ot, rest) = rest.split_at_mut(group * d);
        let (m, rest) = rest.split_at_mut(group);
        let (l, rest) = rest.split_at_mut(group);
        let (s, rest) = rest.split_at_mut(BLOCK_TILES * LANES * KT);
        let (kbuf, vbuf) = rest.split_at_mut(KT * d);

        // Transposed, pre-scaled queries: tile t, element e, lane i at t*LANES*d + e*LANES + i.
        // Padding lanes are zero, so they score 0 and stay finite; they are never written out.
        qt.fill(0.0);
        for i in 0..nq {
            // Rows are a whole stride apart (12 kB in the fused qkv buffer), which no hardware
            // prefetcher follows: ask for the row eight ahead while this one is transposed.
            if i + 8 < nq {
                let ahead = &self.q[(q0 + i + 8) * self.q_stride + h * d..][..d];
                for o in (0..d).step_by(LINE) {
                    prefetch(ahead[o..].as_ptr());
                }
            }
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

        // SAFETY: the rows were checked against `out` in attention_isa, and (query, head) pairs
        // are split among tasks without overlap.
        // (The kernel's writer: the vector one reads the same products.)
        unsafe { (self.kern.write)(self.out, self.out_stride, q0, nq, h, d, d, ot, l) };
    }
}

/// Writes one group's outputs: query `q0 + i`, head `h`, is the query-lane-major accumulator
/// `ot` (tile of `dt` ≥ `d` rows, element, lane) divided by its softmax sum in `l` (zero where
/// no key scored).
///
/// # Safety
/// Every row `(q0 + i) * out_stride + h * d .. + d` for `i < nq` lies inside the output `out`
/// points into ([`check_rows`]), and no other task writes those elements meanwhile.
#[allow(clippy::too_many_arguments)]
unsafe fn write_group(out: RawOut, out_stride: usize, q0: usize, nq: usize, h: usize, d: usize, dt: usize, ot: &[f32], l: &[f32]) {
    for i in 0..nq {
        let (t, lane) = (i / LANES, i % LANES);
        let sum = l[t * LANES + lane];
        let inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
        let row = (q0 + i) * out_stride + h * d;
        for e in 0..d {
            let v = ot[t * LANES * dt + e * LANES + lane] * inv;
            // SAFETY: inside `out` and this task's alone (the caller's contract).
            unsafe { out.ptr().add(row + e).write(v) };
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

/// The updates of one chunk for the `T` tiles `t0..t0 + T` of the group: scores,
/// online-softmax rescale, P·V.
///
/// Register-blocked like a GEMM micro-kernel, across tiles as well as keys: the scores use
/// `T x KB` vector accumulators (per element of a key row, `T` query loads and `KB` broadcasts
/// feed `T·KB` FMAs), the P·V update `T x EB` (per key, `T` weight loads and `EB` broadcasts).
/// With one tile at a time every FMA needed its own broadcast: the loop was load-bound.
///
/// # Safety
/// As for [`Kernels::chunk`]: `b` holds the buffers split off in `Ctx::item`, `c` valid rows,
/// `T <= BLOCK_TILES`, `t0 + T <= TILES`, and `L` must be usable on this CPU.
// Index loops over the register blocks are meant to be fully unrolled.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
unsafe fn chunk_tiles<L: Lanes, const T: usize, const KB: usize, const EB: usize>(
    b: &Bufs,
    t0: usize,
    d: usize,
    c: Chunk,
) {
    let n = c.len;
    // SAFETY (whole block): every offset stays inside the buffer it indexes: qt/ot hold
    // TILES*LANES*d, m/l TILES*LANES, s BLOCK_TILES*KT*LANES with n <= KT, and K/V rows j < n
    // hold d elements at j*stride; T <= BLOCK_TILES and t0 + T <= TILES (caller).
    unsafe {
        let mut mx = [L::splat(f32::NEG_INFINITY); T];
        // Wide blocks first, then narrower ones for the keys left over (64 = 6·10 + 4).
        let mut j = scores::<L, T, KB>(b, t0, d, c, 0, &mut mx);
        j = scores::<L, T, 4>(b, t0, d, c, j, &mut mx);
        scores::<L, T, 1>(b, t0, d, c, j, &mut mx);

        // Online softmax per tile: new running max, rescale factor of everything so far, and
        // the weights, written over the scores.
        let mut corr = [L::splat(0.0); T];
        for t in 0..T {
            let s = b.s.add(t * KT * LANES);
            let (m, l) = (b.m.add((t0 + t) * LANES), b.l.add((t0 + t) * LANES));
            let m_old = L::load(m);
            let m_new = m_old.max(mx[t]);
            corr[t] = m_old.sub(m_new).exp2();
            let mut sum = L::splat(0.0);
            for j in 0..n {
                let p = L::load(s.add(j * LANES)).sub(m_new).exp2();
                p.store(s.add(j * LANES));
                sum = sum.add(p);
            }
            L::load(l).mul_add(corr[t], sum).store(l);
            m_new.store(m);
        }

        let mut e = weighted_values::<L, T, EB>(b, t0, d, c, 0, &corr);
        e = weighted_values::<L, T, 4>(b, t0, d, c, e, &corr);
        weighted_values::<L, T, 1>(b, t0, d, c, e, &corr);
    }
}

/// Scores of keys `j..` in blocks of `KB` while a whole block fits, for tiles `t0..t0 + T`:
/// `s[t][key] = q[t] · k[key]` (query-lane major), folding each into the tile's max `mx[t]`.
/// Returns the first key not scored.
///
/// # Safety
/// As for [`chunk_tiles`].
#[allow(clippy::needless_range_loop)]
#[inline(always)]
unsafe fn scores<L: Lanes, const T: usize, const KB: usize>(
    b: &Bufs,
    t0: usize,
    d: usize,
    c: Chunk,
    mut j: usize,
    mx: &mut [L; T],
) -> usize {
    // SAFETY: see `chunk_tiles`; keys j..j + KB < n are rows of the chunk.
    unsafe {
        let qt = b.qt.add(t0 * LANES * d);
        while j + KB <= c.len {
            // The P·V pass reads the value rows a few elements at a time, down the rows: no
            // stream the hardware prefetcher follows, and on the arena's pages it missed L1 on
            // every line. Fetching these keys' value rows now hides that behind the FMAs (once
            // per chunk: the group's later tiles find them in L1/L2).
            if t0 == 0 {
                for r in 0..KB {
                    let vrow = c.v.add((j + r) * c.v_stride);
                    for o in (0..d).step_by(LINE) {
                        prefetch(vrow.add(o));
                    }
                }
            }
            let mut acc = [[L::splat(0.0); KB]; T];
            let krow = c.k.add(j * c.k_stride);
            for e in 0..d {
                let mut qv = [L::splat(0.0); T];
                for t in 0..T {
                    qv[t] = L::load(qt.add((t * d + e) * LANES));
                }
                for r in 0..KB {
                    let kv = L::splat(*krow.add(r * c.k_stride + e));
                    for t in 0..T {
                        acc[t][r] = qv[t].mul_add(kv, acc[t][r]);
                    }
                }
            }
            for t in 0..T {
                let s = b.s.add(t * KT * LANES);
                for r in 0..KB {
                    acc[t][r].store(s.add((j + r) * LANES));
                    mx[t] = mx[t].max(acc[t][r]);
                }
            }
            j += KB;
        }
        j
    }
}

/// f32 per cache line (64 bytes on every target this runs on; only a prefetch distance).
const LINE: usize = 16;

/// Asks for the cache line holding `p` in L1: a hint, which never faults and changes no result.
#[inline(always)]
fn prefetch(p: *const f32) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: PREFETCHT0 is SSE (baseline on x86-64) and never faults.
    unsafe {
        use core::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        _mm_prefetch::<_MM_HINT_T0>(p.cast())
    }
    #[cfg(target_arch = "aarch64")]
    // SAFETY: PRFM is a hint and never faults.
    unsafe {
        core::arch::asm!("prfm pldl1keep, [{0}]", in(reg) p, options(nostack, readonly, preserves_flags))
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    let _ = p;
}

/// `ot[t][e] = ot[t][e] · corr[t] + Σ_key p[t][key] · v[key][e]` for output elements `e..` in
/// blocks of `EB` while a whole block fits, for tiles `t0..t0 + T`. Returns the first element
/// not updated.
///
/// # Safety
/// As for [`chunk_tiles`]; the scores already hold the weights.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
unsafe fn weighted_values<L: Lanes, const T: usize, const EB: usize>(
    b: &Bufs,
    t0: usize,
    d: usize,
    c: Chunk,
    mut e: usize,
    corr: &[L; T],
) -> usize {
    // SAFETY: see `chunk_tiles`; elements e..e + EB <= d of every value row.
    unsafe {
        let ot = b.ot.add(t0 * LANES * d);
        while e + EB <= d {
            let mut acc = [[L::splat(0.0); EB]; T];
            for t in 0..T {
                for r in 0..EB {
                    acc[t][r] = L::load(ot.add((t * d + e + r) * LANES)).mul(corr[t]);
                }
            }
            for j in 0..c.len {
                let mut p = [L::splat(0.0); T];
                for t in 0..T {
                    p[t] = L::load(b.s.add((t * KT + j) * LANES));
                }
                let vrow = c.v.add(j * c.v_stride + e);
                for r in 0..EB {
                    let vv = L::splat(*vrow.add(r));
                    for t in 0..T {
                        acc[t][r] = p[t].mul_add(vv, acc[t][r]);
                    }
                }
            }
            for t in 0..T {
                for r in 0..EB {
                    acc[t][r].store(ot.add((t * d + e + r) * LANES));
                }
            }
            e += EB;
        }
        e
    }
}

/// [`chunk_tiles`] one tile at a time, for vector types that fill the registers with one
/// tile's accumulators (16 lanes take several registers there).
///
/// # Safety
/// As for [`Kernels::chunk`].
#[inline(always)]
unsafe fn chunk_each_tile<L: Lanes, const KB: usize, const EB: usize>(
    b: &Bufs,
    tiles: usize,
    d: usize,
    c: Chunk,
) {
    for t in 0..tiles {
        // SAFETY: forwarded contract; t < tiles <= TILES.
        unsafe { chunk_tiles::<L, 1, KB, EB>(b, t, d, c) }
    }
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

mod portable;
use portable::chunk_portable;

#[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
mod arm;

#[cfg(target_arch = "x86_64")]
mod x86;

pub mod int8_dot;

pub mod bf16;

#[cfg(target_arch = "x86_64")]
mod avx512_bf16;

#[cfg(target_arch = "x86_64")]
mod amx_bf16;
