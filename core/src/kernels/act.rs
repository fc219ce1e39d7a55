//! Elementwise activations and the softmax, in place.

use super::attention::Isa;

/// Exact GELU, `x/2 · (1 + erf(x/√2))` (torch `nn.GELU()` default, not the tanh form).
///
/// Computed as `x · (1 - erfc(z)/2)` for x >= 0 and `x · erfc(z)/2` below, z = |x|/√2, with
/// the Chebyshev-fitted `erfc(z) = t·exp(-z² + P(t))`, t = 1/(1 + z/2) (Numerical Recipes'
/// `erfcc`, relative error < 1.2e-7 everywhere): relative accuracy holds in the negative tail,
/// where `1 + erf` cancels, and the loop is branch-free so it vectorises (libm's `erff` does
/// not, and GELU runs on every MLP hidden unit).
pub fn gelu(x: &mut [f32]) {
    gelu_isa(Isa::best(), x)
}

/// [`gelu`] compiled for `isa` (the same Rust, autovectorised at that width); falls back to
/// the portable build when the CPU lacks it.
pub fn gelu_isa(isa: Isa, x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if isa.is_available() {
        match isa {
            // SAFETY: the CPU has the features (checked just above).
            Isa::Avx512 => return unsafe { gelu_avx512(x) },
            Isa::Avx2 => return unsafe { gelu_avx2(x) },
            _ => {}
        }
    }
    let _ = isa;
    gelu_portable(x)
}

fn gelu_portable(x: &mut [f32]) {
    for v in x {
        *v = gelu_one(*v);
    }
}

/// # Safety
/// The CPU must have AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn gelu_avx512(x: &mut [f32]) {
    gelu_portable_inline(x)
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

#[inline(always)]
fn gelu_one(x: f32) -> f32 {
    let z = x.abs() * core::f32::consts::FRAC_1_SQRT_2;
    let t = 1.0 / (1.0 + 0.5 * z);
    let mut p = ERFC_P[0];
    for c in &ERFC_P[1..] {
        p = p * t + c;
    }
    let half_erfc = 0.5 * t * super::attention::exp2_lane((p - z * z) * core::f32::consts::LOG2_E);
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
