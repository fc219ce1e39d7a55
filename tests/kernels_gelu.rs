//! The GELUs against f64 `erf` / `erfc` (libm), over evenly spaced f32 bit patterns of
//! [-16, 16] and special values, on every instruction set: the exact one ([`act::gelu`]) and
//! the one for results rounded to bf16 or quantised next ([`act::gelu_rounded`]).

use ivggt_core::kernels::act;
use ivggt_core::kernels::attention::Isa;

/// GELU in f64: `x/2 · (1 + erf(x/√2))`, as `x/2 · erfc(-x/√2)` below 0 (no cancellation).
fn gelu64(x: f64) -> f64 {
    let z = x / core::f64::consts::SQRT_2;
    if x >= 0.0 {
        0.5 * x * (1.0 + libm::erf(z))
    } else {
        0.5 * x * libm::erfc(-z)
    }
}

/// Largest relative error, as a fraction of `allowed(x)`, where the exact result is at least
/// `floor` in magnitude, and
/// largest absolute error below it, over the f32 bit patterns of [-16, 16] `step` apart.
fn worst(f: &dyn Fn(&mut [f32]), step: u32, floor: f64, allowed: &dyn Fn(f32) -> f64) -> (f64, f32, f64) {
    let (mut rel, mut at, mut abs) = (0f64, 0f32, 0f64);
    let mut xs = Vec::with_capacity(1 << 16);
    let mut check = |xs: &mut Vec<f32>| {
        let mut g = xs.clone();
        f(&mut g);
        for (x, g) in xs.iter().zip(&g) {
            let want = gelu64(*x as f64);
            let err = (*g as f64 - want).abs();
            if want.abs() >= floor {
                // The error as a fraction of what is allowed at x.
                if err / want.abs() / allowed(*x) > rel {
                    (rel, at) = (err / want.abs() / allowed(*x), *x);
                }
            } else {
                abs = abs.max(err);
            }
        }
        xs.clear();
    };
    let top = 16f32.to_bits();
    for sign in [0u32, 0x8000_0000] {
        // Also the bit patterns between the steps, near zero and near ±16.
        let mut b = 0u32;
        while b <= top {
            xs.push(f32::from_bits(b | sign));
            if xs.len() == 1 << 16 {
                check(&mut xs);
            }
            b = b.saturating_add(step);
            if b == u32::MAX {
                break;
            }
        }
    }
    check(&mut xs);
    (rel, at, abs)
}

/// The exact GELU: relative error within `1e-6 + 1.5e-7·x²` of f64 wherever the result is
/// normal (`>= 2^-126`), and absolute error within 2^-126 below (the tail, x < -13.2). The x²
/// term is the formula's own in f32: `exp(-z²)` with z² = x²/2 rounded to f32 (absolute error
/// z²·2⁻²⁴, so relative error of the result ≈ z²·2⁻²⁴ per rounding; 1.9e-5 at x = -12).
#[test]
fn exact_gelu_is_within_its_bound_of_f64_erf() {
    for isa in Isa::ALL {
        let (rel, at, abs) = worst(&|x| act::gelu_isa(isa, x), 997, f32::MIN_POSITIVE as f64, &exact_bound);
        println!("gelu {isa:?}: max relative error / bound {rel:.3} (at x = {at}), absolute below 2^-126 {abs:.3e}");
        assert!(rel <= 1.0, "{isa:?}: relative error {rel} of the bound at x = {at}");
        assert!(abs <= f32::MIN_POSITIVE as f64, "{isa:?}: absolute error {abs:e} in the tail");
    }
}

fn exact_bound(x: f32) -> f64 {
    1e-6 + 1.5e-7 * (x as f64) * (x as f64)
}

/// The cheaper GELU: relative error below 2^-15 (1/64 of bf16's 2^-9) wherever the result is
/// normal, absolute error below 2^-126 under it.
#[test]
fn rounded_gelu_is_far_below_bf16_rounding() {
    for isa in Isa::ALL {
        let (rel, at, abs) = worst(&|x| act::gelu_rounded_isa(isa, x), 997, f32::MIN_POSITIVE as f64, &|_| 1.0);
        println!("gelu_rounded {isa:?}: max relative error {rel:.3e} (at x = {at}), absolute below 2^-126 {abs:.3e}");
        assert!(rel <= 2f64.powi(-15), "{isa:?}: relative error {rel:e} at x = {at}");
        assert!(abs <= f32::MIN_POSITIVE as f64, "{isa:?}: absolute error {abs:e} in the tail");
    }
}

/// Special values: ±0 give ±0... (the sign of GELU(-0) is -0 · 1/2), large x gives x, the far
/// negative tail gives -0, NaN stays NaN, +inf stays +inf; every tail length of a 16-lane block.
#[test]
fn gelus_keep_special_values_and_every_tail_length() {
    for f in [act::gelu_isa as fn(Isa, &mut [f32]), act::gelu_rounded_isa] {
        for isa in Isa::ALL {
            let mut v = [0.0f32, -0.0, 100.0, 3e38, -100.0, -3e38, f32::NAN, f32::INFINITY];
            f(isa, &mut v);
            assert_eq!(v[0].to_bits(), 0f32.to_bits(), "{isa:?}");
            assert_eq!(v[2], 100.0, "{isa:?}");
            assert_eq!(v[3], 3e38, "{isa:?}");
            assert_eq!(v[4], 0.0, "{isa:?}");
            assert_eq!(v[5], 0.0, "{isa:?}");
            assert!(v[6].is_nan(), "{isa:?}");
            assert_eq!(v[7], f32::INFINITY, "{isa:?}");
            // A prefix of a block is computed like the full block, and the rest is untouched.
            let x: Vec<f32> = (0..37).map(|i| i as f32 * 0.37 - 6.0).collect();
            let mut full = x.clone();
            f(isa, &mut full);
            for len in 0..x.len() {
                let mut part = x.clone();
                f(isa, &mut part[..len]);
                assert_eq!(&part[..len], &full[..len], "{isa:?} len {len}");
                assert_eq!(&part[len..], &x[len..], "{isa:?} len {len}");
            }
        }
    }
}

/// The measurement behind the bounds: every f32 in [-16, 16] (run with `--ignored`; about a
/// minute per variant).
#[test]
#[ignore]
fn gelus_on_every_f32_of_the_range() {
    for (name, f) in [("gelu", act::gelu_isa as fn(Isa, &mut [f32])), ("gelu_rounded", act::gelu_rounded_isa)] {
        for isa in [Isa::Portable, Isa::best()] {
            let (b, at_b, abs) = worst(&|x| f(isa, x), 1, f32::MIN_POSITIVE as f64, &exact_bound);
            let (rel, at, _) = worst(&|x| f(isa, x), 1, f32::MIN_POSITIVE as f64, &|_| 1.0);
            println!("{name} {isa:?}, every f32 of [-16, 16]: max relative error {rel:.4e} (at x = {at}), {b:.3} of the exact bound (at x = {at_b}), absolute below 2^-126 {abs:.3e}");
        }
    }
}


/// Time per element of each GELU on 32-value segments (as the GEMM epilogue calls it), for the
/// report (run with `--ignored --nocapture`; not an assertion).
#[test]
#[ignore]
fn gelu_speed() {
    let x: Vec<f32> = (0..1 << 16).map(|i| (i as f32 * 0.000_37).sin() * 6.0).collect();
    for (name, f) in [("gelu", act::gelu_isa as fn(Isa, &mut [f32])), ("gelu_rounded", act::gelu_rounded_isa)] {
        for isa in Isa::ALL {
            let mut y = x.clone();
            let t = std::time::Instant::now();
            for _ in 0..200 {
                y.copy_from_slice(&x);
                for seg in y.chunks_mut(32) {
                    f(isa, seg);
                }
            }
            let ns = t.elapsed().as_secs_f64() * 1e9 / (200.0 * x.len() as f64);
            println!("{name} {isa:?}: {ns:.3} ns per element");
        }
    }
}
