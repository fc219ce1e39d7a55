//! Attention with bf16 operands and f32 sums (issue 12): `S = Q·Kᵀ` and `O += P·V` with the
//! pre-scaled queries, the keys, the softmax weights P and the values rounded to bf16 (nearest
//! even), every product summed in f32; the online softmax (running max and sum, the rescale)
//! is the f32 kernel's, in f32, with a shorter exponential ([`exp2_weight`]: degree 5,
//! relative error < 3e-7). Reads f32, f16 and int8 KV pages (int8 rows widened as `q · scale`
//! in f32, then rounded like the others).
//!
//! The definition every path computes (the portable one in plain Rust, the tests' reference):
//! - `q̃ = bf16(q · log2(e)/√d)`, `k̃ = bf16(k)`, `ṽ = bf16(v)` (f16 pages widened exactly first; int8 rows
//!   widened to `q · scale` in f32),
//! - `s_j = Σ_e q̃_e · k̃_je` in f32 (each product exact; the AMX unit's order is its own),
//! - per chunk of [`KT`] keys: `m' = max(m, max_j s_j)`, `p_j = exp2(s_j − m')`, `l' = l·exp2(m −
//!   m') + Σ_j p_j` (f32, the unrounded `p_j`; even and odd keys summed apart, then added), `o' = o·exp2(m − m') + Σ_j bf16(p_j) · ṽ_j`,
//! - `out = o / l`.
//!
//! Orientation: both products are computed transposed, `Sᵀ = K·Qᵀ` and `Oᵀ += Vᵀ·Pᵀ`, so the
//! scores and the accumulator come out query-lane major (one row = [`LANES`] queries), as in the
//! f32 kernel: the softmax is plain vector code with no horizontal reductions. Buffers (the AMX
//! tile operands; the portable path reads the same ones), `dp` = `head_dim` rounded up to 32
//! (one tile row of bf16), padding zero:
//! - queries `[tile][dp/2][LANES][2]` (the B operand of `Sᵀ`), once per work item (up to
//!   [`super::TILES`] tiles of one head),
//! - a K chunk `[KT][dp]` (A of `Sᵀ`) and a V chunk transposed `[dp][KT]` (A of `Oᵀ`), converted
//!   once per chunk and read by every tile of the item,
//! - the weights of a tile and chunk `[KT/2][LANES][2]` (B of `Oᵀ`) and its scores `[KT][LANES]`,
//!   two of each: tile t's P·V runs one step after its softmax (`Ctx::chunk`'s pipeline), or
//!   one pair's where the products take two tiles per call (`Products::PAIRED`),
//! - the accumulator `[tile][dp][LANES]` f32 (C of `Oᵀ`).

use super::{block_ok, check_rows, f16_bits_to_f32, EXP2_MIN, ROUND_MAGIC, write_group, Heads, KvBlock, KvBlocks, KvData, RawOut, LANES};
use crate::error::{Error, Result};
use crate::kernels::cpu::Cpu;
use crate::parallel::{split_range, Parallel};
use core::sync::atomic::{AtomicBool, Ordering};

/// Most queries of one work item (one head): [`super::TILES`] tiles, as for the f32 kernel
/// (and for the same reason: each K/V chunk read and converted once per head and call).
const GROUP: usize = LANES * super::TILES;
/// Keys per step of the recurrence: four AMX tiles of 16 keys, two K steps of 32 for P·V.
pub const KT: usize = 64;
/// Head dimensions are padded to this (bf16 values in one 64-byte tile row).
const DPAD: usize = 32;

/// The bf16 attention paths.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bf16AttnIsa {
    /// Plain Rust on the same buffers: the definition the others are tested against.
    Portable,
    /// x86-64 AVX512-BF16 `vdpbf16ps` for both products (Zen 4, Zen 5; Sapphire Rapids prefers
    /// AMX), the conversions and softmax in AVX-512F.
    Avx512,
    /// x86-64 AMX-BF16 `tdpbf16ps` for both products, the softmax in AVX-512F, f16 pages
    /// converted by AVX512-BF16.
    Amx,
}

impl Bf16AttnIsa {
    /// Every path, the reference first, the fastest last.
    pub const ALL: [Bf16AttnIsa; 3] = [Bf16AttnIsa::Portable, Bf16AttnIsa::Avx512, Bf16AttnIsa::Amx];

    /// The kernel's name, as `info` and `summary.json` print it.
    pub fn name(self) -> &'static str {
        match self {
            Bf16AttnIsa::Portable => "bf16-portable",
            Bf16AttnIsa::Avx512 => "avx512-bf16",
            Bf16AttnIsa::Amx => "amx-bf16",
        }
    }

    /// The kernel, if `cpu` runs it (AVX-512F and AVX512-BF16, which `Cpu` reports only with
    /// AVX-512BW, for both vector paths; AMX also needs the tile state granted).
    pub fn kernel(self, cpu: &Cpu) -> Option<Bf16Attention> {
        match self {
            Bf16AttnIsa::Portable => Some(Bf16Attention { isa: self }),
            #[cfg(target_arch = "x86_64")]
            Bf16AttnIsa::Avx512 if cpu.avx512f && cpu.avx512_bf16 => Some(Bf16Attention { isa: self }),
            #[cfg(target_arch = "x86_64")]
            Bf16AttnIsa::Amx if cpu.amx_bf16 && cpu.avx512f && cpu.avx512_bf16 => Some(Bf16Attention { isa: self }),
            _ => {
                let _ = cpu;
                None
            }
        }
    }

    /// The fastest path `cpu` runs beyond the portable one, if any.
    pub fn best(cpu: &Cpu) -> Option<Bf16Attention> {
        Bf16AttnIsa::ALL[1..].iter().rev().find_map(|i| i.kernel(cpu))
    }
}

/// A bf16 attention path this CPU was checked to run (only [`Bf16AttnIsa::kernel`] makes one).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Bf16Attention {
    isa: Bf16AttnIsa,
}

impl Bf16Attention {
    pub fn isa(&self) -> Bf16AttnIsa {
        self.isa
    }
    pub fn name(&self) -> &'static str {
        self.isa.name()
    }

    /// [`super::attention`]'s contract in bf16 (see the module docs), over f32 and f16 blocks.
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
        attention_bf16(self.isa, par, shape, q, q_stride, kv, out, out_stride, scratch)
    }
}

const fn pad(d: usize) -> usize {
    d.div_ceil(DPAD) * DPAD
}

/// Scratch (f32 elements) of one task for heads of `d` (padded to `dp`), `None` on overflow:
/// queries (bf16), accumulators, max and sum, two tiles' scores and weights (bf16), a K, a
/// transposed V and a row-major V chunk (bf16), 64-byte alignment slack.
const fn per_task(d: usize) -> Option<usize> {
    let Some(dp) = d.checked_add(DPAD - 1) else { return None };
    let dp = dp / DPAD * DPAD;
    let Some(gd) = GROUP.checked_mul(dp) else { return None };
    let Some(v) = (gd / 2).checked_add(gd) else { return None };
    // kb, vt, vrow: KT·dp/2 f32 elements each.
    let Some(kd) = KT.checked_mul(dp) else { return None };
    let Some(v) = v.checked_add(kd / 2 * 3) else { return None };
    v.checked_add(2 * GROUP + 2 * KT * LANES + KT * LANES + 16)
}

/// Scratch (f32 elements) the bf16 kernel needs for `threads` tasks (saturating).
pub const fn attention_bf16_scratch_len(threads: usize, head_dim: usize) -> usize {
    match per_task(head_dim) {
        Some(p) => threads.saturating_mul(p),
        None => usize::MAX,
    }
}

/// Rounds to bf16, nearest even (NaNs quieted, as `half::bf16::from_f32`), branch-free so that
/// loops over it vectorise.
#[inline(always)]
pub fn bf16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    let rounded = (b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16) as u16;
    let nan = ((b >> 16) | 0x40) as u16;
    if b & 0x7fff_ffff > 0x7f80_0000 {
        nan
    } else {
        rounded
    }
}

/// Coefficients c₁..c₅ of the softmax's `2^f = 1 + f(c₁ + f(c₂ + …))` on [-1/2, 1/2]
/// (interpolation at the Chebyshev nodes, rounded to f32; c₁ comes out as ln 2): relative error below 3e-7 in f32
/// Horner steps, with or without FMA (2.8e-7 measured on a 400k-point grid), inside the
/// η = 1e-6 the derived bound allows. Two terms fewer than the f32 kernel's degree-7
/// polynomial: the weights are rounded to bf16 (2⁻⁸) right after.
pub(super) const EXP2_W: [f32; 5] = [core::f32::consts::LN_2, 0.240_223_5, 0.055_503_81, 0.009_666_368, 0.001_338_130_2];

/// The softmax's base-2 exponential: [`EXP2_W`] after the f32 kernel's range reduction
/// (`x` rounded to the nearest integer n, `2^n` built in the exponent field, inputs below
/// -100 give 2^-100 so the result is always normal). Exact at 0 (the "max did not move"
/// test relies on it).
#[inline(always)]
pub fn exp2_weight(x: f32) -> f32 {
    let x = x.max(EXP2_MIN);
    let t = x + ROUND_MAGIC;
    let f = x - (t - ROUND_MAGIC);
    let mut p = EXP2_W[4];
    for c in EXP2_W[..4].iter().rev() {
        p = p * f + c;
    }
    p = p * f + 1.0;
    let n = (t.to_bits() as i32).wrapping_sub(ROUND_MAGIC.to_bits() as i32);
    p * f32::from_bits(((n + 127) << 23) as u32)
}

#[inline(always)]
fn widen(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// [`Bf16Attention::run`] on a path (checked by the caller: [`Bf16AttnIsa::kernel`]).
#[allow(clippy::too_many_arguments)]
fn attention_bf16(
    isa: Bf16AttnIsa,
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
    check_rows(shape, q.len(), q_stride, out.len(), out_stride)?;
    let mut bad = false;
    kv.for_each_block(&mut |b| bad |= !block_ok(b, heads, d));
    if bad {
        return Err(Error::BadInput { what: "attention_bf16: KV block shorter than its strides imply" });
    }
    let threads = par.threads().max(1);
    let group = super::item_queries(n, heads, threads);
    let groups = n.div_ceil(group);
    let items = groups.checked_mul(heads).ok_or(Error::BadInput { what: "attention: shape overflows" })?;
    let tasks = threads.min(items);
    let per = per_task(d).ok_or(Error::BadInput { what: "attention: shape overflows" })?;
    let need = attention_bf16_scratch_len(tasks, d);
    if scratch.len() < need {
        return Err(Error::BufferTooSmall { what: "attention scratch", needed: need as u64, got: scratch.len() as u64 });
    }
    let ctx = Ctx {
        n,
        heads,
        d,
        dp: pad(d),
        group,
        q,
        q_stride,
        out: RawOut(out.as_mut_ptr()),
        out_stride,
        scale: core::f32::consts::LOG2_E / libm::sqrtf(d as f32),
        failed: AtomicBool::new(false),
    };
    let scr = RawOut(scratch.as_mut_ptr());
    par.run(tasks, &|t| {
        // SAFETY: task t alone uses elements [t*per, (t+1)*per) of scratch, which is at least
        // tasks*per long (checked above); the scratch borrow outlives `run`.
        let s = unsafe { core::slice::from_raw_parts_mut(scr.ptr().add(t * per), per) };
        let range = split_range(items, tasks, t);
        match isa {
            // SAFETY: `Bf16AttnIsa::kernel` offered AMX only where the CPU has it, the tile
            // state granted, and AVX-512F.
            #[cfg(target_arch = "x86_64")]
            Bf16AttnIsa::Amx => unsafe { super::amx_bf16::items(&ctx, range, kv, s) },
            // SAFETY: offered only where the CPU has AVX-512F and AVX512-BF16.
            #[cfg(target_arch = "x86_64")]
            Bf16AttnIsa::Avx512 => unsafe { super::avx512_bf16::items(&ctx, range, kv, s) },
            _ => ctx.items::<Portable>(range, kv, s),
        }
    });
    if ctx.failed.load(Ordering::Relaxed) {
        return Err(Error::BadInput { what: "attention: KV blocks changed during the call" });
    }
    Ok(())
}

pub(super) struct Ctx<'a> {
    n: usize,
    heads: usize,
    d: usize,
    dp: usize,
    /// Queries per work item, a multiple of `LANES`, at most `GROUP`.
    group: usize,
    q: &'a [f32],
    q_stride: usize,
    out: RawOut,
    out_stride: usize,
    scale: f32,
    failed: AtomicBool,
}

/// The two products of one tile, per instruction set. Buffers as in the module docs.
///
/// # Safety
/// Implementations may use CPU extensions: only run them where [`Bf16AttnIsa::kernel`] said so.
pub(super) unsafe trait Products {
    /// `s[j][lane] = Σ_e q̃[lane][e] · k̃[j][e]` for all `KT` keys.
    ///
    /// # Safety
    /// `qb`: `dp·LANES` bf16 (`[dp/2][LANES][2]`), `kb`: `KT·dp`, `s`: `KT·LANES` f32.
    unsafe fn scores(qb: *const u16, kb: *const u16, s: *mut f32, dp: usize);
    /// `o[e][lane] += Σ_j p[j][lane] · ṽ[j][e]` for all `KT` keys.
    ///
    /// # Safety
    /// `vt`: `dp·KT` bf16 (`[dp][KT]`), `pb`: `KT/2·LANES` pairs (`[KT/2][LANES]`, the even
    /// key in the low half), `o`: `dp·LANES` f32.
    unsafe fn weighted_values(vt: *const u16, pb: *const u32, o: *mut f32, dp: usize);

    /// True where the products run two tiles per call ([`Products::scores_pair`],
    /// [`Products::weighted_values_pair`]) and the chunk loop goes pair by pair instead of
    /// pipelining single tiles (`Ctx::chunk`).
    const PAIRED: bool = false;

    /// [`Products::scores`] of two adjacent tiles: queries `qb` and `qb + LANES·dp`, scores
    /// `s` and `s + KT·LANES`; the same bits as two calls.
    ///
    /// # Safety
    /// As for two calls of [`Products::scores`] on those buffers.
    #[inline(always)]
    unsafe fn scores_pair(qb: *const u16, kb: *const u16, s: *mut f32, dp: usize) {
        // SAFETY: the caller's contract.
        unsafe {
            Self::scores(qb, kb, s, dp);
            Self::scores(qb.add(LANES * dp), kb, s.add(KT * LANES), dp);
        }
    }

    /// [`Products::weighted_values`] of two adjacent tiles: weights `pb` and `pb + KT/2·LANES`,
    /// accumulators `o` and `o + dp·LANES`; the same bits as two calls.
    ///
    /// # Safety
    /// As for two calls of [`Products::weighted_values`] on those buffers.
    #[inline(always)]
    unsafe fn weighted_values_pair(vt: *const u16, pb: *const u32, o: *mut f32, dp: usize) {
        // SAFETY: the caller's contract.
        unsafe {
            Self::weighted_values(vt, pb, o, dp);
            Self::weighted_values(vt, pb.add(KT / 2 * LANES), o.add(dp * LANES), dp);
        }
    }

    /// [`Ctx::chunk`] on these products, compiled with the instruction set's features (the
    /// chunk loop runs inside a closure over the blocks, which would not inherit them).
    ///
    /// # Safety
    /// As for the products; `b` carved by `Ctx::item`.
    unsafe fn chunk(ctx: &Ctx<'_>, b: &mut Bufs<'_>, pending: usize, next: Option<Next<'_, '_>>, tiles: usize) -> bool;

    /// The online-softmax step of one tile, as [`softmax`] defines it; `ahead` names two
    /// regions the next products read (`KT/2` and `KT` cache lines), which a path may
    /// prefetch meanwhile (a hint: nothing is read from them).
    ///
    /// # Safety
    /// As for the products.
    #[inline(always)]
    unsafe fn softmax(s: &[f32], len: usize, m: &mut [f32], l: &mut [f32], pb: &mut [u32], ot: &mut [f32], ahead: Ahead) {
        let _ = ahead;
        softmax(s, len, m, l, pb, ot)
    }

    /// [`Ctx::load_queries`] (the same bits).
    ///
    /// # Safety
    /// As for the products.
    #[inline(always)]
    unsafe fn load_queries(ctx: &Ctx<'_>, q0: usize, nq: usize, h: usize, qb: &mut [u16]) {
        ctx.load_queries(q0, nq, h, qb)
    }

    /// [`Ctx::write_out`] (the same bits).
    ///
    /// # Safety
    /// As for the products and [`Ctx::write_out`].
    #[inline(always)]
    unsafe fn write_out(ctx: &Ctx<'_>, q0: usize, nq: usize, h: usize, ot: &[f32], l: &[f32]) {
        // SAFETY: the caller's contract.
        unsafe { ctx.write_out(q0, nq, h, ot, l) }
    }

    /// One chunk's K rows into `kb` and V transposed into `vt` (through `vrow`), as
    /// [`convert_rows`] and [`transpose_v`] define them; false for a block that is not f32/f16.
    ///
    /// # Safety
    /// As for the products.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    unsafe fn convert(blk: &KvBlock<'_>, first: usize, len: usize, d: usize, dp: usize, kb: &mut [u16], vt: &mut [u16], vrow: &mut [u16]) -> bool {
        if !convert_rows(blk, first, len, d, dp, kb, vrow) {
            return false;
        }
        transpose_v(vrow, vt, d, dp);
        true
    }
}

/// What the products after a softmax step will read, for the step to prefetch: a tile's
/// queries (`KT/2` lines: `LANES·dp` bf16 for dp = 64) and a tile's accumulator (`KT` lines).
/// Each item's tiles (up to 400 kB) live in L2, and a tile load that misses L1 waits for it.
// Only the AMX path reads them (a hint; the portable step ignores it).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
#[derive(Clone, Copy)]
pub(super) struct Ahead {
    pub(super) queries: *const u8,
    pub(super) acc: *const u8,
}

/// The plain-Rust products: f32 sums in key (element) order.
pub(super) struct Portable;

// SAFETY: plain Rust.
unsafe impl Products for Portable {
    #[inline(always)]
    unsafe fn scores(qb: *const u16, kb: *const u16, s: *mut f32, dp: usize) {
        // SAFETY: the trait's contract.
        let (qb, kb, s) = unsafe {
            (core::slice::from_raw_parts(qb, dp * LANES), core::slice::from_raw_parts(kb, KT * dp), core::slice::from_raw_parts_mut(s, KT * LANES))
        };
        for (j, sj) in s.chunks_exact_mut(LANES).enumerate() {
            let mut acc = [0.0f32; LANES];
            let krow = &kb[j * dp..(j + 1) * dp];
            for (e, &k) in krow.iter().enumerate() {
                let k = widen(k);
                let qe = &qb[(e / 2) * 2 * LANES..][..2 * LANES];
                for (i, a) in acc.iter_mut().enumerate() {
                    *a += widen(qe[2 * i + e % 2]) * k;
                }
            }
            sj.copy_from_slice(&acc);
        }
    }

    #[inline(always)]
    unsafe fn weighted_values(vt: *const u16, pb: *const u32, o: *mut f32, dp: usize) {
        // SAFETY: the trait's contract.
        let (vt, pb, o) = unsafe {
            (core::slice::from_raw_parts(vt, dp * KT), core::slice::from_raw_parts(pb, KT / 2 * LANES), core::slice::from_raw_parts_mut(o, dp * LANES))
        };
        for (e, oe) in o.chunks_exact_mut(LANES).enumerate() {
            let mut acc = [0.0f32; LANES];
            acc.copy_from_slice(oe);
            for (j, &v) in vt[e * KT..(e + 1) * KT].iter().enumerate() {
                let v = widen(v);
                let pj = &pb[(j / 2) * LANES..][..LANES];
                for (a, &w) in acc.iter_mut().zip(pj) {
                    *a += widen((w >> (16 * (j % 2))) as u16) * v;
                }
            }
            oe.copy_from_slice(&acc);
        }
    }

    unsafe fn chunk(ctx: &Ctx<'_>, b: &mut Bufs<'_>, pending: usize, next: Option<Next<'_, '_>>, tiles: usize) -> bool {
        // SAFETY: forwarded contract.
        unsafe { ctx.chunk::<Portable>(b, pending, next, tiles) }
    }
}

/// One task's scratch, carved (64-byte aligned pieces).
pub(super) struct Bufs<'s> {
    qb: &'s mut [u16],
    ot: &'s mut [f32],
    m: &'s mut [f32],
    l: &'s mut [f32],
    s: &'s mut [f32],
    pb: &'s mut [u32],
    kb: &'s mut [u16],
    vt: &'s mut [u16],
    vrow: &'s mut [u16],
}

fn as_u16(x: &mut [f32]) -> &mut [u16] {
    bytemuck::cast_slice_mut(x)
}

impl Ctx<'_> {
    /// Work items `range` (head-major: consecutive items share one head's keys and values).
    #[inline(always)]
    pub(super) fn items<P: Products>(&self, range: core::ops::Range<usize>, kv: &dyn KvBlocks, scratch: &mut [f32]) {
        let groups = self.n.div_ceil(self.group);
        for item in range {
            self.item::<P>(item % groups, item / groups, kv, scratch);
        }
    }

    /// Queries `[g*group, ...)` of head `h` against every key, products on `P`.
    #[inline(always)]
    pub(super) fn item<P: Products>(&self, g: usize, h: usize, kv: &dyn KvBlocks, scratch: &mut [f32]) {
        let (d, dp, group) = (self.d, self.dp, self.group);
        let q0 = g * group;
        let nq = group.min(self.n - q0);
        let tiles = nq.div_ceil(LANES);
        let off = scratch.as_ptr().align_offset(64).min(16);
        // Carved for this call's group (at most GROUP, which `per_task` counts).
        let (qb, rest) = scratch[off..].split_at_mut(group * dp / 2);
        let (ot, rest) = rest.split_at_mut(group * dp);
        let (m, rest) = rest.split_at_mut(group);
        let (l, rest) = rest.split_at_mut(group);
        let (s, rest) = rest.split_at_mut(2 * KT * LANES);
        let (pb, rest) = rest.split_at_mut(KT * LANES);
        let (kb, rest) = rest.split_at_mut(KT * dp / 2);
        let (vt, rest) = rest.split_at_mut(KT * dp / 2);
        let b = Bufs {
            qb: as_u16(qb),
            ot,
            m,
            l,
            s,
            pb: bytemuck::cast_slice_mut(pb),
            kb: as_u16(kb),
            vt: as_u16(vt),
            vrow: as_u16(&mut rest[..KT * dp / 2]),
        };
        // Scaled queries, rounded: tile t, element pair e/2, lane i, element parity. Padding
        // (lanes past nq, elements past d) is zero, so it scores 0 and is never written out.
        // SAFETY: `P` runs on this CPU (the caller's contract).
        unsafe { P::load_queries(self, q0, nq, h, b.qb) };
        b.ot.fill(0.0);
        b.m.fill(f32::NEG_INFINITY);
        b.l.fill(0.0);
        b.kb.fill(0);
        b.vt.fill(0);
        let mut b = b;
        // Each chunk is converted one step before its tiles run: the tiles of the chunk before
        // it ask its rows into L1 meanwhile (`Ctx::chunk`), which the conversion then finds
        // there instead of waiting for memory (the pages are 8 kB apart, or one qkv row apart
        // for the frame attention: strides no hardware prefetcher follows).
        let mut pending = 0;
        kv.for_each_block(&mut |blk| {
            if !block_ok(blk, self.heads, d) {
                self.failed.store(true, Ordering::Relaxed);
                return;
            }
            let mut t0 = 0;
            while t0 < blk.len {
                let len = KT.min(blk.len - t0);
                let first = h * blk.head_stride + t0 * blk.token_stride;
                let next = Next { blk, first, len };
                // SAFETY: `P` was chosen for this CPU (the caller's contract); b as carved.
                if !unsafe { P::chunk(self, &mut b, pending, Some(next), tiles) } {
                    self.failed.store(true, Ordering::Relaxed);
                    return;
                }
                pending = len;
                t0 += len;
            }
        });
        // SAFETY: as above (no conversion: it cannot fail).
        unsafe { P::chunk(self, &mut b, pending, None, tiles) };
        // SAFETY: the rows were checked against `out` (check_rows), and (query, head) pairs are
        // split among tasks without overlap.
        unsafe { P::write_out(self, q0, nq, h, b.ot, b.l) };
    }

    /// The item's queries `q0..q0 + nq` of head `h`, scaled and rounded into `qb` (`[tile][dp/2]
    /// [LANES][2]`): tile t, element pair e/2, lane i, element parity. Padding (lanes past
    /// nq, elements past d) is zero, so it scores 0 and is never written out.
    pub(super) fn load_queries(&self, q0: usize, nq: usize, h: usize, qb: &mut [u16]) {
        let dp = self.dp;
        qb[..nq.div_ceil(LANES) * LANES * dp].fill(0);
        for i in 0..nq {
            self.prefetch_query(q0, nq, h, i + 8);
            let src = self.query(q0 + i, h);
            let dst = &mut qb[(i / LANES) * LANES * dp..][..LANES * dp];
            for (e, x) in src.iter().enumerate() {
                dst[(e / 2) * 2 * LANES + 2 * (i % LANES) + e % 2] = bf16_bits(x * self.scale);
            }
        }
    }

    /// Query `i`, head `h`: `d` values.
    #[inline(always)]
    pub(super) fn query(&self, i: usize, h: usize) -> &[f32] {
        &self.q[i * self.q_stride + h * self.d..][..self.d]
    }

    // For the AMX path's loaders (x86-64 only).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    /// The query scale (log2 e / √d).
    #[inline(always)]
    pub(super) fn scale(&self) -> f32 {
        self.scale
    }

    /// Asks for query `q0 + i` of head `h` (if `i < nq`) in L1: the rows are a whole stride
    /// apart (12 kB in the fused qkv buffer), which no hardware prefetcher follows, so the
    /// loaders ask for the row eight ahead of the one they convert.
    #[inline(always)]
    pub(super) fn prefetch_query(&self, q0: usize, nq: usize, h: usize, i: usize) {
        if i < nq {
            let ahead = self.query(q0 + i, h);
            for o in (0..self.d).step_by(super::LINE) {
                super::prefetch(ahead[o..].as_ptr());
            }
        }
    }

    /// Writes queries `q0..q0 + nq` of head `h`: the accumulator `ot` divided by the sums `l`
    /// ([`write_group`]).
    ///
    /// # Safety
    /// As for [`write_group`]: the rows were checked against `out`, and this task alone
    /// writes them.
    pub(super) unsafe fn write_out(&self, q0: usize, nq: usize, h: usize, ot: &[f32], l: &[f32]) {
        // SAFETY: the caller's contract.
        unsafe { write_group(self.out, self.out_stride, q0, nq, h, self.d, self.dp, ot, l) }
    }

    /// The output and its row stride (for the AMX path's vector writer).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub(super) fn out(&self) -> (RawOut, usize) {
        (self.out, self.out_stride)
    }

    // For the AMX path's loaders (x86-64 only).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    /// (`head_dim`, `head_dim` padded to 32).
    pub(super) fn head_dims(&self) -> (usize, usize) {
        (self.d, self.dp)
    }
}

/// The chunk [`Ctx::chunk`] converts after running the pending one: `len` keys of `blk`
/// from element `first`.
#[derive(Clone, Copy)]
pub(super) struct Next<'r, 'a> {
    pub(super) blk: &'r KvBlock<'a>,
    pub(super) first: usize,
    pub(super) len: usize,
}

impl Next<'_, '_> {
    /// Its K and V rows as cache lines: (K start, V start, row stride, lines per row), all in
    /// bytes but the count; the starts rounded down to a line.
    fn lines(&self, d: usize) -> (*const u8, *const u8, usize, usize) {
        let (k, v, size): (*const u8, *const u8, usize) = match (self.blk.k, self.blk.v) {
            (KvData::F32(k), KvData::F32(v)) => (k.as_ptr().cast(), v.as_ptr().cast(), 4),
            (KvData::F16(k), KvData::F16(v)) => (k.as_ptr().cast(), v.as_ptr().cast(), 2),
            (KvData::I8 { q: k, .. }, KvData::I8 { q: v, .. }) => (k.as_ptr().cast(), v.as_ptr().cast(), 1),
            _ => (core::ptr::null(), core::ptr::null(), 0),
        };
        let (k, v) = (k.wrapping_add(self.first * size), v.wrapping_add(self.first * size));
        let off = (k as usize) % 64;
        let lines = (off + d * size).div_ceil(64);
        (k.wrapping_sub(off), v.wrapping_sub((v as usize) % 64), self.blk.token_stride * size, if size == 0 { 0 } else { lines })
    }
}

impl Ctx<'_> {
    /// The `pending` keys converted last call (none if 0), for the group's `tiles` tiles: per
    /// tile scores, softmax step, P·V, while asking `next`'s rows into L1 a few lines per tile;
    /// then `next` converted (K and V once per chunk). False if its block is not f32 or f16.
    ///
    /// # Safety
    /// `P`'s products run on this CPU; `b` carved by `Ctx::item`.
    #[inline(always)]
    pub(super) unsafe fn chunk<P: Products>(&self, b: &mut Bufs<'_>, pending: usize, next: Option<Next<'_, '_>>, tiles: usize) -> bool {
        if pending > 0 {
            // SAFETY: the caller's contract.
            unsafe {
                if P::PAIRED {
                    self.run_tile_pairs::<P>(b, pending, next, tiles)
                } else {
                    self.run_tiles::<P>(b, pending, next, tiles)
                }
            }
        }
        match next {
            // SAFETY: `P` runs on this CPU (the caller's contract).
            Some(n) => unsafe { P::convert(n.blk, n.first, n.len, self.d, self.dp, b.kb, b.vt, b.vrow) },
            None => true,
        }
    }

    /// [`Ctx::chunk`]'s tile loop over the converted chunk of `len` keys.
    ///
    /// # Safety
    /// As for [`Ctx::chunk`].
    #[inline(always)]
    unsafe fn run_tiles<P: Products>(&self, b: &mut Bufs<'_>, len: usize, next: Option<Next<'_, '_>>, tiles: usize) {
        let dp = self.dp;
        // A software pipeline over the tiles: while the vector units take tile t's
        // exponentials, the AMX unit computes tile t+1's scores and tile t-1's P·V, so each
        // product reads a buffer stored one whole step earlier (a tile load or a vector load
        // right after the store that feeds it waits for the store to reach L1).
        let (s0, s1) = b.s.split_at_mut(KT * LANES);
        let sb = [s0, s1];
        let (p0, p1) = b.pb.split_at_mut(KT * LANES / 2);
        let pbs = [p0, p1];
        // SAFETY (all products): the buffers have the sizes the contract names (`item`).
        unsafe { P::scores(b.qb.as_ptr(), b.kb.as_ptr(), sb[0].as_mut_ptr(), dp) };
        for t in 0..tiles {
            if t + 1 < tiles {
                // SAFETY: as above.
                unsafe { P::scores(b.qb[(t + 1) * LANES * dp..].as_ptr(), b.kb.as_ptr(), sb[(t + 1) % 2].as_mut_ptr(), dp) };
            }
            if t > 0 {
                // SAFETY: as above.
                unsafe { P::weighted_values(b.vt.as_ptr(), pbs[(t - 1) % 2].as_ptr(), b.ot[(t - 1) * LANES * dp..].as_mut_ptr(), dp) };
            }
            // The queries of tile t+2 (scored next step) and the accumulator of tile t+1
            // (rescaled and loaded next step); past the last tile, the first ones, which the
            // next chunk starts with. Only addresses: never read through.
            let ahead = Ahead {
                queries: b.qb.as_ptr().wrapping_add(((t + 2) % tiles) * LANES * dp).cast(),
                acc: b.ot.as_ptr().wrapping_add(((t + 1) % tiles) * LANES * dp).cast(),
            };
            self.prefetch_part(next, t, tiles);
            let ot = &mut b.ot[t * LANES * dp..(t + 1) * LANES * dp];
            // SAFETY: as above.
            unsafe { P::softmax(sb[t % 2], len, &mut b.m[t * LANES..][..LANES], &mut b.l[t * LANES..][..LANES], pbs[t % 2], ot, ahead) };
        }
        // SAFETY: as above.
        unsafe { P::weighted_values(b.vt.as_ptr(), pbs[(tiles - 1) % 2].as_ptr(), b.ot[(tiles - 1) * LANES * dp..].as_mut_ptr(), dp) };
    }

    /// [`Ctx::chunk`]'s loop for paired products, one pair of tiles per step (an odd last
    /// tile alone): the pair's two softmax steps, the next pair's scores, the pair's P·V. The
    /// scores and weights then each fit the one pair of buffers there is, and each product
    /// reads what was stored a whole product earlier (scores, softmax, P·V of one pair in
    /// turn measured 139–141 ms at 1041 queries × 10k keys × 16 heads on a Zen 5 core, this
    /// order 133). The same sums as [`Ctx::run_tiles`], so the same bits.
    ///
    /// # Safety
    /// As for [`Ctx::chunk`].
    #[inline(always)]
    unsafe fn run_tile_pairs<P: Products>(&self, b: &mut Bufs<'_>, len: usize, next: Option<Next<'_, '_>>, tiles: usize) {
        let dp = self.dp;
        let steps = tiles.div_ceil(2);
        // SAFETY (all products): the buffers have the sizes the contract names (`item`): qb
        // and ot hold `tiles` tiles, s and pb two.
        unsafe { Self::pair_scores::<P>(b, 0, tiles, dp) };
        for (step, t) in (0..tiles).step_by(2).enumerate() {
            let two = t + 1 < tiles;
            for u in t..t + if two { 2 } else { 1 } {
                // The next pair's tile in this one's place (past the last, the first ones,
                // which the next chunk starts with): only addresses, never read through.
                let ahead = Ahead {
                    queries: b.qb.as_ptr().wrapping_add(((u + 2) % tiles) * LANES * dp).cast(),
                    acc: b.ot.as_ptr().wrapping_add(((u + 2) % tiles) * LANES * dp).cast(),
                };
                let i = u - t;
                let s = &b.s[i * KT * LANES..(i + 1) * KT * LANES];
                let pb = &mut b.pb[i * KT / 2 * LANES..(i + 1) * KT / 2 * LANES];
                let ot = &mut b.ot[u * LANES * dp..(u + 1) * LANES * dp];
                // SAFETY: as above.
                unsafe { P::softmax(s, len, &mut b.m[u * LANES..][..LANES], &mut b.l[u * LANES..][..LANES], pb, ot, ahead) };
            }
            if t + 2 < tiles {
                // SAFETY: as above.
                unsafe { Self::pair_scores::<P>(b, t + 2, tiles, dp) };
            }
            self.prefetch_part(next, step, steps);
            let ot = b.ot[t * LANES * dp..].as_mut_ptr();
            // SAFETY: as above.
            unsafe {
                if two {
                    P::weighted_values_pair(b.vt.as_ptr(), b.pb.as_ptr(), ot, dp)
                } else {
                    P::weighted_values(b.vt.as_ptr(), b.pb.as_ptr(), ot, dp)
                }
            };
        }
    }

    /// Share `part` of `parts` of `next`'s K and V rows asked into L1, as cache lines (the
    /// tiles' steps of one chunk together ask for all of the next one). Only addresses: a
    /// prefetch never faults.
    #[inline(always)]
    fn prefetch_part(&self, next: Option<Next<'_, '_>>, part: usize, parts: usize) {
        let Some(n) = next else { return };
        let (kl, vl, stride, per_row) = n.lines(self.d);
        let k_lines = n.len * per_row;
        for i in part * 2 * k_lines / parts..(part + 1) * 2 * k_lines / parts {
            let (base, i) = if i < k_lines { (kl, i) } else { (vl, i - k_lines) };
            super::prefetch(base.wrapping_add((i / per_row) * stride + (i % per_row) * 64).cast());
        }
    }

    /// The scores of tiles `t` and `t + 1` (`t` alone if it is the last) into `b.s`.
    ///
    /// # Safety
    /// As for [`Ctx::chunk`]; `t < tiles`.
    #[inline(always)]
    unsafe fn pair_scores<P: Products>(b: &mut Bufs<'_>, t: usize, tiles: usize, dp: usize) {
        let qb = b.qb[t * LANES * dp..].as_ptr();
        // SAFETY: the caller's contract (qb holds `tiles` tiles, s two).
        unsafe {
            if t + 1 < tiles {
                P::scores_pair(qb, b.kb.as_ptr(), b.s.as_mut_ptr(), dp)
            } else {
                P::scores(qb, b.kb.as_ptr(), b.s.as_mut_ptr(), dp)
            }
        }
    }
}

/// The online-softmax step of one tile over the first `len` keys of its scores `s`: new
/// running max `m` and sum `l`, the accumulator `ot` rescaled (skipped when no lane's max
/// moved: the factor is then exactly 1), the weights rounded into `pb` (pairs of keys; keys
/// past `len` zero).
#[inline(always)]
pub(super) fn softmax(s: &[f32], len: usize, m: &mut [f32], l: &mut [f32], pb: &mut [u32], ot: &mut [f32]) {
    let mut mx = [f32::NEG_INFINITY; LANES];
    for sj in s[..len * LANES].chunks_exact(LANES) {
        for (x, &v) in mx.iter_mut().zip(sj) {
            *x = if v > *x { v } else { *x };
        }
    }
    let mut corr = [0.0f32; LANES];
    let mut m_new = [0.0f32; LANES];
    let mut moved = false;
    for i in 0..LANES {
        m_new[i] = if mx[i] > m[i] { mx[i] } else { m[i] };
        corr[i] = exp2_weight(m[i] - m_new[i]);
        moved |= corr[i] != 1.0;
    }
    // Two partial sums (even and odd keys) keep the additions off one dependency chain.
    let (mut even, mut odd) = ([0.0f32; LANES], [0.0f32; LANES]);
    let full = len / 2;
    let (done, rest) = pb.split_at_mut(full * LANES);
    for (pair, s2) in done.chunks_exact_mut(LANES).zip(s.chunks_exact(2 * LANES)) {
        let (s0, s1) = s2.split_at(LANES);
        for i in 0..LANES {
            let p0 = exp2_weight(s0[i] - m_new[i]);
            let p1 = exp2_weight(s1[i] - m_new[i]);
            even[i] += p0;
            odd[i] += p1;
            pair[i] = bf16_bits(p0) as u32 | (bf16_bits(p1) as u32) << 16;
        }
    }
    rest.fill(0);
    if len % 2 == 1 {
        let s0 = &s[(len - 1) * LANES..][..LANES];
        for i in 0..LANES {
            let p0 = exp2_weight(s0[i] - m_new[i]);
            even[i] += p0;
            rest[i] = bf16_bits(p0) as u32;
        }
    }
    for i in 0..LANES {
        l[i] = l[i] * corr[i] + (even[i] + odd[i]);
        m[i] = m_new[i];
    }
    if moved {
        for oe in ot.chunks_exact_mut(LANES) {
            for (o, c) in oe.iter_mut().zip(&corr) {
                *o *= c;
            }
        }
    }
}

/// Converts rows `j < len` of one head's chunk starting at element `first`: K into `kb[j][e]`,
/// V into `vrow[j][e]` (row-major, for [`transpose_v`]); rows past `len` are zeroed. False if
/// the block is not f32 or f16 (the caller's check makes that "changed during the call").
#[inline(always)]
pub(super) fn convert_rows(b: &KvBlock<'_>, first: usize, len: usize, d: usize, dp: usize, kb: &mut [u16], vrow: &mut [u16]) -> bool {
    let ts = b.token_stride;
    match (b.k, b.v) {
        (KvData::F32(k), KvData::F32(v)) => {
            for j in 0..len {
                let o = first + j * ts;
                for (dst, &x) in kb[j * dp..j * dp + d].iter_mut().zip(&k[o..o + d]) {
                    *dst = bf16_bits(x);
                }
                for (dst, &x) in vrow[j * dp..j * dp + d].iter_mut().zip(&v[o..o + d]) {
                    *dst = bf16_bits(x);
                }
            }
        }
        (KvData::F16(k), KvData::F16(v)) => {
            for j in 0..len {
                let o = first + j * ts;
                for (dst, x) in kb[j * dp..j * dp + d].iter_mut().zip(&k[o..o + d]) {
                    *dst = bf16_bits(f16_bits_to_f32(x.to_bits()));
                }
                for (dst, x) in vrow[j * dp..j * dp + d].iter_mut().zip(&v[o..o + d]) {
                    *dst = bf16_bits(f16_bits_to_f32(x.to_bits()));
                }
            }
        }
        // int8 rows widened as everywhere else (`q · scale` in f32, the row's scale at
        // `o / d`: `block_ok` checked the rows start on multiples of d), then rounded.
        (KvData::I8 { q: kq, scale: ks }, KvData::I8 { q: vq, scale: vs }) => {
            for j in 0..len {
                let o = first + j * ts;
                for (dst, &x) in kb[j * dp..j * dp + d].iter_mut().zip(&kq[o..o + d]) {
                    *dst = bf16_bits(x as f32 * ks[o / d]);
                }
                for (dst, &x) in vrow[j * dp..j * dp + d].iter_mut().zip(&vq[o..o + d]) {
                    *dst = bf16_bits(x as f32 * vs[o / d]);
                }
            }
        }
        _ => return false,
    }
    zero_past(len, dp, kb, vrow);
    true
}

/// Zeroes the K and V rows past a chunk of `len < KT` keys (they score 0 and weigh nothing).
#[inline(always)]
pub(super) fn zero_past(len: usize, dp: usize, kb: &mut [u16], vrow: &mut [u16]) {
    if len < KT {
        kb[len * dp..KT * dp].fill(0);
        vrow[len * dp..KT * dp].fill(0);
    }
}

/// `vt[e][j] = vrow[j][e]` for `e < d` and all `KT` keys (rows past the chunk are zero in
/// `vrow`): one move per key pair and element.
#[inline(always)]
pub(super) fn transpose_v(vrow: &[u16], vt: &mut [u16], d: usize, dp: usize) {
    for e in 0..d {
        let dst = &mut vt[e * KT..(e + 1) * KT];
        for jp in 0..KT / 2 {
            dst[2 * jp] = vrow[2 * jp * dp + e];
            dst[2 * jp + 1] = vrow[(2 * jp + 1) * dp + e];
        }
    }
}
