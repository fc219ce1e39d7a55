//! The bf16 attention on AVX512-BF16 without AMX (Zen 4, Zen 5; Sapphire Rapids runs AMX):
//! both products on `vdpbf16ps`, and the vector steps every x86 bf16 path shares (the AMX
//! products in `amx_bf16` use them too): queries scaled and rounded in zmm, f16 pages
//! converted by `vcvtneps2bf16` and int8 rows widened and rounded, V transposed in registers,
//! the online-softmax step on one zmm per key row.
//!
//! Products, a tile of 16 queries (the lanes) as [`super::bf16`] lays them out, two adjacent
//! tiles per call in the chunk loop (`scores_pair`, `weighted_values_pair`; one tile for an odd
//! last one):
//! - scores: per 32-element pair row of the queries (one zmm: 16 lanes × a pair), each key's
//!   pair broadcast as one dword and `vdpbf16ps`-ed into that key's accumulator of each tile
//!   (8 keys × 2 tiles at a time; 16 keys of one tile in `scores`);
//! - `o += P·V`: per key pair, the weights' pair row (one zmm) against each output element's
//!   value pair (`vt[e][2p..2p + 2]`, broadcast), 8 elements × 2 tiles at a time.
//!
//! Each instruction adds a pair of exact bf16 products into f32 (`vdpbf16ps` flushes
//! subnormal inputs and results, as the AMX unit does), so the sums differ from the portable
//! definition's only in order and rounding of f32 additions (within the bound of the tests).

use super::bf16::{convert_rows, zero_past, EXP2_W, transpose_v, Ahead, Bufs, Ctx, Next, Products, KT};
use super::x86::transpose16;
use super::{KvBlock, KvBlocks, KvData, EXP2_MIN, LANES};
use core::arch::x86_64::*;

/// Keys (scores) or output elements (P·V) accumulated at once: 16 zmm, the other operand's
/// row in one more; each broadcast feeds one instruction.
const BLOCK: usize = 16;
/// Keys (elements) per block when two tiles share each broadcast: 2 × 8 accumulators, the two
/// tiles' rows in two more. A broadcast per two instructions instead of one: in L1, 16 query
/// lanes × 16 keys ran at ~300–350 GFLOP/s a Zen 5 core, 2 tiles × 8 keys at ~400–430.
const PAIR_BLOCK: usize = 8;

struct Dpbf16;

#[inline(always)]
fn bh(x: __m512i) -> __m512bh {
    // SAFETY: a zmm of 16 dwords is a zmm of 32 bf16, bit for bit.
    unsafe { core::mem::transmute::<__m512i, __m512bh>(x) }
}

// SAFETY: only instantiated by `items`, whose caller checked AVX-512F/BW and AVX512-BF16.
unsafe impl Products for Dpbf16 {
    #[inline(always)]
    unsafe fn scores(qb: *const u16, kb: *const u16, s: *mut f32, dp: usize) {
        // SAFETY: the trait's contract: qb holds dp/2 pair rows of 16 dwords, kb KT rows of
        // dp bf16 (pairs read as dwords at even offsets), s KT rows of 16 f32.
        unsafe {
            for j0 in (0..KT).step_by(BLOCK) {
                let mut acc = [_mm512_setzero_ps(); BLOCK];
                for p in 0..dp / 2 {
                    let q = bh(_mm512_loadu_si512(qb.add(p * 2 * LANES).cast()));
                    for (jj, a) in acc.iter_mut().enumerate() {
                        let pair = (kb.add((j0 + jj) * dp + 2 * p) as *const i32).read_unaligned();
                        *a = _mm512_dpbf16_ps(*a, q, bh(_mm512_set1_epi32(pair)));
                    }
                }
                for (jj, a) in acc.iter().enumerate() {
                    _mm512_storeu_ps(s.add((j0 + jj) * LANES), *a);
                }
            }
        }
    }

    #[inline(always)]
    unsafe fn weighted_values(vt: *const u16, pb: *const u32, o: *mut f32, dp: usize) {
        // SAFETY: the trait's contract: vt holds dp rows of KT bf16 (pairs read as dwords at
        // even offsets), pb KT/2 rows of 16 pairs, o dp rows of 16 f32 (dp a multiple of 32,
        // so of BLOCK).
        unsafe {
            for e0 in (0..dp).step_by(BLOCK) {
                let mut acc = [_mm512_setzero_ps(); BLOCK];
                for (ee, a) in acc.iter_mut().enumerate() {
                    *a = _mm512_loadu_ps(o.add((e0 + ee) * LANES));
                }
                for p in 0..KT / 2 {
                    let w = bh(_mm512_loadu_si512(pb.add(p * LANES).cast()));
                    for (ee, a) in acc.iter_mut().enumerate() {
                        let pair = (vt.add((e0 + ee) * KT + 2 * p) as *const i32).read_unaligned();
                        *a = _mm512_dpbf16_ps(*a, w, bh(_mm512_set1_epi32(pair)));
                    }
                }
                for (ee, a) in acc.iter().enumerate() {
                    _mm512_storeu_ps(o.add((e0 + ee) * LANES), *a);
                }
            }
        }
    }

    const PAIRED: bool = true;

    #[inline(always)]
    unsafe fn scores_pair(qb: *const u16, kb: *const u16, s: *mut f32, dp: usize) {
        // SAFETY: the trait's contract: qb holds two tiles of dp/2 pair rows of 16 dwords, kb
        // KT rows of dp bf16, s two tiles of KT rows of 16 f32.
        unsafe {
            let qb1 = qb.add(LANES * dp);
            for j0 in (0..KT).step_by(PAIR_BLOCK) {
                let mut acc = [[_mm512_setzero_ps(); PAIR_BLOCK]; 2];
                for p in 0..dp / 2 {
                    let q = [qb, qb1].map(|t| bh(_mm512_loadu_si512(t.add(p * 2 * LANES).cast())));
                    let [a0, a1] = &mut acc;
                    for (jj, (x0, x1)) in a0.iter_mut().zip(a1.iter_mut()).enumerate() {
                        let pair = bh(_mm512_set1_epi32((kb.add((j0 + jj) * dp + 2 * p) as *const i32).read_unaligned()));
                        *x0 = _mm512_dpbf16_ps(*x0, q[0], pair);
                        *x1 = _mm512_dpbf16_ps(*x1, q[1], pair);
                    }
                }
                for (t, at) in acc.iter().enumerate() {
                    for (jj, a) in at.iter().enumerate() {
                        _mm512_storeu_ps(s.add(t * KT * LANES + (j0 + jj) * LANES), *a);
                    }
                }
            }
        }
    }

    #[inline(always)]
    unsafe fn weighted_values_pair(vt: *const u16, pb: *const u32, o: *mut f32, dp: usize) {
        // SAFETY: the trait's contract: vt holds dp rows of KT bf16, pb two tiles of KT/2 rows
        // of 16 pairs, o two tiles of dp rows of 16 f32 (dp a multiple of 32, so of
        // PAIR_BLOCK).
        unsafe {
            let pb1 = pb.add(KT / 2 * LANES);
            let o1 = o.add(dp * LANES);
            for e0 in (0..dp).step_by(PAIR_BLOCK) {
                let mut acc = [[_mm512_setzero_ps(); PAIR_BLOCK]; 2];
                for (t, at) in [o, o1].into_iter().zip(acc.iter_mut()) {
                    for (ee, a) in at.iter_mut().enumerate() {
                        *a = _mm512_loadu_ps(t.add((e0 + ee) * LANES));
                    }
                }
                for p in 0..KT / 2 {
                    let w = [pb, pb1].map(|t| bh(_mm512_loadu_si512(t.add(p * LANES).cast())));
                    let [a0, a1] = &mut acc;
                    for (ee, (x0, x1)) in a0.iter_mut().zip(a1.iter_mut()).enumerate() {
                        let pair = bh(_mm512_set1_epi32((vt.add((e0 + ee) * KT + 2 * p) as *const i32).read_unaligned()));
                        *x0 = _mm512_dpbf16_ps(*x0, w[0], pair);
                        *x1 = _mm512_dpbf16_ps(*x1, w[1], pair);
                    }
                }
                for (t, at) in [o, o1].into_iter().zip(acc.iter()) {
                    for (ee, a) in at.iter().enumerate() {
                        _mm512_storeu_ps(t.add((e0 + ee) * LANES), *a);
                    }
                }
            }
        }
    }

    #[inline(always)]
    unsafe fn softmax(s: &[f32], len: usize, m: &mut [f32], l: &mut [f32], pb: &mut [u32], ot: &mut [f32], ahead: Ahead) {
        // SAFETY: AVX-512F/BW/BF16 present (the kernel's contract).
        unsafe { softmax16(s, len, m, l, pb, ot, ahead) }
    }

    #[inline(always)]
    unsafe fn load_queries(ctx: &Ctx<'_>, q0: usize, nq: usize, h: usize, qb: &mut [u16]) {
        // SAFETY: as above.
        unsafe { load_queries(ctx, q0, nq, h, qb) }
    }

    #[inline(always)]
    unsafe fn write_out(ctx: &Ctx<'_>, q0: usize, nq: usize, h: usize, ot: &[f32], l: &[f32]) {
        // SAFETY: the caller's contract.
        unsafe { write_out(ctx, q0, nq, h, ot, l) }
    }

    #[inline(always)]
    unsafe fn convert(blk: &KvBlock<'_>, first: usize, len: usize, d: usize, dp: usize, kb: &mut [u16], vt: &mut [u16], vrow: &mut [u16]) -> bool {
        // SAFETY: as above.
        unsafe { convert(blk, first, len, d, dp, kb, vt, vrow) }
    }

    unsafe fn chunk(ctx: &Ctx<'_>, b: &mut Bufs<'_>, pending: usize, next: Option<Next<'_, '_>>, tiles: usize) -> bool {
        // SAFETY: forwarded contract.
        unsafe { chunk::<Dpbf16>(ctx, b, pending, next, tiles) }
    }
}

/// [`Ctx::chunk`] on `P`'s products, compiled with AVX-512 and AVX512-BF16 (the chunk loop runs
/// inside a closure over the blocks, which would not inherit the features): the entry of both
/// x86 bf16 paths.
///
/// # Safety
/// As for `Products::chunk` on `P`, whose products need no more than these features (AMX: the
/// tiles configured by its `items`).
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16,avx2,fma,f16c")]
pub(super) unsafe fn chunk<P: Products>(ctx: &Ctx<'_>, b: &mut Bufs<'_>, pending: usize, next: Option<Next<'_, '_>>, tiles: usize) -> bool {
    // SAFETY: the caller's contract.
    unsafe { ctx.chunk::<P>(b, pending, next, tiles) }
}

/// Runs work items `range` of one task on `vdpbf16ps`.
///
/// # Safety
/// The CPU has AVX-512F/BW/VL and AVX512-BF16.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16,avx2,fma,f16c")]
pub(super) unsafe fn items(ctx: &Ctx<'_>, range: core::ops::Range<usize>, kv: &dyn KvBlocks, scratch: &mut [f32]) {
    ctx.items::<Dpbf16>(range, kv, scratch);
}

/// [`Ctx::load_queries`] in zmm where the head is a multiple of 32 wide: per tile and 32
/// elements, 16 query rows scaled and rounded (the definition's integer rounding, so
/// subnormals and NaNs too give its bits), packed into element pairs and transposed.
///
/// # Safety
/// AVX-512F/BW and AVX512-BF16.
#[inline(always)]
pub(super) unsafe fn load_queries(ctx: &Ctx<'_>, q0: usize, nq: usize, h: usize, qb: &mut [u16]) {
    let (d, dp) = ctx.head_dims();
    if d != dp {
        return ctx.load_queries(q0, nq, h, qb);
    }
    assert!(qb.len() >= nq.div_ceil(LANES) * LANES * dp);
    // SAFETY: AVX-512F/BW (the kernel's contract); every load is 16 values inside a query
    // row (`Ctx::query`, d = dp values), every store one 64-byte pair row of tile t inside
    // qb (asserted above).
    unsafe {
        let scale = _mm512_set1_ps(ctx.scale());
        let idx = _mm512_loadu_si512(HIGH_WORDS.as_ptr().cast());
        for t in 0..nq.div_ceil(LANES) {
            let lanes = LANES.min(nq - t * LANES);
            let dst = qb.as_mut_ptr().add(t * LANES * dp);
            for blk in 0..dp / 32 {
                let mut r = [_mm512_setzero_si512(); 16];
                for (i, ri) in r.iter_mut().enumerate().take(lanes) {
                    let qi = t * LANES + i;
                    if blk == 0 {
                        ctx.prefetch_query(q0, nq, h, qi + 8);
                    }
                    let src = ctx.query(q0 + qi, h).as_ptr().add(blk * 32);
                    let lo = bf16_round(_mm512_mul_ps(_mm512_loadu_ps(src), scale));
                    let hi = bf16_round(_mm512_mul_ps(_mm512_loadu_ps(src.add(16)), scale));
                    *ri = _mm512_permutex2var_epi16(lo, idx, hi);
                }
                let c = transpose16(r);
                for (p, cp) in c.iter().enumerate() {
                    _mm512_storeu_si512(dst.add((blk * 16 + p) * 2 * LANES).cast(), *cp);
                }
            }
        }
    }
}

/// [`Ctx::write_out`] in zmm where the head is a multiple of 16 wide: per tile and 16
/// elements, the accumulator rows scaled by the lanes' `1 / l` (the same product), then
/// transposed into 16 query rows.
///
/// # Safety
/// As for [`Ctx::write_out`]; AVX-512F.
#[inline(always)]
pub(super) unsafe fn write_out(ctx: &Ctx<'_>, q0: usize, nq: usize, h: usize, ot: &[f32], l: &[f32]) {
    let (d, dp) = ctx.head_dims();
    if !d.is_multiple_of(16) {
        // SAFETY: the caller's contract.
        return unsafe { ctx.write_out(q0, nq, h, ot, l) };
    }
    let (out, out_stride) = ctx.out();
    // SAFETY: the caller's contract (AVX-512F; `ot` / `l` the group's tiles and sums, the
    // rows of queries q0.. q0+nq of head h this task's); the f32 kernel's writer is the
    // same products and transposes.
    unsafe { super::x86::write_group_avx512(out, out_stride, q0, nq, h, d, dp, ot, l) }
}

/// The definition's conversion, with f16 pages widened and rounded by `vcvtph2ps` /
/// `vcvtneps2bf16` (identical: widened f16 values are never f32 subnormals, the one input
/// the instruction rounds differently) and V transposed in registers, where the head is a
/// multiple of 16 wide; the portable code otherwise.
///
/// # Safety
/// AVX-512F and AVX512-BF16.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(super) unsafe fn convert(blk: &KvBlock<'_>, first: usize, len: usize, d: usize, dp: usize, kb: &mut [u16], vt: &mut [u16], vrow: &mut [u16]) -> bool {
    let ok = match (blk.k, blk.v) {
        (KvData::F16(k), KvData::F16(v)) if d.is_multiple_of(16) => {
            for j in 0..len {
                let o = first + j * blk.token_stride;
                let (kr, vr) = (&k[o..o + d], &v[o..o + d]);
                let (kd, vd) = (&mut kb[j * dp..j * dp + d], &mut vrow[j * dp..j * dp + d]);
                for e in (0..d).step_by(16) {
                    // SAFETY: 16 values at e < d of each row and destination (sliced above);
                    // AVX-512F/BF16 present (the kernel's contract).
                    unsafe {
                        let kx = _mm512_cvtph_ps(_mm256_loadu_si256(kr.as_ptr().add(e).cast()));
                        let vx = _mm512_cvtph_ps(_mm256_loadu_si256(vr.as_ptr().add(e).cast()));
                        _mm256_storeu_si256(kd.as_mut_ptr().add(e).cast(), core::mem::transmute::<__m256bh, __m256i>(_mm512_cvtneps_pbh(kx)));
                        _mm256_storeu_si256(vd.as_mut_ptr().add(e).cast(), core::mem::transmute::<__m256bh, __m256i>(_mm512_cvtneps_pbh(vx)));
                    }
                }
            }
            zero_past(len, dp, kb, vrow);
            true
        }
        // int8 rows: `q · scale` in f32 (`vcvtdq2ps` is exact on bytes, then one product, as
        // `q as f32 * scale`), rounded by the definition's integer rounding (`bf16_round`: a
        // product of a tiny scale may be subnormal, which `vcvtneps2bf16` would flush).
        (KvData::I8 { q: kq, scale: ks }, KvData::I8 { q: vq, scale: vs }) if d.is_multiple_of(16) => {
            for j in 0..len {
                let o = first + j * blk.token_stride;
                // Rows start on multiples of d (`block_ok`), so the row's scale is at o / d.
                for (src, sc, dst) in [(kq, ks, &mut kb[j * dp..j * dp + d]), (vq, vs, &mut vrow[j * dp..j * dp + d])] {
                    let (row, scale) = (&src[o..o + d], sc[o / d]);
                    for e in (0..d).step_by(16) {
                        // SAFETY: 16 values at e < d of the row and of its destination (sliced
                        // above); AVX-512F present (the kernel's contract).
                        unsafe {
                            let x = _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm_loadu_si128(row.as_ptr().add(e).cast())));
                            let b = _mm512_srli_epi32::<16>(bf16_round(_mm512_mul_ps(x, _mm512_set1_ps(scale))));
                            _mm256_storeu_si256(dst.as_mut_ptr().add(e).cast(), _mm512_cvtepi32_epi16(b));
                        }
                    }
                }
            }
            zero_past(len, dp, kb, vrow);
            true
        }
        _ => convert_rows(blk, first, len, d, dp, kb, vrow),
    };
    if !ok {
        return false;
    }
    if d.is_multiple_of(16) {
        // SAFETY: vrow holds KT rows of dp >= d values, vt dp rows of KT; AVX-512F present.
        unsafe { transpose_v16(vrow, vt, d, dp) };
    } else {
        transpose_v(vrow, vt, d, dp);
    }
    true
}

/// `vpermt2w` indices of the high word of every dword of two registers: 32 rounded bf16 in
/// element order, i.e. 16 element pairs.
static HIGH_WORDS: [u16; 32] = {
    let mut t = [0u16; 32];
    let mut w = 0;
    while w < 32 {
        t[w] = (2 * w + 1) as u16;
        w += 1;
    }
    t
};

/// [`super::bf16::bf16_bits`] on 16 lanes, the result in each dword's high word (the low word
/// is not cleared): nearest even by the same integer addition, NaNs quieted the same way.
///
/// # Safety
/// AVX-512F.
#[inline(always)]
unsafe fn bf16_round(x: __m512) -> __m512i {
    // SAFETY: the caller's contract.
    unsafe {
        let b = _mm512_castps_si512(x);
        let lsb = _mm512_and_si512(_mm512_srli_epi32::<16>(b), _mm512_set1_epi32(1));
        let rounded = _mm512_add_epi32(b, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7fff)));
        let abs = _mm512_and_si512(b, _mm512_set1_epi32(0x7fff_ffff));
        let nan = _mm512_cmpgt_epi32_mask(abs, _mm512_set1_epi32(0x7f80_0000));
        _mm512_mask_or_epi32(rounded, nan, b, _mm512_set1_epi32(0x0040_0000))
    }
}

/// [`super::bf16::exp2_weight`] on 16 lanes, the polynomial in FMAs (its error bound holds
/// with or without them).
///
/// # Safety
/// AVX-512F.
#[inline(always)]
unsafe fn exp2_w512(x: __m512) -> __m512 {
    // SAFETY: the caller's contract.
    unsafe {
        let x = _mm512_max_ps(x, _mm512_set1_ps(EXP2_MIN));
        // n = x rounded to nearest even, as the portable code's magic-number addition; p·2ⁿ
        // by `vscalefps` is the same exact scaling as its exponent-field multiply (p·2ⁿ is
        // normal for n ≥ -100), in one instruction instead of four.
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(x);
        let f = _mm512_sub_ps(x, n);
        let mut p = _mm512_set1_ps(EXP2_W[4]);
        for c in EXP2_W[..4].iter().rev() {
            p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(*c));
        }
        p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(1.0));
        _mm512_scalef_ps(p, n)
    }
}

/// Word `w` of a pair row takes word `w / 2` of the even keys' weights (`w` even) or of the odd
/// keys' (`16 + w / 2`): `vcvtne2ps2bf16` puts the two rows side by side, `vpermw` interleaves.
static PAIR_IDX: [u16; 32] = {
    let mut t = [0u16; 32];
    let mut w = 0;
    while w < 32 {
        t[w] = (w / 2 + (w % 2) * 16) as u16;
        w += 1;
    }
    t
};

/// [`super::bf16::softmax`] on one zmm per key row: the running state and sums stay in
/// registers (the portable loops over `[f32; 16]` spill them), the exponential is
/// [`exp2_w512`], and the weights are
/// rounded by `vcvtne2ps2bf16` (the same nearest-even rounding: the weights are normal, at
/// least 2⁻¹⁰⁰ by the exponential's clamp, so its flushing of subnormals never applies).
///
/// # Safety
/// Sizes as for the portable step (`s`: `len·LANES`, `len ≤ KT`, `m`, `l`: `LANES`, `pb`:
/// `KT/2·LANES`, `ot`: a multiple of `LANES`); AVX-512F/BW and AVX512-BF16.
#[inline(always)]
pub(super) unsafe fn softmax16(s: &[f32], len: usize, m: &mut [f32], l: &mut [f32], pb: &mut [u32], ot: &mut [f32], ahead: Ahead) {
    assert!(len <= KT && s.len() >= len * LANES && m.len() >= LANES && l.len() >= LANES && pb.len() >= KT / 2 * LANES);
    // SAFETY: every access is one row of LANES inside the slices asserted above (rows j < len
    // of s, pair rows < KT/2 of pb, whole rows of ot); the features are the caller's contract.
    unsafe {
        let row = |j: usize| _mm512_loadu_ps(s.as_ptr().add(j * LANES));
        // `v > mx ? v : mx`, as the definition's comparison (NaN scores are skipped), on four
        // chains: one would wait out `vmaxps`'s latency per key. The order cannot matter (a
        // maximum; a zero's sign cancels in `s − m`).
        // (Four named chains: an array indexed by `j % 4` was kept on the stack.)
        let ninf = _mm512_set1_ps(f32::NEG_INFINITY);
        let (mut m0, mut m1, mut m2, mut m3) = (ninf, ninf, ninf, ninf);
        let mut j = 0;
        while j + 4 <= len {
            m0 = _mm512_max_ps(row(j), m0);
            m1 = _mm512_max_ps(row(j + 1), m1);
            m2 = _mm512_max_ps(row(j + 2), m2);
            m3 = _mm512_max_ps(row(j + 3), m3);
            j += 4;
        }
        while j < len {
            m0 = _mm512_max_ps(row(j), m0);
            j += 1;
        }
        let mx = _mm512_max_ps(_mm512_max_ps(m0, m1), _mm512_max_ps(m2, m3));
        let m_old = _mm512_loadu_ps(m.as_ptr());
        let m_new = _mm512_max_ps(mx, m_old);
        let corr = exp2_w512(_mm512_sub_ps(m_old, m_new));
        let moved = _mm512_cmp_ps_mask::<_CMP_NEQ_UQ>(corr, _mm512_set1_ps(1.0)) != 0;
        let idx = _mm512_loadu_si512(PAIR_IDX.as_ptr().cast());
        let (mut even, mut odd) = (_mm512_setzero_ps(), _mm512_setzero_ps());
        let pp = pb.as_mut_ptr();
        for pr in 0..len / 2 {
            // One line of the next queries and two of the next accumulator per key pair: the
            // L2 reads spread over the step instead of stalling the tile loads.
            _mm_prefetch::<_MM_HINT_T0>(ahead.queries.wrapping_add(pr * 64).cast());
            _mm_prefetch::<_MM_HINT_T0>(ahead.acc.wrapping_add(pr * 128).cast());
            _mm_prefetch::<_MM_HINT_T0>(ahead.acc.wrapping_add(pr * 128 + 64).cast());
            let p0 = exp2_w512(_mm512_sub_ps(row(2 * pr), m_new));
            let p1 = exp2_w512(_mm512_sub_ps(row(2 * pr + 1), m_new));
            even = _mm512_add_ps(even, p0);
            odd = _mm512_add_ps(odd, p1);
            let w: __m512i = core::mem::transmute(_mm512_cvtne2ps_pbh(p1, p0));
            _mm512_storeu_si512(pp.add(pr * LANES).cast(), _mm512_permutexvar_epi16(idx, w));
        }
        pb[len / 2 * LANES..KT / 2 * LANES].fill(0);
        if len % 2 == 1 {
            let p0 = exp2_w512(_mm512_sub_ps(row(len - 1), m_new));
            even = _mm512_add_ps(even, p0);
            let w: __m256i = core::mem::transmute(_mm512_cvtneps_pbh(p0));
            _mm512_storeu_si512(pp.add(len / 2 * LANES).cast(), _mm512_cvtepu16_epi32(w));
        }
        let l_new = _mm512_add_ps(_mm512_mul_ps(_mm512_loadu_ps(l.as_ptr()), corr), _mm512_add_ps(even, odd));
        _mm512_storeu_ps(l.as_mut_ptr(), l_new);
        _mm512_storeu_ps(m.as_mut_ptr(), m_new);
        if moved {
            for oe in ot.chunks_exact_mut(LANES) {
                _mm512_storeu_ps(oe.as_mut_ptr(), _mm512_mul_ps(_mm512_loadu_ps(oe.as_ptr()), corr));
            }
        }
    }
}

/// [`transpose_v`] for `d` a multiple of 16: per 16 elements and 16 key pairs, the pairs are
/// packed into 32-bit lanes (`vrow[2p][e] | vrow[2p+1][e] << 16`) and the 16 × 16 block of
/// lanes transposed (unpack 32, unpack 64, two 128-bit shuffles: 64 shuffles).
///
/// # Safety
/// `vrow`: `KT·dp`, `vt`: at least `d·KT` values, `d % 16 == 0`; AVX-512F.
#[inline(always)]
unsafe fn transpose_v16(vrow: &[u16], vt: &mut [u16], d: usize, dp: usize) {
    debug_assert!(vrow.len() >= KT * dp && vt.len() >= d * KT && d <= dp);
    // SAFETY: every load is 16 u16 at a row start + e < d of vrow, every store 16 u32 inside
    // row e < d of vt (asserted sizes); AVX-512F (the caller's contract).
    unsafe {
        for eb in (0..d).step_by(16) {
            for jb in 0..KT / 32 {
                let mut r = [_mm512_setzero_si512(); 16];
                for (p, rp) in r.iter_mut().enumerate() {
                    let j = 2 * (jb * 16 + p);
                    let a = _mm512_cvtepu16_epi32(_mm256_loadu_si256(vrow.as_ptr().add(j * dp + eb).cast()));
                    let b = _mm512_cvtepu16_epi32(_mm256_loadu_si256(vrow.as_ptr().add((j + 1) * dp + eb).cast()));
                    *rp = _mm512_or_si512(a, _mm512_slli_epi32::<16>(b));
                }
                // Row e of the transpose: element e of the 16 key pairs.
                for (e, o) in transpose16(r).iter().enumerate() {
                    _mm512_storeu_si512(vt.as_mut_ptr().add((eb + e) * KT + jb * 32).cast(), *o);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::attention::ROUND_MAGIC;

    /// `exp2_w512`'s `vroundscaleps`/`vscalefps` reduction gives the same bits as the portable
    /// code's magic-number rounding and exponent-field multiply (with the same FMA polynomial),
    /// over [-110, 0] at a step of 2⁻¹² (the clamp at -100 included).
    #[test]
    fn scalef_reduction_is_the_exponent_field_multiply() {
        if !crate::kernels::cpu::Cpu::detect(false).avx512f {
            return;
        }
        // SAFETY: AVX-512F checked above.
        unsafe { check() }
    }

    /// `bf16_round` (the vector query rounding) gives `bf16_bits`' bits in each high word:
    /// ties both ways, subnormals, infinities and NaNs included.
    #[test]
    fn vector_rounding_is_the_definition() {
        if !crate::kernels::cpu::Cpu::detect(false).avx512f {
            return;
        }
        let special = [0u32, 0x8000_0000, 0x3f80_8000, 0x3f81_8000, 0x0000_0001, 0x807f_ffff, 0x7f80_0000, 0xff80_0000, 0x7f80_0001, 0xffc0_0000, 0x7f7f_ffff, 0x0080_8000, 0x0000_8000, 0x0001_8000, 0x7fff_ffff, 0x7f7f_8000];
        let mut st = 0x2545_f491_4f6c_dd1du64;
        for n in 0..6250 {
            let c: [u32; 16] = if n == 0 {
                special
            } else {
                core::array::from_fn(|_| {
                    st ^= st << 13;
                    st ^= st >> 7;
                    st ^= st << 17;
                    st as u32
                })
            };
            let mut got = [0u32; 16];
            // SAFETY: AVX-512F checked above; one 16-lane load and store.
            unsafe { round16(&c, &mut got) };
            for (x, g) in c.iter().zip(&got) {
                assert_eq!((g >> 16) as u16, super::super::bf16::bf16_bits(f32::from_bits(*x)), "{x:#x}");
            }
        }
    }

    /// The paired products give the bits of two single-tile calls (the same instructions on
    /// each accumulator in the same order), on random bf16 operands and a head of 64 and 96.
    #[test]
    fn paired_products_are_two_single_calls() {
        let cpu = crate::kernels::cpu::Cpu::detect(false);
        if !(cpu.avx512f && cpu.avx512_bf16) {
            return;
        }
        const DMAX: usize = 96;
        let mut st = 0x9e37_79b9_7f4a_7c15u64;
        let mut bf = || {
            st ^= st << 13;
            st ^= st >> 7;
            st ^= st << 17;
            // Finite bf16 in about [-4, 4]: a random mantissa and sign, exponents 120..129.
            (((st >> 8) as u16) & 0x807f) | ((120 + (st % 10) as u16) << 7)
        };
        for dp in [64, 96] {
            let qb: [u16; 2 * LANES * DMAX] = core::array::from_fn(|_| bf());
            let kb: [u16; KT * DMAX] = core::array::from_fn(|_| bf());
            let vt: [u16; DMAX * KT] = core::array::from_fn(|_| bf());
            let pb: [u32; KT * LANES] = core::array::from_fn(|_| bf() as u32 | (bf() as u32) << 16);
            let o0: [f32; 2 * DMAX * LANES] = core::array::from_fn(|i| i as f32 / 7.0);
            let (mut s1, mut s2) = ([0f32; 2 * KT * LANES], [0f32; 2 * KT * LANES]);
            let (mut o1, mut o2) = (o0, o0);
            // SAFETY: AVX-512F/BW/BF16 checked above; every buffer has two tiles' sizes.
            unsafe { pair_and_singles(&qb, &kb, &vt, &pb, &mut s1, &mut s2, &mut o1, &mut o2, dp) };
            assert!(s1.iter().zip(&s2).all(|(a, b)| a.to_bits() == b.to_bits()), "scores, dp {dp}");
            assert!(o1.iter().zip(&o2).all(|(a, b)| a.to_bits() == b.to_bits()), "P·V, dp {dp}");
            assert!(s1.iter().any(|x| *x != 0.0) && o1 != o0, "the products ran");
        }
    }

    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
    unsafe fn pair_and_singles(qb: &[u16], kb: &[u16], vt: &[u16], pb: &[u32], s1: &mut [f32], s2: &mut [f32], o1: &mut [f32], o2: &mut [f32], dp: usize) {
        // SAFETY: the caller's contract (two tiles in each buffer; the features).
        unsafe {
            Dpbf16::scores_pair(qb.as_ptr(), kb.as_ptr(), s1.as_mut_ptr(), dp);
            Dpbf16::scores(qb.as_ptr(), kb.as_ptr(), s2.as_mut_ptr(), dp);
            Dpbf16::scores(qb[LANES * dp..].as_ptr(), kb.as_ptr(), s2[KT * LANES..].as_mut_ptr(), dp);
            Dpbf16::weighted_values_pair(vt.as_ptr(), pb.as_ptr(), o1.as_mut_ptr(), dp);
            Dpbf16::weighted_values(vt.as_ptr(), pb.as_ptr(), o2.as_mut_ptr(), dp);
            Dpbf16::weighted_values(vt.as_ptr(), pb[KT / 2 * LANES..].as_ptr(), o2[dp * LANES..].as_mut_ptr(), dp);
        }
    }

    #[target_feature(enable = "avx512f")]
    unsafe fn round16(x: &[u32; 16], out: &mut [u32; 16]) {
        // SAFETY: AVX-512F (the caller checked); 16 values each.
        unsafe { _mm512_storeu_si512(out.as_mut_ptr().cast(), bf16_round(_mm512_loadu_ps(x.as_ptr().cast()))) }
    }

    #[target_feature(enable = "avx512f")]
    unsafe fn check() {
        // SAFETY: AVX-512F (the caller checked); loads and stores of 16-lane arrays.
        unsafe {
            let (mut got, mut want) = ([0f32; 16], [0f32; 16]);
            for i in 0..110 * 4096 / 16 {
                let xs: [f32; 16] = core::array::from_fn(|l| -((i * 16 + l) as f32) / 4096.0);
                let x = _mm512_loadu_ps(xs.as_ptr());
                _mm512_storeu_ps(got.as_mut_ptr(), exp2_w512(x));
                let x = _mm512_max_ps(x, _mm512_set1_ps(EXP2_MIN));
                let t = _mm512_add_ps(x, _mm512_set1_ps(ROUND_MAGIC));
                let f = _mm512_sub_ps(x, _mm512_sub_ps(t, _mm512_set1_ps(ROUND_MAGIC)));
                let mut p = _mm512_set1_ps(EXP2_W[4]);
                for c in EXP2_W[..4].iter().rev() {
                    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(*c));
                }
                p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(1.0));
                let e = _mm512_slli_epi32::<23>(_mm512_add_epi32(_mm512_castps_si512(t), _mm512_set1_epi32(127 - ROUND_MAGIC.to_bits() as i32)));
                _mm512_storeu_ps(want.as_mut_ptr(), _mm512_mul_ps(p, _mm512_castsi512_ps(e)));
                for l in 0..16 {
                    assert_eq!(got[l].to_bits(), want[l].to_bits(), "x = {}", xs[l]);
                }
            }
        }
    }
}
