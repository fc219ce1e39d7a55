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
const VNNI: u8 = 8;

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

/// AVX-512 VNNI and BW (for the int8 x int8 path).
pub(super) fn has_vnni() -> bool {
    features() & VNNI != 0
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
    let vnni = avx512 && bit(l7.ebx, 30) && bit(l7.ecx, 11);
    (if avx2 { AVX2 } else { 0 }) | (if avx512 { AVX512 } else { 0 }) | (if vnni { VNNI } else { 0 })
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

impl Kernels for Avx512 {
    const MR: usize = 12;
    const NR: usize = 32;
    unsafe fn tile(m: usize, kc: usize, a: *const f32, w: *const f32, c: *mut f32, ldc: usize, st: Store) {
        macro_rules! go {
            ($($m:literal)*) => {
                match m {
                    // SAFETY: forwarded `Kernels::tile` contract (features checked by the caller).
                    $($m => unsafe { k512::<$m>(kc, a, w, c, ldc, st) },)*
                    _ => {}
                }
            };
        }
        go!(1 2 3 4 5 6 7 8 9 10 11 12)
    }
    unsafe fn pack_w(w: &Matrix<'_>, n0: usize, nr: usize, k0: usize, kc: usize, dst: &mut [f32]) {
        // SAFETY: forwarded contract.
        unsafe { pack512(w, n0, nr, k0, kc, dst) }
    }
}

/// # Safety
/// [`Kernels::tile`] with `m = M`, AVX-512F available.
#[target_feature(enable = "avx512f")]
unsafe fn k512<const M: usize>(kc: usize, a: *const f32, w: *const f32, c: *mut f32, ldc: usize, st: Store) {
    let mut lo = [_mm512_setzero_ps(); M];
    let mut hi = [_mm512_setzero_ps(); M];
    let (mut a, mut w) = (a, w);
    for _ in 0..kc {
        // SAFETY: `w` holds kc rows of 32, `a` M rows of kc at stride ASTRIDE; both pointers
        // advance one k per iteration.
        unsafe {
            let w0 = _mm512_loadu_ps(w);
            let w1 = _mm512_loadu_ps(w.add(16));
            for i in 0..M {
                let av = _mm512_set1_ps(*a.add(i * ASTRIDE));
                lo[i] = _mm512_fmadd_ps(av, w0, lo[i]);
                hi[i] = _mm512_fmadd_ps(av, w1, hi[i]);
            }
            a = a.add(1);
            w = w.add(32);
        }
    }
    for i in 0..M {
        // SAFETY: row i of the output tile holds 32 writable values; a Bias store points at 32.
        unsafe {
            let p = c.add(i * ldc);
            let (l, h) = match st {
                Store::Set => (lo[i], hi[i]),
                Store::Add => (_mm512_add_ps(lo[i], _mm512_loadu_ps(p)), _mm512_add_ps(hi[i], _mm512_loadu_ps(p.add(16)))),
                Store::Bias(b) => (_mm512_add_ps(lo[i], _mm512_loadu_ps(b)), _mm512_add_ps(hi[i], _mm512_loadu_ps(b.add(16)))),
            };
            _mm512_storeu_ps(p, l);
            _mm512_storeu_ps(p.add(16), h);
        }
    }
}

/// Weight panel packing with vector dequantisation (16 lanes at a time).
///
/// # Safety
/// [`Kernels::pack_w`] contract, AVX-512F available.
#[target_feature(enable = "avx512f")]
unsafe fn pack512(w: &Matrix<'_>, n0: usize, nr: usize, k0: usize, kc: usize, dst: &mut [f32]) {
    const NR: usize = 32;
    let dst = &mut dst[..kc * NR];
    if w.k_major && nr == NR {
        // Stored [K, N]: the panel's 32 outputs of one k are contiguous.
        let n = w.rows;
        for (kk, d) in dst.chunks_exact_mut(NR).enumerate() {
            let s = (k0 + kk) * n + n0;
            // SAFETY: s + 32 <= K * N (checked by matmul); d has 32 elements.
            unsafe {
                let (v0, v1) = match w.data {
                    WeightData::F32(v) => (_mm512_loadu_ps(v[s..s + 32].as_ptr()), _mm512_loadu_ps(v[s + 16..s + 32].as_ptr())),
                    WeightData::F16(v) => {
                        let p = v[s..s + 32].as_ptr() as *const __m256i;
                        (_mm512_cvtph_ps(_mm256_loadu_si256(p)), _mm512_cvtph_ps(_mm256_loadu_si256(p.add(1))))
                    }
                    WeightData::I8 { q, scale } => {
                        let p = q[s..s + 32].as_ptr() as *const __m128i;
                        let sc = scale[n0..n0 + 32].as_ptr();
                        (
                            _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm_loadu_si128(p))), _mm512_loadu_ps(sc)),
                            _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm_loadu_si128(p.add(1)))), _mm512_loadu_ps(sc.add(16))),
                        )
                    }
                };
                _mm512_storeu_ps(d.as_mut_ptr(), v0);
                _mm512_storeu_ps(d.as_mut_ptr().add(16), v1);
            }
        }
        return;
    }
    if w.k_major {
        super::pack_w_generic::<NR>(w, n0, nr, k0, kc, dst);
        return;
    }
    // Stored [N, K]: a transpose. Gather each k's 32 raw values across rows (scalar loads,
    // which the core issues three per cycle), then widen them with one vector conversion.
    let kd = w.cols;
    match w.data {
        WeightData::F32(v) => {
            let v = &v[n0 * kd..(n0 + nr) * kd];
            if nr < NR {
                dst.fill(0.0);
            }
            for (kk, d) in dst.chunks_exact_mut(NR).enumerate() {
                for (j, dj) in d[..nr].iter_mut().enumerate() {
                    *dj = v[j * kd + k0 + kk];
                }
            }
        }
        WeightData::F16(v) => {
            let v = &v[n0 * kd..(n0 + nr) * kd];
            let mut raw = [0u16; NR];
            for (kk, d) in dst.chunks_exact_mut(NR).enumerate() {
                for (j, r) in raw[..nr].iter_mut().enumerate() {
                    *r = v[j * kd + k0 + kk].to_bits();
                }
                // SAFETY: raw holds 32 u16, d 32 f32.
                unsafe {
                    let p = raw.as_ptr() as *const __m256i;
                    _mm512_storeu_ps(d.as_mut_ptr(), _mm512_cvtph_ps(_mm256_loadu_si256(p)));
                    _mm512_storeu_ps(d.as_mut_ptr().add(16), _mm512_cvtph_ps(_mm256_loadu_si256(p.add(1))));
                }
            }
        }
        WeightData::I8 { q, scale } => {
            let q = &q[n0 * kd..(n0 + nr) * kd];
            let mut sc = [0.0f32; NR];
            sc[..nr].copy_from_slice(&scale[n0..n0 + nr]);
            let mut raw = [0i8; NR];
            for (kk, d) in dst.chunks_exact_mut(NR).enumerate() {
                for (j, r) in raw[..nr].iter_mut().enumerate() {
                    *r = q[j * kd + k0 + kk];
                }
                // SAFETY: raw holds 32 i8, sc and d 32 f32.
                unsafe {
                    let p = raw.as_ptr() as *const __m128i;
                    let v0 = _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm_loadu_si128(p)));
                    let v1 = _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm_loadu_si128(p.add(1))));
                    _mm512_storeu_ps(d.as_mut_ptr(), _mm512_mul_ps(v0, _mm512_loadu_ps(sc.as_ptr())));
                    _mm512_storeu_ps(d.as_mut_ptr().add(16), _mm512_mul_ps(v1, _mm512_loadu_ps(sc.as_ptr().add(16))));
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------
// AVX2 + FMA
// ---------------------------------------------------------------------------------------

pub(super) struct Avx2;

impl Kernels for Avx2 {
    const MR: usize = 6;
    const NR: usize = 16;
    unsafe fn tile(m: usize, kc: usize, a: *const f32, w: *const f32, c: *mut f32, ldc: usize, st: Store) {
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
}

/// # Safety
/// [`Kernels::tile`] with `m = M`, AVX2 and FMA available.
#[target_feature(enable = "avx2,fma")]
unsafe fn k256<const M: usize>(kc: usize, a: *const f32, w: *const f32, c: *mut f32, ldc: usize, st: Store) {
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
                Store::Add => (_mm256_add_ps(lo[i], _mm256_loadu_ps(p)), _mm256_add_ps(hi[i], _mm256_loadu_ps(p.add(8)))),
                Store::Bias(b) => (_mm256_add_ps(lo[i], _mm256_loadu_ps(b)), _mm256_add_ps(hi[i], _mm256_loadu_ps(b.add(8)))),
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
    let (rs, ks) = if w.k_major { (1, w.rows) } else { (w.cols, 1) };
    let mut sc = [1.0f32; NR];
    if let WeightData::I8 { scale, .. } = w.data {
        sc[..nr].copy_from_slice(&scale[n0..n0 + nr]);
    }
    // Same gather-then-widen scheme as `pack512`, for either storage order.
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
                    (_mm256_loadu_ps(raw.as_ptr()), _mm256_loadu_ps(raw.as_ptr().add(8)))
                }
                WeightData::F16(v) => {
                    let mut raw = [0u16; NR];
                    for (j, r) in raw[..nr].iter_mut().enumerate() {
                        *r = v[base + j * rs].to_bits();
                    }
                    let p = raw.as_ptr() as *const __m128i;
                    (_mm256_cvtph_ps(_mm_loadu_si128(p)), _mm256_cvtph_ps(_mm_loadu_si128(p.add(1))))
                }
                WeightData::I8 { q, .. } => {
                    let mut raw = [0i8; NR];
                    for (j, r) in raw[..nr].iter_mut().enumerate() {
                        *r = q[base + j * rs];
                    }
                    let x = _mm_loadu_si128(raw.as_ptr() as *const __m128i);
                    let lo = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(x));
                    let hi = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(_mm_srli_si128::<8>(x)));
                    (_mm256_mul_ps(lo, _mm256_loadu_ps(sc.as_ptr())), _mm256_mul_ps(hi, _mm256_loadu_ps(sc.as_ptr().add(8))))
                }
            };
            _mm256_storeu_ps(d.as_mut_ptr(), v0);
            _mm256_storeu_ps(d.as_mut_ptr().add(8), v1);
        }
    }
}
