//! AVX2 and AVX-512 instantiations, and run-time feature detection without std.

use super::{
    chunk_each_tile, chunk_tiles, widen_portable, write_group, Bufs, Chunk, Lanes, RawOut, EXP2_C, EXP2_MIN, LANES,
    ROUND_MAGIC,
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
/// See `chunk_each_tile`; the CPU must have AVX2, FMA and F16C.
#[target_feature(enable = "avx2,fma,f16c")]
pub(super) unsafe fn chunk_avx2(b: &Bufs, tiles: usize, d: usize, c: Chunk) {
    // SAFETY: forwarded contract; this function has the features Avx2 needs. 16 registers:
    // 4 keys x 2 halves of accumulators leaves room for the query vector and broadcasts.
    unsafe { chunk_each_tile::<Avx2, 4, 4>(b, tiles, d, c) }
}

/// # Safety
/// See `chunk_each_tile`; the CPU must have AVX-512F.
#[target_feature(enable = "avx512f,avx2,fma,f16c")]
pub(super) unsafe fn chunk_avx512(b: &Bufs, tiles: usize, d: usize, c: Chunk) {
    // SAFETY: forwarded contract.
    unsafe {
        // The model's heads are 64 wide and chunk rows are packed (stride d): with both
        // constant, each block's rows are addressed from one register by immediate offsets
        // (the generic loop ran out of general registers and reloaded pointers from the stack).
        if d == 64 && c.k_stride == 64 && c.v_stride == 64 {
            let c = Chunk {
                k_stride: 64,
                v_stride: 64,
                ..c
            };
            blocks_avx512(b, tiles, 64, c)
        } else {
            blocks_avx512(b, tiles, d, c)
        }
    }
}

/// # Safety
/// As for `chunk_avx512`, from code compiled with AVX-512F.
#[inline(always)]
unsafe fn blocks_avx512(b: &Bufs, tiles: usize, d: usize, c: Chunk) {
    // SAFETY: forwarded contract (tiles <= TILES, each block at most BLOCK_TILES = 4). 32
    // registers: 4 tiles x 6 keys (or elements) of accumulators, 4 query (weight) vectors, a
    // broadcast; fewer tiles leave room for 8 keys.
    unsafe {
        let mut t0 = 0;
        while t0 + 4 <= tiles {
            chunk_tiles::<Avx512, 4, 6, 6>(b, t0, d, c);
            t0 += 4;
        }
        match tiles - t0 {
            3 => chunk_tiles::<Avx512, 3, 8, 8>(b, t0, d, c),
            2 => chunk_tiles::<Avx512, 2, 8, 8>(b, t0, d, c),
            1 => chunk_tiles::<Avx512, 1, 8, 8>(b, t0, d, c),
            _ => {}
        }
    }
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

/// The 16 × 16 transpose of 32-bit lanes: `out[c]` lane `p` = `r[p]` lane `c` (unpack 32,
/// unpack 64, two rounds of 128-bit shuffles: 64 shuffles).
///
/// # Safety
/// AVX-512F.
#[inline(always)]
pub(super) unsafe fn transpose16(r: [__m512i; 16]) -> [__m512i; 16] {
    // SAFETY: the caller's contract.
    unsafe {
        let mut t = [_mm512_setzero_si512(); 16];
        for i in 0..8 {
            t[2 * i] = _mm512_unpacklo_epi32(r[2 * i], r[2 * i + 1]);
            t[2 * i + 1] = _mm512_unpackhi_epi32(r[2 * i], r[2 * i + 1]);
        }
        let mut u = [_mm512_setzero_si512(); 16];
        for i in 0..4 {
            u[4 * i] = _mm512_unpacklo_epi64(t[4 * i], t[4 * i + 2]);
            u[4 * i + 1] = _mm512_unpackhi_epi64(t[4 * i], t[4 * i + 2]);
            u[4 * i + 2] = _mm512_unpacklo_epi64(t[4 * i + 1], t[4 * i + 3]);
            u[4 * i + 3] = _mm512_unpackhi_epi64(t[4 * i + 1], t[4 * i + 3]);
        }
        // u[4i + k], 128-bit lane L: rows 4i..4i+3 at column 4L + k.
        let mut out = [_mm512_setzero_si512(); 16];
        for k in 0..4 {
            let v0 = _mm512_shuffle_i32x4::<0x44>(u[k], u[4 + k]);
            let v1 = _mm512_shuffle_i32x4::<0xEE>(u[k], u[4 + k]);
            let w0 = _mm512_shuffle_i32x4::<0x44>(u[8 + k], u[12 + k]);
            let w1 = _mm512_shuffle_i32x4::<0xEE>(u[8 + k], u[12 + k]);
            out[k] = _mm512_shuffle_i32x4::<0x88>(v0, w0);
            out[4 + k] = _mm512_shuffle_i32x4::<0xDD>(v0, w0);
            out[8 + k] = _mm512_shuffle_i32x4::<0x88>(v1, w1);
            out[12 + k] = _mm512_shuffle_i32x4::<0xDD>(v1, w1);
        }
        out
    }
}

/// [`write_group`] in zmm for heads a multiple of 16 wide (the portable loop otherwise): per
/// tile and 16 elements, the accumulator rows times the lanes' `1 / l` (the same products),
/// transposed into 16 query rows. Bit-identical to `write_group`.
///
/// # Safety
/// As for [`write_group`]; `ot` holds the group's tiles (`dt` rows of LANES each), `l` their
/// sums; the CPU has AVX-512F.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn write_group_avx512(out: RawOut, out_stride: usize, q0: usize, nq: usize, h: usize, d: usize, dt: usize, ot: &[f32], l: &[f32]) {
    if !d.is_multiple_of(16) {
        // SAFETY: the caller's contract.
        return unsafe { write_group(out, out_stride, q0, nq, h, d, dt, ot, l) };
    }
    let tiles = nq.div_ceil(LANES);
    assert!(ot.len() >= tiles * LANES * dt && l.len() >= tiles * LANES && dt >= d);
    // SAFETY: loads inside ot / l (asserted); stores of 16 values at element eb < d of the rows
    // of queries < nq, which the caller's contract gives this task; AVX-512F (caller).
    unsafe {
        for t in 0..tiles {
            let lanes = LANES.min(nq - t * LANES);
            let sum = _mm512_loadu_ps(l.as_ptr().add(t * LANES));
            // `sum > 0 ? 1 / sum : 0`, as `write_group` (a NaN sum gives 0 too).
            let pos = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(sum, _mm512_setzero_ps());
            let inv = _mm512_maskz_div_ps(pos, _mm512_set1_ps(1.0), sum);
            for eb in (0..d).step_by(16) {
                let mut r = [_mm512_setzero_si512(); 16];
                for (e, re) in r.iter_mut().enumerate() {
                    let row = _mm512_loadu_ps(ot.as_ptr().add(t * LANES * dt + (eb + e) * LANES));
                    *re = _mm512_castps_si512(_mm512_mul_ps(row, inv));
                }
                let c = transpose16(r);
                for (i, ci) in c.iter().enumerate().take(lanes) {
                    let row = (q0 + t * LANES + i) * out_stride + h * d + eb;
                    _mm512_storeu_si512(out.ptr().add(row).cast(), *ci);
                }
            }
        }
    }
}

const _: () = assert!(LANES == 16);
