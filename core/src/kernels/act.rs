//! Elementwise activations and the softmax, in place.

use super::attention::Isa;

/// Exact GELU, `x/2 · (1 + erf(x/√2))` (torch `nn.GELU()` default, not the tanh form).
///
/// Computed as `x · (1 - erfc(z)/2)` for x >= 0 and `x · erfc(z)/2` below, z = |x|/√2, with
/// the Chebyshev-fitted `erfc(z) = t·exp(-z² + P(t))`, t = 1/(1 + z/2) (Numerical Recipes'
/// `erfcc`, relative error < 1.2e-7 everywhere): relative accuracy holds in the negative tail,
/// where `1 + erf` cancels. On AVX-512 it runs hand-written ([`avx512`]: no division, FMAs);
/// elsewhere the branch-free loop below, autovectorised (libm's `erff` does not vectorise, and
/// GELU runs on every MLP hidden unit).
pub fn gelu(x: &mut [f32]) {
    gelu_isa(Isa::best(), x)
}

/// GELU for a result that is rounded to bf16 (relative 2⁻⁹) or quantised to int8 right after:
/// the same formula with a degree-5 `P` fitted over `z ≤ 10` and a degree-4 `2^f`, relative
/// error below 2⁻¹⁵ for every f32 `x ≥ -14` (measured against f64 in
/// `tests/kernels_gelu.rs`; below -14 the result is under 1e-40 and its error too), so the
/// rounding that follows hides it. The portable build (no AVX-512) runs [`gelu`] itself.
pub fn gelu_rounded(x: &mut [f32]) {
    gelu_rounded_isa(Isa::best(), x)
}

/// [`gelu`] compiled for `isa` (AVX-512: hand-written; AVX2: the portable Rust autovectorised
/// at that width); falls back to the portable build when the CPU lacks it.
pub fn gelu_isa(isa: Isa, x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if isa.is_available() {
        match isa {
            // SAFETY: the CPU has the features (checked just above).
            Isa::Avx512 => return unsafe { avx512::gelu(x, &EXACT) },
            Isa::Avx2 => return unsafe { gelu_avx2(x) },
            _ => {}
        }
    }
    let _ = isa;
    gelu_portable(x)
}

/// [`gelu_rounded`] compiled for `isa`: the cheaper polynomials on AVX-512, [`gelu_isa`]
/// elsewhere (an AVX2 or NEON build of them is not written yet).
pub fn gelu_rounded_isa(isa: Isa, x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if isa == Isa::Avx512 && isa.is_available() {
        // SAFETY: the CPU has AVX-512F (checked just above).
        return unsafe { avx512::gelu(x, &ROUNDED) };
    }
    gelu_isa(isa, x)
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512;

/// The two polynomials of a GELU, highest degree first: `P(t)` of the erfc, and `2^f` on
/// `[-1/2, 1/2]`.
#[cfg(target_arch = "x86_64")]
pub(crate) struct GeluPoly {
    erfc: &'static [f32],
    exp2: &'static [f32],
}

/// [`gelu`]'s: Numerical Recipes' `P`, and a degree-6 Chebyshev fit of `2^f` (relative error
/// 2.6e-9, far below f32's rounding).
#[cfg(target_arch = "x86_64")]
pub(crate) const EXACT: GeluPoly = GeluPoly {
    erfc: &ERFC_P,
    exp2: &[0.000_154_697_32, 0.001_340_043_3, 0.009_618_025, 0.055_503_27, 0.240_226_5, core::f32::consts::LN_2, 1.0],
};

/// [`gelu_rounded`]'s: `P` a degree-5 Chebyshev fit of `ln(erfc(z)/t) + z²` over t in [1/6, 1]
/// (z ≤ 10; error 8.2e-6 in the log), `2^f` of degree 4 (relative error 3.6e-6).
#[cfg(target_arch = "x86_64")]
pub(crate) const ROUNDED: GeluPoly = GeluPoly {
    erfc: &[0.230_585_74, -0.714_845_84, 0.481_269_12, 0.250_623_9, 1.019_012_3, -1.266_637_1],
    exp2: &[0.009_676_037, 0.055_922_035, 0.240_221_07, 0.693_121, 1.000_000_1],
};

fn gelu_portable(x: &mut [f32]) {
    for v in x {
        *v = gelu_one(*v);
    }
}

/// # Safety
/// The CPU must have AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gelu_avx2(x: &mut [f32]) {
    gelu_portable_inline(x)
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn gelu_portable_inline(x: &mut [f32]) {
    for v in x {
        *v = gelu_one(*v);
    }
}

/// Coefficients of P(t), highest degree first.
const ERFC_P: [f32; 10] = [
    0.170_872_77,
    -0.822_152_23,
    1.488_515_9,
    -1.135_204,
    0.278_868_07,
    -0.186_288_06,
    0.096_784_18,
    0.374_091_96,
    1.000_023_7,
    -1.265_512_2,
];

/// 2^-64.
const TWO_M64: f32 = f32::from_bits(63 << 23);

#[inline(always)]
fn gelu_one(x: f32) -> f32 {
    let z = x.abs() * core::f32::consts::FRAC_1_SQRT_2;
    let t = 1.0 / (1.0 + 0.5 * z);
    let mut p = ERFC_P[0];
    for c in &ERFC_P[1..] {
        p = p * t + c;
    }
    let a = (p - z * z) * core::f32::consts::LOG2_E;
    // `exp2_lane` stops at 2^-100 (x < -11.8 here); the tail is taken 2^64 higher and scaled
    // back exactly, so results keep their precision down to f32's subnormals (x ≈ -14).
    let deep = a < -64.0;
    let e = super::attention::exp2_lane(if deep { a + 64.0 } else { a }) * if deep { TWO_M64 } else { 1.0 };
    let half_erfc = 0.5 * t * e;
    x * if x >= 0.0 { 1.0 - half_erfc } else { half_erfc }
}

/// `x · sigmoid(x)`.
pub fn silu(x: &mut [f32]) {
    for v in x {
        *v /= 1.0 + libm::expf(-*v);
    }
}

pub fn relu(x: &mut [f32]) {
    for v in x {
        *v = v.max(0.0);
    }
}

/// Softmax of one vector, as torch computes it: `exp(x - max) * (1 / sum)`.
pub fn softmax(x: &mut [f32]) {
    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0f32;
    for v in x.iter_mut() {
        *v = libm::expf(*v - max);
        sum += *v;
    }
    let inv = 1.0 / sum;
    for v in x.iter_mut() {
        *v *= inv;
    }
}
