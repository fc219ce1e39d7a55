//! x86_64 kernels: AVX2+FMA (6 x 16 tile, 12 ymm accumulators) and AVX-512F (12 x 32 tile,
//! 24 zmm accumulators, A broadcast straight from memory), with run-time CPU detection that
//! needs no std (`cpuid` + `xgetbv`, cached in an atomic).

use super::{Kernels, Store, ASTRIDE};
use crate::weights::{Matrix, WeightData};
use core::arch::x86_64::*;
use core::sync::atomic::{AtomicU8, Ordering};

const DETECTED: u8 = 1;
const AVX2: u8 = 2;
const AVX512: u8 = 4;

/// Feature bits, 0 until first detection. Racing first calls compute the same value.
static FEATURES: AtomicU8 = AtomicU8::new(0);

fn features() -> u8 {
    let f = FEATURES.load(Ordering::Relaxed);
    if f != 0 {
        return f;
    }
    let f = detect() | DETECTED;
    FEATURES.store(f, Ordering::Relaxed);
    f
}

/// AVX2, FMA and F16C, with the OS saving ymm state.
pub(super) fn has_avx2() -> bool {
    features() & AVX2 != 0
}

/// AVX-512F (plus AVX2 for its f16 packing), with the OS saving zmm and mask state.
pub(super) fn has_avx512() -> bool {
    features() & AVX512 != 0
}

fn detect() -> u8 {
    // SAFETY (all cpuid calls): `cpuid` exists on every x86_64 CPU; leaf 7 is only read when
    // leaf 0 reports it.
    #[allow(unused_unsafe)]
    let (max_leaf, l1) = unsafe { (__cpuid(0).eax, __cpuid(1)) };
    let bit = |r: u32, b: u32| r >> b & 1 != 0;
    // Without OSXSAVE, xgetbv faults and the OS does not save vector state: scalar only.
    if !bit(l1.ecx, 27) || max_leaf < 7 {
        return 0;
    }
    #[allow(unused_unsafe)]
    let l7 = unsafe { __cpuid_count(7, 0) };
    // SAFETY: OSXSAVE is set, so xgetbv is enabled.
    let xcr0 = unsafe { xgetbv0() };
    let ymm_saved = xcr0 & 0b110 == 0b110;
    let zmm_saved = xcr0 & 0xe6 == 0xe6;
    let avx2 = ymm_saved && bit(l1.ecx, 28) && bit(l1.ecx, 12) && bit(l1.ecx, 29) && bit(l7.ebx, 5);
    let avx512 = avx2 && zmm_saved && bit(l7.ebx, 16);
    (if avx2 { AVX2 } else { 0 }) | (if avx512 { AVX512 } else { 0 })
}

/// # Safety
/// CPUID.1:ECX.OSXSAVE must be set.
#[target_feature(enable = "xsave")]
unsafe fn xgetbv0() -> u64 {
    // SAFETY: the caller checked OSXSAVE.
    unsafe { _xgetbv(0) }
}

// ---------------------------------------------------------------------------------------
// AVX-512F
// ---------------------------------------------------------------------------------------

pub(super) struct Avx512;

/// Tile rows and 16-lane vectors per tile row: MR x NV accumulators plus NV weight vectors
/// and one broadcast must fit the 32 zmm registers.
pub(super) const MR512: usize = 12;
const NV512: usize = 2;
pub(super) const NR512: usize = 16 * NV512;

impl Kernels for Avx512 {
    const MR: usize = MR512;
    const NR: usize = NR512;
    unsafe fn tile(
        m: usize,
        kc: usize,
        a: *const f32,
        w: *const f32,
        c: *mut f32,
        ldc: usize,
        st: Store,
    ) {
        // SAFETY: forwarded contract; no lines to prefetch.
        unsafe { Self::tile_prefetch(m, kc, a, w, c, ldc, st, core::ptr::null(), 0) }
    }
    unsafe fn tile_prefetch(
        m: usize,
        kc: usize,
        a: *const f32,
        w: *const f32,
        c: *mut f32,
        ldc: usize,
        st: Store,
        pf: *const f32,
        lines: usize,
    ) {
        macro_rules! go {
            ($($m:literal)*) => {
                match m {
                    // SAFETY: forwarded `Kernels::tile` contract (features checked by the caller).
                    $($m => unsafe { k512::<$m>(kc, a, w, c, ldc, st, pf, lines) },)*
                    _ => {}
                }
            };
        }
        go!(1 2 3 4 5 6 7 8 9 10 11 12 13 14)
    }
    unsafe fn pack_w(w: &Matrix<'_>, n0: usize, nr: usize, k0: usize, kc: usize, dst: &mut [f32]) {
        // SAFETY: forwarded contract.
        unsafe { pack512(w, n0, nr, k0, kc, dst) }
    }
    fn prefetch_l2(p: *const f32) {
        // SAFETY: prefetches never fault, whatever the address.
        unsafe { _mm_prefetch::<_MM_HINT_T1>(p as *const i8) }
    }
}

/// K iterations per prefetched line of [`Kernels::tile_prefetch`]'s range: one line per 8
/// iterations (192 FMAs) keeps a few fill buffers busy with it, not all of them.
const PF_EVERY: usize = 8;

/// # Safety
/// [`Kernels::tile`] with `m = M`, AVX-512F available; `pf` may point anywhere.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn k512<const M: usize>(
    kc: usize,
    a: *const f32,
    w: *const f32,
    c: *mut f32,
    ldc: usize,
    st: Store,
    pf: *const f32,
    lines: usize,
) {
    let mut acc = [[_mm512_setzero_ps(); NV512]; M];
    let (mut a, mut w) = (a, w);
    // Lines that the K loop has no turn for go out in one burst.
    for l in kc.div_ceil(PF_EVERY).min(lines)..lines {
        // Safe inside this avx512f function: a prefetch never faults.
        _mm_prefetch::<_MM_HINT_T1>(pf.wrapping_add(16 * l) as *const i8);
    }
    for k in 0..kc {
        if k % PF_EVERY == 0 && k / PF_EVERY < lines {
            _mm_prefetch::<_MM_HINT_T1>(pf.wrapping_add(16 * (k / PF_EVERY)) as *const i8);
        }
        // The output tile is only touched after the loop. The driver prefetched it to L2; pull
        // it into L1 now, late enough that the streaming weights do not evict it again.
        if k + 32 == kc {
            for i in 0..M {
                // SAFETY: prefetches never fault; the addresses are inside the tile anyway.
                unsafe {
                    _mm_prefetch::<_MM_HINT_T0>(c.add(i * ldc) as *const i8);
                    _mm_prefetch::<_MM_HINT_T0>(c.add(i * ldc + NR512 - 1) as *const i8);
                }
            }
        }
        // SAFETY: `w` holds kc rows of NR, `a` M rows of kc at stride ASTRIDE; both pointers
        // advance one k per iteration.
        unsafe {
            let mut wv = [_mm512_setzero_ps(); NV512];
            for (v, wv) in wv.iter_mut().enumerate() {
                *wv = _mm512_loadu_ps(w.add(16 * v));
            }
            for (i, acc) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_ps(*a.add(i * ASTRIDE));
                for v in 0..NV512 {
                    acc[v] = _mm512_fmadd_ps(av, wv[v], acc[v]);
                }
            }
            a = a.add(1);
            w = w.add(NR512);
        }
    }
    for (i, acc) in acc.iter().enumerate() {
        for (v, x) in acc.iter().enumerate() {
            // SAFETY: row i of the output tile holds NR writable values; a Bias store points at NR.
            unsafe {
                let p = c.add(i * ldc + 16 * v);
                let r = match st {
                    Store::Set => *x,
                    Store::Add => _mm512_add_ps(*x, _mm512_loadu_ps(p)),
                    Store::Bias(b) => _mm512_add_ps(*x, _mm512_loadu_ps(b.add(16 * v))),
                };
                _mm512_storeu_ps(p, r);
            }
        }
    }
}

/// Weight panel packing with vector dequantisation (16 lanes at a time).
///
/// # Safety
/// [`Kernels::pack_w`] contract, AVX-512F available.
#[target_feature(enable = "avx512f")]
unsafe fn pack512(w: &Matrix<'_>, n0: usize, nr: usize, k0: usize, kc: usize, dst: &mut [f32]) {
    const NR: usize = NR512;
    let dst = &mut dst[..kc * NR];
    if w.k_major && nr == NR {
        // Stored [K, N]: the panel's NR outputs of one k are contiguous.
        let n = w.rows;
        for (kk, d) in dst.chunks_exact_mut(NR).enumerate() {
            let s = (k0 + kk) * n + n0;
            for v in (0..NR).step_by(16) {
                // SAFETY: s + NR <= K * N (checked by matmul); d has NR elements.
                unsafe {
                    let x = match w.data {
                        WeightData::F32(x) => _mm512_loadu_ps(x[s + v..s + v + 16].as_ptr()),
                        WeightData::F16(x) => _mm512_cvtph_ps(_mm256_loadu_si256(
                            x[s + v..s + v + 16].as_ptr() as *const __m256i,
                        )),
                        WeightData::I8 { q, scale } => {
                            let x = _mm512_cvtepi8_epi32(_mm_loadu_si128(
                                q[s + v..s + v + 16].as_ptr() as *const __m128i,
                            ));
                            _mm512_mul_ps(
                                _mm512_cvtepi32_ps(x),
                                _mm512_loadu_ps(scale[n0 + v..n0 + v + 16].as_ptr()),
                            )
                        }
                    };
                    _mm512_storeu_ps(d[v..v + 16].as_mut_ptr(), x);
                }
            }
        }
        return;
    }
    if w.k_major {
        super::pack_w_generic::<NR>(w, n0, nr, k0, kc, dst);
        return;
    }
    // Stored [N, K]: a transpose. Reading the panel's 32 rows at one k at once would put all
    // 32 lines in one L1 set (rows are 4 KiB apart) and cost ~8 cycles per element, so rows
    // are read along k, 16 at a time, widened to f32, and transposed in registers 16 x 16.
    for jb in (0..NR).step_by(16) {
        let rows = nr.saturating_sub(jb).min(16);
        if rows == 0 {
            for d in dst.chunks_exact_mut(NR) {
                d[jb..jb + 16].fill(0.0);
            }
            continue;
        }
        let mut kk = 0;
        while kk < kc {
            let len = 16.min(kc - kk);
            let mut r = [_mm512_setzero_ps(); 16];
            for (j, rj) in r[..rows].iter_mut().enumerate() {
                // SAFETY: row n0+jb+j < N, and k0+kk+len <= K, checked by matmul.
                *rj = unsafe { load_row16(w, n0 + jb + j, k0 + kk, len) };
            }
            transpose16(&mut r);
            for (q, rq) in r[..len].iter().enumerate() {
                let o = (kk + q) * NR + jb;
                // SAFETY: o + 16 <= kc * NR = dst.len().
                unsafe { _mm512_storeu_ps(dst[o..o + 16].as_mut_ptr(), *rq) };
            }
            kk += len;
        }
    }
}

/// Inputs `k .. k + len` (`len <= 16`, zero beyond) of weight row `n`, as f32.
///
/// # Safety
/// `n < w.rows`, `k + len <= w.cols`, row-major storage; AVX-512F available.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn load_row16(w: &Matrix<'_>, n: usize, k: usize, len: usize) -> __m512 {
    let s = n * w.cols + k;
    // SAFETY (all arms): full 16-lane loads read s .. s + 16 <= N * K; partial ones go
    // through a masked load or a zeroed stack copy of `len` values.
    unsafe {
        match w.data {
            WeightData::F32(v) => {
                let p = v[s..s + len].as_ptr();
                if len == 16 {
                    _mm512_loadu_ps(p)
                } else {
                    _mm512_maskz_loadu_ps(((1u32 << len) - 1) as u16, p)
                }
            }
            WeightData::F16(v) => {
                let mut raw = [half::f16::ZERO; 16];
                let p = if len == 16 {
                    v[s..s + 16].as_ptr()
                } else {
                    raw[..len].copy_from_slice(&v[s..s + len]);
                    raw.as_ptr()
                };
                _mm512_cvtph_ps(_mm256_loadu_si256(p as *const __m256i))
            }
            WeightData::I8 { q, scale } => {
                let mut raw = [0i8; 16];
                let p = if len == 16 {
                    q[s..s + 16].as_ptr()
                } else {
                    raw[..len].copy_from_slice(&q[s..s + len]);
                    raw.as_ptr()
                };
                let x =
                    _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm_loadu_si128(p as *const __m128i)));
                _mm512_mul_ps(x, _mm512_set1_ps(scale[n]))
            }
        }
    }
}

/// In-place 16 x 16 transpose: afterwards `r[q]` lane `j` is the old `r[j]` lane `q`.
#[inline]
#[target_feature(enable = "avx512f")]
fn transpose16(r: &mut [__m512; 16]) {
    let mut t = [_mm512_setzero_ps(); 16];
    // Interleave row pairs, then quads, within each 128-bit lane...
    for i in 0..8 {
        t[2 * i] = _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1]);
    }
    for g in 0..4 {
        let b = 4 * g;
        r[b] = _mm512_shuffle_ps::<0x44>(t[b], t[b + 2]);
        r[b + 1] = _mm512_shuffle_ps::<0xEE>(t[b], t[b + 2]);
        r[b + 2] = _mm512_shuffle_ps::<0x44>(t[b + 1], t[b + 3]);
        r[b + 3] = _mm512_shuffle_ps::<0xEE>(t[b + 1], t[b + 3]);
    }
    // ...then move 128-bit lanes between row groups of 4 and 8.
    for h in [0, 8] {
        for i in 0..4 {
            t[h + i] = _mm512_shuffle_f32x4::<0x88>(r[h + i], r[h + 4 + i]);
            t[h + 4 + i] = _mm512_shuffle_f32x4::<0xDD>(r[h + i], r[h + 4 + i]);
        }
    }
    for i in 0..8 {
        r[i] = _mm512_shuffle_f32x4::<0x88>(t[i], t[8 + i]);
        r[8 + i] = _mm512_shuffle_f32x4::<0xDD>(t[i], t[8 + i]);
    }
}

// ---------------------------------------------------------------------------------------
// AVX2 + FMA
// ---------------------------------------------------------------------------------------

pub(super) struct Avx2;

impl Kernels for Avx2 {
    const MR: usize = 6;
    const NR: usize = 16;
    unsafe fn tile(
        m: usize,
        kc: usize,
        a: *const f32,
        w: *const f32,
        c: *mut f32,
        ldc: usize,
        st: Store,
    ) {
        macro_rules! go {
            ($($m:literal)*) => {
                match m {
                    // SAFETY: forwarded `Kernels::tile` contract (features checked by the caller).
                    $($m => unsafe { k256::<$m>(kc, a, w, c, ldc, st) },)*
                    _ => {}
                }
            };
        }
        go!(1 2 3 4 5 6)
    }
    unsafe fn pack_w(w: &Matrix<'_>, n0: usize, nr: usize, k0: usize, kc: usize, dst: &mut [f32]) {
        // SAFETY: forwarded contract.
        unsafe { pack256(w, n0, nr, k0, kc, dst) }
    }
    fn prefetch_l2(p: *const f32) {
        // SAFETY: prefetches never fault, whatever the address.
        unsafe { _mm_prefetch::<_MM_HINT_T1>(p as *const i8) }
    }
}

/// # Safety
/// [`Kernels::tile`] with `m = M`, AVX2 and FMA available.
#[target_feature(enable = "avx2,fma")]
unsafe fn k256<const M: usize>(
    kc: usize,
    a: *const f32,
    w: *const f32,
    c: *mut f32,
    ldc: usize,
    st: Store,
) {
    let mut lo = [_mm256_setzero_ps(); M];
    let mut hi = [_mm256_setzero_ps(); M];
    let (mut a, mut w) = (a, w);
    for _ in 0..kc {
        // SAFETY: as in `k512`, with 16-wide weight rows.
        unsafe {
            let w0 = _mm256_loadu_ps(w);
            let w1 = _mm256_loadu_ps(w.add(8));
            for i in 0..M {
                let av = _mm256_broadcast_ss(&*a.add(i * ASTRIDE));
                lo[i] = _mm256_fmadd_ps(av, w0, lo[i]);
                hi[i] = _mm256_fmadd_ps(av, w1, hi[i]);
            }
            a = a.add(1);
            w = w.add(16);
        }
    }
    for i in 0..M {
        // SAFETY: row i of the output tile holds 16 writable values; a Bias store points at 16.
        unsafe {
            let p = c.add(i * ldc);
            let (l, h) = match st {
                Store::Set => (lo[i], hi[i]),
                Store::Add => (
                    _mm256_add_ps(lo[i], _mm256_loadu_ps(p)),
                    _mm256_add_ps(hi[i], _mm256_loadu_ps(p.add(8))),
                ),
                Store::Bias(b) => (
                    _mm256_add_ps(lo[i], _mm256_loadu_ps(b)),
                    _mm256_add_ps(hi[i], _mm256_loadu_ps(b.add(8))),
                ),
            };
            _mm256_storeu_ps(p, l);
            _mm256_storeu_ps(p.add(8), h);
        }
    }
}

/// # Safety
/// [`Kernels::pack_w`] contract, AVX2 and F16C available.
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn pack256(w: &Matrix<'_>, n0: usize, nr: usize, k0: usize, kc: usize, dst: &mut [f32]) {
    const NR: usize = 16;
    let dst = &mut dst[..kc * NR];
    if !w.k_major {
        // Row-major: read rows along k, 8 at a time, and transpose 8 x 8 in registers (see
        // `pack512` for why not gather).
        for jb in [0, 8] {
            let rows = nr.saturating_sub(jb).min(8);
            if rows == 0 {
                for d in dst.chunks_exact_mut(NR) {
                    d[jb..jb + 8].fill(0.0);
                }
                continue;
            }
            let mut kk = 0;
            while kk < kc {
                let len = 8.min(kc - kk);
                let mut r = [_mm256_setzero_ps(); 8];
                for (j, rj) in r[..rows].iter_mut().enumerate() {
                    // SAFETY: row n0+jb+j < N, and k0+kk+len <= K, checked by matmul.
                    *rj = unsafe { load_row8(w, n0 + jb + j, k0 + kk, len) };
                }
                transpose8(&mut r);
                for (q, rq) in r[..len].iter().enumerate() {
                    let o = (kk + q) * NR + jb;
                    // SAFETY: o + 8 <= kc * NR = dst.len().
                    unsafe { _mm256_storeu_ps(dst[o..o + 8].as_mut_ptr(), *rq) };
                }
                kk += len;
            }
        }
        return;
    }
    // k-major: the panel's outputs of one k are contiguous (gathered with stride 1).
    let rs = 1;
    let ks = w.rows;
    let mut sc = [1.0f32; NR];
    if let WeightData::I8 { scale, .. } = w.data {
        sc[..nr].copy_from_slice(&scale[n0..n0 + nr]);
    }
    for (kk, d) in dst.chunks_exact_mut(NR).enumerate() {
        let base = n0 * rs + (k0 + kk) * ks;
        // SAFETY: every index is below N * K (checked by matmul); raw buffers hold 16 lanes.
        unsafe {
            let (v0, v1) = match w.data {
                WeightData::F32(v) => {
                    let mut raw = [0.0f32; NR];
                    for (j, r) in raw[..nr].iter_mut().enumerate() {
                        *r = v[base + j * rs];
                    }
                    (
                        _mm256_loadu_ps(raw.as_ptr()),
                        _mm256_loadu_ps(raw.as_ptr().add(8)),
                    )
                }
                WeightData::F16(v) => {
                    let mut raw = [0u16; NR];
                    for (j, r) in raw[..nr].iter_mut().enumerate() {
                        *r = v[base + j * rs].to_bits();
                    }
                    let p = raw.as_ptr() as *const __m128i;
                    (
                        _mm256_cvtph_ps(_mm_loadu_si128(p)),
                        _mm256_cvtph_ps(_mm_loadu_si128(p.add(1))),
                    )
                }
                WeightData::I8 { q, .. } => {
                    let mut raw = [0i8; NR];
                    for (j, r) in raw[..nr].iter_mut().enumerate() {
                        *r = q[base + j * rs];
                    }
                    let x = _mm_loadu_si128(raw.as_ptr() as *const __m128i);
                    let lo = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(x));
                    let hi = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(_mm_srli_si128::<8>(x)));
                    (
                        _mm256_mul_ps(lo, _mm256_loadu_ps(sc.as_ptr())),
                        _mm256_mul_ps(hi, _mm256_loadu_ps(sc.as_ptr().add(8))),
                    )
                }
            };
            _mm256_storeu_ps(d.as_mut_ptr(), v0);
            _mm256_storeu_ps(d.as_mut_ptr().add(8), v1);
        }
    }
}

/// Inputs `k .. k + len` (`len <= 8`, zero beyond) of weight row `n`, as f32.
///
/// # Safety
/// `n < w.rows`, `k + len <= w.cols`, row-major storage; AVX2 and F16C available.
#[inline]
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn load_row8(w: &Matrix<'_>, n: usize, k: usize, len: usize) -> __m256 {
    let s = n * w.cols + k;
    // SAFETY (all arms): full loads read s .. s + 8 <= N * K; partial ones go through a
    // zeroed stack copy of `len` values.
    unsafe {
        match w.data {
            WeightData::F32(v) => {
                let mut raw = [0.0f32; 8];
                let p = if len == 8 {
                    v[s..s + 8].as_ptr()
                } else {
                    raw[..len].copy_from_slice(&v[s..s + len]);
                    raw.as_ptr()
                };
                _mm256_loadu_ps(p)
            }
            WeightData::F16(v) => {
                let mut raw = [half::f16::ZERO; 8];
                let p = if len == 8 {
                    v[s..s + 8].as_ptr()
                } else {
                    raw[..len].copy_from_slice(&v[s..s + len]);
                    raw.as_ptr()
                };
                _mm256_cvtph_ps(_mm_loadu_si128(p as *const __m128i))
            }
            WeightData::I8 { q, scale } => {
                let mut raw = [0i8; 8];
                let p = if len == 8 {
                    q[s..s + 8].as_ptr()
                } else {
                    raw[..len].copy_from_slice(&q[s..s + len]);
                    raw.as_ptr()
                };
                let x =
                    _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(_mm_loadl_epi64(p as *const __m128i)));
                _mm256_mul_ps(x, _mm256_set1_ps(scale[n]))
            }
        }
    }
}

/// In-place 8 x 8 transpose: afterwards `r[q]` lane `j` is the old `r[j]` lane `q`.
#[inline]
#[target_feature(enable = "avx2")]
fn transpose8(r: &mut [__m256; 8]) {
    let mut t = [_mm256_setzero_ps(); 8];
    for i in 0..4 {
        t[2 * i] = _mm256_unpacklo_ps(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm256_unpackhi_ps(r[2 * i], r[2 * i + 1]);
    }
    for b in [0, 4] {
        r[b] = _mm256_shuffle_ps::<0x44>(t[b], t[b + 2]);
        r[b + 1] = _mm256_shuffle_ps::<0xEE>(t[b], t[b + 2]);
        r[b + 2] = _mm256_shuffle_ps::<0x44>(t[b + 1], t[b + 3]);
        r[b + 3] = _mm256_shuffle_ps::<0xEE>(t[b + 1], t[b + 3]);
    }
    for i in 0..4 {
        t[i] = _mm256_permute2f128_ps::<0x20>(r[i], r[4 + i]);
        t[4 + i] = _mm256_permute2f128_ps::<0x31>(r[i], r[4 + i]);
    }
    *r = t;
}
