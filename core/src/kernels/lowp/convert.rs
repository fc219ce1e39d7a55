//! The activation conversions the low-precision drivers run before their loop nests, in SIMD:
//! f32 → bf16 (round to nearest even) and the per-row symmetric int8 quantisation
//! (`s = max|x| / 127`). A [`RowConverter`] is picked once per CPU, like a micro-kernel; every
//! converter gives bit-identical results to the scalar one (`half::bf16::from_f32` and
//! `lowp::quantise` after `max|x|`, the drivers'), so swapping them changes no output.
//!
//! `vcvtneps2bf16` (AVX512-BF16) rounds to nearest even and quiets NaNs exactly as `half`
//! does, but treats subnormal inputs as zero (Intel's pseudocode: DAZ, no MXCSR), where `half`
//! rounds them to the nearest bf16 subnormal. The AVX512-BF16 converter therefore redoes the
//! lanes whose input has a zero exponent with the integer rounding (`(x + 0x7fff + lsb) >> 16`,
//! exact for every non-NaN input), so it matches `half` bit for bit; plain AVX-512F CPUs use
//! that integer rounding for every lane.

use super::row_scales;
use super::check_len;
use crate::error::Result;
use crate::kernels::cpu::Cpu;
use half::bf16;

/// Row conversions for one CPU.
#[derive(Debug, Clone, Copy)]
pub struct RowConverter {
    name: &'static str,
    bf16: fn(&[f32], &mut [u16]),
    // A row's quantisation in two halves (`i8_row` runs both; drivers that quantise a row in
    // segments call them apart).
    amax: fn(&[f32]) -> f32,
    quantise: fn(&[f32], f32, &mut [i8]),
}

impl RowConverter {
    /// The fastest converter `cpu` runs.
    pub fn new(cpu: &Cpu) -> RowConverter {
        #[cfg(target_arch = "x86_64")]
        {
            if cpu.avx512_bf16 {
                return x86::AVX512_BF16;
            }
            if cpu.avx512f {
                return x86::AVX512F;
            }
            if cpu.avx2 {
                return x86::AVX2;
            }
        }
        let _ = cpu;
        RowConverter::scalar()
    }

    /// Plain Rust, any target: the definition the others are tested against.
    pub const fn scalar() -> RowConverter {
        RowConverter {
            name: "scalar",
            bf16: bf16_row_scalar,
            amax: amax_scalar,
            quantise: quantise_with_scalar,
        }
    }

    /// `"avx512-bf16"`, `"avx512f"`, `"avx2"` or `"scalar"`.
    pub fn name(&self) -> &'static str {
        self.name
    }

    /// `dst[i] = bf16(src[i])` (bits, round to nearest even) for the first `src.len()` values;
    /// the rest of `dst` is zeroed (the K padding). `dst` must hold `src.len()` values.
    pub fn bf16_row(&self, src: &[f32], dst: &mut [u16]) -> Result<()> {
        check_len("lowp::convert: bf16 row", src.len(), dst.len())?;
        (self.bf16)(src, &mut dst[..src.len()]);
        dst[src.len()..].fill(0);
        Ok(())
    }

    /// Quantises `src` into `dst` (zero-padded past `src.len()`), returning the row's scale:
    /// `q = clamp(round_even(x · 127 / amax), ±127)`, NaN → 0, a zero or non-finite `amax` → all
    /// zeros and scale 0.
    pub fn i8_row(&self, src: &[f32], dst: &mut [i8]) -> Result<f32> {
        check_len("lowp::convert: int8 row", src.len(), dst.len())?;
        let (s, inv) = row_scales((self.amax)(src));
        (self.quantise)(src, inv, &mut dst[..src.len()]);
        dst[src.len()..].fill(0);
        Ok(s)
    }
}

impl RowConverter {
    /// `dst[i] = bf16(src[i])` for `i < src.len()`, unchecked length (`dst.len() >= src.len()`
    /// is the caller's, a driver's segment buffer).
    pub(crate) fn bf16_segment(&self, src: &[f32], dst: &mut [u16]) {
        (self.bf16)(src, &mut dst[..src.len()])
    }

    /// `max |x|` of a row segment, NaNs skipped (as [`Self::i8_row`] takes it).
    pub(crate) fn amax(&self, src: &[f32]) -> f32 {
        (self.amax)(src)
    }

    /// The values of [`Self::i8_row`] for a segment of a row whose inverse scale is `inv`
    /// (`row_scales(amax).1`); `dst.len() >= src.len()`.
    pub(crate) fn quantise_segment(&self, src: &[f32], inv: f32, dst: &mut [i8]) {
        (self.quantise)(src, inv, &mut dst[..src.len()])
    }
}

fn amax_scalar(src: &[f32]) -> f32 {
    src.iter().fold(0.0f32, |m, x| m.max(x.abs()))
}

fn quantise_with_scalar(src: &[f32], inv: f32, dst: &mut [i8]) {
    for (d, x) in dst.iter_mut().zip(src) {
        *d = super::quantise(*x, inv);
    }
}

fn bf16_row_scalar(src: &[f32], dst: &mut [u16]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d = bf16::from_f32(*s).to_bits();
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::RowConverter;
    use core::arch::x86_64::*;

    // SAFETY (every closure): these converters are picked only for CPUs with the features.
    pub(super) const AVX512_BF16: RowConverter = RowConverter {
        name: "avx512-bf16",
        bf16: |s, d| unsafe { bf16_cvtne(s, d) },
        amax: |s| unsafe { amax(s) },
        quantise: |s, inv, d| unsafe { quantise_with(s, inv, d) },
    };
    pub(super) const AVX512F: RowConverter = RowConverter {
        name: "avx512f",
        bf16: |s, d| unsafe { bf16_integer(s, d) },
        amax: |s| unsafe { amax(s) },
        quantise: |s, inv, d| unsafe { quantise_with(s, inv, d) },
    };

    pub(super) const AVX2: RowConverter = RowConverter {
        name: "avx2",
        bf16: |s, d| unsafe { avx2::bf16_integer(s, d) },
        amax: |s| unsafe { avx2::amax(s) },
        quantise: |s, inv, d| unsafe { avx2::quantise_with(s, inv, d) },
    };

    /// Lanes `0..len` of a 16-lane block (the row's tail is a partial block).
    fn lanes(len: usize) -> __mmask16 {
        if len >= 16 { 0xffff } else { (1u16 << len) - 1 }
    }

    /// Round to nearest even in integers: `(x + 0x7fff + bit16) >> 16`, NaNs quieted
    /// (`x >> 16 | 0x40`) — `half::bf16::from_f32` exactly, subnormals included.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn rne_integer(x: __m512i) -> __m512i {
        let lsb = _mm512_and_si512(_mm512_srli_epi32::<16>(x), _mm512_set1_epi32(1));
        let rounded = _mm512_srli_epi32::<16>(_mm512_add_epi32(x, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7fff))));
        let nan = _mm512_cmpgt_epu32_mask(_mm512_and_si512(x, _mm512_set1_epi32(0x7fff_ffff)), _mm512_set1_epi32(0x7f80_0000));
        let quiet = _mm512_or_si512(_mm512_srli_epi32::<16>(x), _mm512_set1_epi32(0x40));
        _mm512_mask_blend_epi32(nan, rounded, quiet)
    }

    /// # Safety
    /// The CPU has AVX-512F; `dst.len() == src.len()`.
    #[target_feature(enable = "avx512f")]
    unsafe fn bf16_integer(src: &[f32], dst: &mut [u16]) {
        for (i, s) in src.chunks(16).enumerate() {
            let m = lanes(s.len());
            // SAFETY: masked lanes stay within the chunk and its destination.
            unsafe {
                let x = _mm512_maskz_loadu_epi32(m, s.as_ptr() as *const i32);
                _mm512_mask_cvtepi32_storeu_epi16(dst.as_mut_ptr().add(16 * i) as *mut _, m, rne_integer(x));
            }
        }
    }

    /// # Safety
    /// The CPU has AVX512-BF16 (and F); `dst.len() == src.len()`.
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn bf16_cvtne(src: &[f32], dst: &mut [u16]) {
        for (i, s) in src.chunks(16).enumerate() {
            let m = lanes(s.len());
            // SAFETY: masked lanes stay within the chunk and its destination.
            unsafe {
                let x = _mm512_maskz_loadu_epi32(m, s.as_ptr() as *const i32);
                let cvt = core::mem::transmute::<__m256bh, __m256i>(_mm512_cvtneps_pbh(_mm512_castsi512_ps(x)));
                let mut out = _mm512_cvtepu16_epi32(cvt);
                // Zero-exponent inputs (subnormals; zeros give the same either way), which the
                // instruction flushes: redo them in integers.
                let tiny = _mm512_testn_epi32_mask(x, _mm512_set1_epi32(0x7f80_0000));
                if tiny != 0 {
                    out = _mm512_mask_blend_epi32(tiny, out, rne_integer(x));
                }
                _mm512_mask_cvtepi32_storeu_epi16(dst.as_mut_ptr().add(16 * i) as *mut _, m, out);
            }
        }
    }

    /// # Safety
    /// The CPU has AVX-512F.
    #[target_feature(enable = "avx512f")]
    unsafe fn amax(src: &[f32]) -> f32 {
        // max(|x|, m): `vmaxps` returns its second operand when the first is NaN, so NaNs are
        // skipped as `f32::max` skips them.
        let mut mx = _mm512_setzero_ps();
        for s in src.chunks(16) {
            // SAFETY: masked lanes stay within the chunk.
            let x = unsafe { _mm512_maskz_loadu_ps(lanes(s.len()), s.as_ptr()) };
            mx = _mm512_max_ps(_mm512_abs_ps(x), mx);
        }
        _mm512_reduce_max_ps(mx)
    }

    /// # Safety
    /// The CPU has AVX-512F; `dst.len() == src.len()`.
    #[target_feature(enable = "avx512f")]
    unsafe fn quantise_with(src: &[f32], inv: f32, dst: &mut [i8]) {
        let (inv, lo, hi) = (_mm512_set1_ps(inv), _mm512_set1_ps(-127.0), _mm512_set1_ps(127.0));
        for (i, s) in src.chunks(16).enumerate() {
            let m = lanes(s.len());
            // SAFETY: masked lanes stay within the chunk and its destination.
            unsafe {
                let v = _mm512_mul_ps(_mm512_maskz_loadu_ps(m, s.as_ptr()), inv);
                // Round to nearest even (as `rintf` in the default mode), clamp, NaN → 0.
                let r = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(v);
                let ordered = _mm512_cmp_ps_mask::<_CMP_ORD_Q>(v, v);
                let q = _mm512_maskz_cvttps_epi32(ordered, _mm512_min_ps(_mm512_max_ps(r, lo), hi));
                _mm512_mask_cvtepi32_storeu_epi8(dst.as_mut_ptr().add(16 * i) as *mut _, m, q);
            }
        }
    }

    /// The same conversions on ymm, 8 lanes at a time; a row's last `len % 8` values go
    /// through the scalar definitions (AVX2 has no byte- or word-masked stores).
    mod avx2 {
        use core::arch::x86_64::*;

        /// # Safety
        /// The CPU has AVX2; `dst.len() == src.len()`.
        #[target_feature(enable = "avx2")]
        pub(super) unsafe fn bf16_integer(src: &[f32], dst: &mut [u16]) {
            let (body, tail) = src.split_at(src.len() / 8 * 8);
            let (one, half, abs, inf, quiet) = (
                _mm256_set1_epi32(1),
                _mm256_set1_epi32(0x7fff),
                _mm256_set1_epi32(0x7fff_ffff),
                _mm256_set1_epi32(0x7f80_0000),
                _mm256_set1_epi32(0x40),
            );
            for (i, s) in body.chunks_exact(8).enumerate() {
                // SAFETY: 8 values in `s`, 8 destinations at `8 i` (`dst.len() == src.len()`).
                unsafe {
                    let x = _mm256_loadu_si256(s.as_ptr() as *const _);
                    // `half`'s rounding, as the AVX-512F converter does it: see `rne_integer`.
                    let lsb = _mm256_and_si256(_mm256_srli_epi32::<16>(x), one);
                    let rounded = _mm256_srli_epi32::<16>(_mm256_add_epi32(x, _mm256_add_epi32(lsb, half)));
                    let nan = _mm256_cmpgt_epi32(_mm256_and_si256(x, abs), inf);
                    let r = _mm256_blendv_epi8(rounded, _mm256_or_si256(_mm256_srli_epi32::<16>(x), quiet), nan);
                    // Every lane is below 2^16: the unsigned pack keeps it; qwords 0 and 2 hold lanes 0..8.
                    let packed = _mm256_permute4x64_epi64::<0b1000>(_mm256_packus_epi32(r, r));
                    _mm_storeu_si128(dst.as_mut_ptr().add(8 * i) as *mut _, _mm256_castsi256_si128(packed));
                }
            }
            super::super::bf16_row_scalar(tail, &mut dst[body.len()..]);
        }

        /// # Safety
        /// The CPU has AVX2.
        #[target_feature(enable = "avx2")]
        pub(super) unsafe fn amax(src: &[f32]) -> f32 {
            let (body, tail) = src.split_at(src.len() / 8 * 8);
            let abs = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff));
            let mut mx = _mm256_setzero_ps();
            for s in body.chunks_exact(8) {
                // SAFETY: 8 values in `s`. `vmaxps` returns its second operand when the first
                // is NaN: NaNs are skipped, as `f32::max` skips them.
                let x = unsafe { _mm256_loadu_ps(s.as_ptr()) };
                mx = _mm256_max_ps(_mm256_and_ps(x, abs), mx);
            }
            let mut lanes = [0f32; 8];
            // SAFETY: 8 values.
            unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), mx) };
            lanes.iter().fold(super::super::amax_scalar(tail), |m, v| m.max(*v))
        }

        /// # Safety
        /// The CPU has AVX2; `dst.len() == src.len()`.
        #[target_feature(enable = "avx2")]
        pub(super) unsafe fn quantise_with(src: &[f32], inv: f32, dst: &mut [i8]) {
            let (body, tail) = src.split_at(src.len() / 8 * 8);
            // `lowp::quantise` per lane: the same adds of the same magic number (round to
            // nearest even), clamped to ±127 (before the conversion, which would turn ±∞ into
            // i32::MIN), NaN → 0.
            let (vinv, magic) = (_mm256_set1_ps(inv), _mm256_set1_ps(12_582_912.0));
            let (lo, hi) = (_mm256_set1_ps(-127.0), _mm256_set1_ps(127.0));
            for (i, s) in body.chunks_exact(8).enumerate() {
                // SAFETY: 8 values in `s`, 8 destinations at `8 i`.
                unsafe {
                    let v = _mm256_mul_ps(_mm256_loadu_ps(s.as_ptr()), vinv);
                    let r = _mm256_sub_ps(_mm256_add_ps(v, magic), magic);
                    let ordered = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_ORD_Q>(v, v));
                    let q = _mm256_and_si256(_mm256_cvttps_epi32(_mm256_min_ps(_mm256_max_ps(r, lo), hi)), ordered);
                    // i32 → i8 within each 128-bit lane (values fit), then lanes 0 and 1's
                    // first four bytes side by side.
                    let b = _mm256_packs_epi16(_mm256_packs_epi32(q, q), _mm256_setzero_si256());
                    let out = _mm_unpacklo_epi32(_mm256_castsi256_si128(b), _mm256_extracti128_si256::<1>(b));
                    _mm_storel_epi64(dst.as_mut_ptr().add(8 * i) as *mut _, out);
                }
            }
            super::super::quantise_with_scalar(tail, inv, &mut dst[body.len()..]);
        }
    }
}
