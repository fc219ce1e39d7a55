//! The non-GEMM, non-attention kernels against naive references: convolutions (direct loops),
//! resizes (hand-computed torch/PIL values and properties), LayerNorm, activations and 2D RoPE.

use half::f16;
use ivggt_core::kernels::attention::Isa;
use ivggt_core::kernels::conv::{conv2d, conv_transpose, conv_transpose_scratch_len, ConvShape};
use ivggt_core::kernels::gemm::gemm_scratch_len;
use ivggt_core::kernels::resize::{
    aa_bicubic_taps, aa_bicubic_taps_f32, bicubic_aa_scratch_len, bilinear_align_corners,
    resize_bicubic_aa, try_bilinear_align_corners, try_resize_bicubic_aa, MAX_TAPS,
};
use ivggt_core::kernels::{act, norm, rope};
use ivggt_core::weights::{Linear, Matrix, Norm, WeightData};
use ivggt_core::Parallel;

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 40) as f32 / (1u64 << 23) as f32 - 1.0
    }
    fn vec(&mut self, n: usize, amp: f32) -> Vec<f32> {
        (0..n).map(|_| self.next() * amp).collect()
    }
}

fn close(got: &[f32], want: &[f64], rel: f64, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(1e-30f64, |m, v| m.max(v.abs()));
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let err = (*g as f64 - w).abs();
        assert!(
            err <= rel * scale,
            "{what}: element {i}: got {g}, want {w} (err {err:e}, scale {scale})"
        );
    }
}

// ---------------------------------------------------------------- convolutions

/// Weights in the three storage types; `at` gives the value the kernels must use.
enum W {
    F32(Vec<f32>),
    F16(Vec<f16>),
    I8(Vec<i8>, Vec<f32>),
}

impl W {
    fn new(rng: &mut Rng, rows: usize, cols: usize, kind: usize) -> W {
        let v = rng.vec(rows * cols, 0.5);
        match kind {
            0 => W::F32(v),
            1 => W::F16(v.iter().map(|x| f16::from_f32(*x)).collect()),
            _ => {
                let scale: Vec<f32> = (0..rows)
                    .map(|r| 0.5 / 127.0 * (1.0 + r as f32 * 0.1))
                    .collect();
                let q = v
                    .iter()
                    .enumerate()
                    .map(|(i, x)| (x / scale[i / cols]).round().clamp(-127.0, 127.0) as i8)
                    .collect();
                W::I8(q, scale)
            }
        }
    }
    fn matrix(&self, rows: usize, cols: usize, k_major: bool) -> Matrix<'_> {
        let data = match self {
            W::F32(v) => WeightData::F32(v),
            W::F16(v) => WeightData::F16(v),
            W::I8(q, s) => WeightData::I8 { q, scale: s },
        };
        Matrix {
            data,
            rows,
            cols,
            k_major,
        }
    }
}

fn pars() -> Vec<Box<dyn Parallel>> {
    vec![
        ivggt_cli::exec::executor(1).unwrap(),
        ivggt_cli::exec::executor(2).unwrap(),
    ]
}

/// Direct convolution: out[oy][ox][co] = b[co] + sum w[co][ci][ky][kx] * x[oy*s+ky-p][ox*s+kx-p][ci].
fn conv_ref(x: &[f32], s: ConvShape, w: &Matrix<'_>, b: Option<&[f32]>) -> Vec<f64> {
    let (oh, ow) = s.out_hw();
    let cout = w.rows;
    let mut out = vec![0.0f64; oh * ow * cout];
    for oy in 0..oh {
        for ox in 0..ow {
            for co in 0..cout {
                let mut acc = b.map_or(0.0, |b| b[co] as f64);
                for ci in 0..s.cin {
                    for ky in 0..s.k {
                        for kx in 0..s.k {
                            let iy = (oy * s.stride + ky) as isize - s.pad as isize;
                            let ix = (ox * s.stride + kx) as isize - s.pad as isize;
                            if iy < 0 || ix < 0 || iy >= s.h as isize || ix >= s.w as isize {
                                continue;
                            }
                            let xv = x[(iy as usize * s.w + ix as usize) * s.cin + ci] as f64;
                            acc += xv * w.at(co, (ci * s.k + ky) * s.k + kx) as f64;
                        }
                    }
                }
                out[(oy * ow + ox) * cout + co] = acc;
            }
        }
    }
    out
}

#[test]
fn conv2d_matches_direct_convolution() {
    let mut rng = Rng(1);
    // (h, w, cin, cout, k, stride, pad): 3x3 same, 3x3 stride 2, 1x1, patch-embed-like, odd.
    let cases = [
        (5, 7, 3, 5, 3, 1, 1),
        (7, 5, 8, 16, 3, 2, 1),
        (6, 9, 8, 5, 3, 2, 1),
        (5, 7, 8, 16, 1, 1, 0),
        (28, 42, 3, 16, 14, 14, 0),
        (9, 11, 3, 5, 4, 3, 2),
        (3, 3, 5, 4, 3, 1, 1),
        // Tap-major im2col with K = 864 > KC = 512: a packed block starts inside a tap's run.
        (6, 5, 96, 40, 3, 1, 1),
        (7, 6, 96, 33, 3, 2, 1),
    ];
    for &(h, w, cin, cout, k, stride, pad) in &cases {
        let s = ConvShape {
            h,
            w,
            cin,
            k,
            stride,
            pad,
        };
        let x = rng.vec(h * w * cin, 1.0);
        let (oh, ow) = s.out_hw();
        for kind in 0..3 {
            let wt = W::new(&mut rng, cout, cin * k * k, kind);
            let bias = rng.vec(cout, 1.0);
            for b in [None, Some(&bias[..])] {
                let lin = Linear::new(wt.matrix(cout, cin * k * k, false), b);
                let want = conv_ref(&x, s, &lin.w, b);
                for par in pars() {
                    let mut out = vec![f32::NAN; oh * ow * cout];
                    let mut scratch = vec![0.0; gemm_scratch_len(par.threads())];
                    conv2d(par.as_ref(), &x, s, &lin, &mut out, &mut scratch).unwrap();
                    close(&out, &want, 1e-5, &format!("conv {h}x{w} cin {cin} cout {cout} k {k} s {stride} p {pad} kind {kind}"));
                }
            }
        }
    }
}

#[test]
fn conv2d_rejects_bad_shapes() {
    let x = vec![0.0; 5 * 5 * 3];
    let w = vec![0.0f32; 4 * 3 * 9];
    let lin = Linear::new(
        Matrix {
            data: WeightData::F32(&w),
            rows: 4,
            cols: 27,
            k_major: false,
        },
        None,
    );
    let mut out = vec![0.0; 5 * 5 * 4];
    let mut scratch = vec![0.0; gemm_scratch_len(1)];
    let par = ivggt_core::Sequential;
    let ok = ConvShape {
        h: 5,
        w: 5,
        cin: 3,
        k: 3,
        stride: 1,
        pad: 1,
    };
    conv2d(&par, &x, ok, &lin, &mut out, &mut scratch).unwrap();
    assert!(conv2d(&par, &x[..74], ok, &lin, &mut out, &mut scratch).is_err());
    assert!(conv2d(
        &par,
        &x,
        ConvShape { cin: 2, ..ok },
        &lin,
        &mut out,
        &mut scratch
    )
    .is_err());
    assert!(conv2d(
        &par,
        &x,
        ConvShape { stride: 0, ..ok },
        &lin,
        &mut out,
        &mut scratch
    )
    .is_err());
    assert!(conv2d(
        &par,
        &x,
        ConvShape { h: 1, pad: 0, ..ok },
        &lin,
        &mut out,
        &mut scratch
    )
    .is_err());
    assert!(conv2d(&par, &x, ok, &lin, &mut out[..99], &mut scratch).is_err());
}

#[test]
fn conv_transpose_matches_direct_scatter() {
    let mut rng = Rng(2);
    for &(h, w, cin, cout, k) in &[(3, 5, 8, 5, 2), (2, 3, 3, 16, 4), (1, 1, 5, 3, 2)] {
        let x = rng.vec(h * w * cin, 1.0);
        let n = cout * k * k;
        for kind in 0..2 {
            // torch layout [cin][cout][k][k], i.e. a k-major [cout*k*k, cin] matrix.
            let wt = W::new(&mut rng, cin, n, kind);
            let m = wt.matrix(n, cin, true);
            let bias = rng.vec(cout, 1.0);
            for b in [None, Some(&bias[..])] {
                let lin = Linear::new(m, b);
                let ow = w * k;
                let mut want = vec![0.0f64; h * k * ow * cout];
                for iy in 0..h {
                    for ix in 0..w {
                        for co in 0..cout {
                            for a in 0..k {
                                for bb in 0..k {
                                    let mut acc = b.map_or(0.0, |b| b[co] as f64);
                                    for ci in 0..cin {
                                        acc += x[(iy * w + ix) * cin + ci] as f64
                                            * m.at((co * k + a) * k + bb, ci) as f64;
                                    }
                                    want[((iy * k + a) * ow + ix * k + bb) * cout + co] = acc;
                                }
                            }
                        }
                    }
                }
                for par in pars() {
                    let mut out = vec![f32::NAN; want.len()];
                    let mut scratch =
                        vec![0.0; conv_transpose_scratch_len(par.threads(), h, w, cout, k)];
                    conv_transpose(par.as_ref(), &x, h, w, &lin, k, &mut out, &mut scratch)
                        .unwrap();
                    close(
                        &out,
                        &want,
                        1e-5,
                        &format!("convT {h}x{w} cin {cin} cout {cout} k {k} kind {kind}"),
                    );
                }
            }
        }
    }
}

// ---------------------------------------------------------------- resizes

#[test]
fn bilinear_hand_computed() {
    // 2 -> 3 along x: ratio 1/2, the middle sample is the mean.
    let mut out = vec![0.0; 3];
    bilinear_align_corners(&[1.0, 4.0], 1, 2, 1, &mut out, 1, 3);
    assert_eq!(out, [1.0, 2.5, 4.0]);
    // 3 -> 2: corners only.
    let mut out = vec![0.0; 2];
    bilinear_align_corners(&[1.0, 9.0, 4.0], 1, 3, 1, &mut out, 1, 2);
    assert_eq!(out, [1.0, 4.0]);
    // 2x2 -> 3x3, two channels.
    let x = [0.0, 10.0, 1.0, 20.0, 2.0, 30.0, 3.0, 40.0];
    let mut out = vec![0.0; 18];
    bilinear_align_corners(&x, 2, 2, 2, &mut out, 3, 3);
    let want = [
        0.0, 10.0, 0.5, 15.0, 1.0, 20.0, 1.0, 20.0, 1.5, 25.0, 2.0, 30.0, 2.0, 30.0, 2.5, 35.0,
        3.0, 40.0,
    ];
    assert_eq!(out, want);
    // 4 -> 7: ratio 1/2 as well; 5 -> 3: ratio 2.
    let mut out = vec![0.0; 7];
    bilinear_align_corners(&[0.0, 2.0, 4.0, 10.0], 1, 4, 1, &mut out, 1, 7);
    assert_eq!(out, [0.0, 1.0, 2.0, 3.0, 4.0, 7.0, 10.0]);
    // A single output samples the first pixel (torch: ratio 0).
    let mut out = vec![0.0; 1];
    bilinear_align_corners(&[5.0, 6.0, 7.0], 1, 3, 1, &mut out, 1, 1);
    assert_eq!(out, [5.0]);
    // Identity is an exact copy.
    let mut rng = Rng(3);
    let x = rng.vec(5 * 7 * 3, 1.0);
    let mut out = vec![0.0; x.len()];
    bilinear_align_corners(&x, 5, 7, 3, &mut out, 5, 7);
    assert_eq!(out, x);
}

#[test]
fn bilinear_split_over_threads_is_bit_identical() {
    let mut rng = Rng(7);
    // 40 x 60 x 16 outputs: over the threshold where rows are split between tasks.
    let (h, w, c, oh, ow) = (9, 13, 16, 40, 60);
    let x = rng.vec(h * w * c, 1.0);
    let mut want = vec![0.0; oh * ow * c];
    try_bilinear_align_corners(&x, h, w, c, &mut want, oh, ow).unwrap();
    for par in pars() {
        let mut got = vec![f32::NAN; oh * ow * c];
        ivggt_core::kernels::resize::try_bilinear_align_corners_par(par.as_ref(), &x, h, w, c, &mut got, oh, ow).unwrap();
        assert!(got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()), "threads {}", par.threads());
        assert!(ivggt_core::kernels::resize::try_bilinear_align_corners_par(par.as_ref(), &x[..10], h, w, c, &mut got, oh, ow).is_err());
    }
}

#[test]
fn bilinear_properties_and_errors() {
    // A linear ramp stays linear and a constant stays constant, for up- and downscaling.
    for &(h, w, oh, ow) in &[
        (5, 7, 9, 13),
        (9, 13, 5, 7),
        (7, 4, 28, 16),
        (37, 28, 74, 56),
        (2, 3, 1, 5),
    ] {
        let c = 2;
        let mut x = vec![0.0f32; h * w * c];
        for y in 0..h {
            for xx in 0..w {
                x[(y * w + xx) * c] = 3.0 + 2.0 * y as f32 - 0.5 * xx as f32;
                x[(y * w + xx) * c + 1] = -1.25;
            }
        }
        let mut out = vec![0.0; oh * ow * c];
        bilinear_align_corners(&x, h, w, c, &mut out, oh, ow);
        let ry = if oh > 1 {
            (h - 1) as f64 / (oh - 1) as f64
        } else {
            0.0
        };
        let rx = if ow > 1 {
            (w - 1) as f64 / (ow - 1) as f64
        } else {
            0.0
        };
        for oy in 0..oh {
            for ox in 0..ow {
                let want = 3.0 + 2.0 * oy as f64 * ry - 0.5 * ox as f64 * rx;
                let got = out[(oy * ow + ox) * c];
                assert!(
                    (got as f64 - want).abs() < 1e-4,
                    "{h}x{w}->{oh}x{ow} at {oy},{ox}: {got} vs {want}"
                );
                assert_eq!(out[(oy * ow + ox) * c + 1], -1.25);
            }
        }
    }
    let mut out = vec![0.0; 4];
    assert!(try_bilinear_align_corners(&[1.0; 3], 2, 2, 1, &mut out, 2, 2).is_err());
    assert!(try_bilinear_align_corners(&[1.0; 4], 2, 2, 1, &mut out[..3], 2, 2).is_err());
    assert!(try_bilinear_align_corners(&[1.0; 4], 0, 2, 1, &mut out, 2, 2).is_err());
    assert!(try_bilinear_align_corners(&[1.0; 4], 2, 2, 1, &mut out, 0, 2).is_err());
    // The infallible form leaves the output alone on bad shapes instead of panicking.
    bilinear_align_corners(&[1.0; 3], 2, 2, 1, &mut out, 2, 2);
    assert_eq!(out, [0.0; 4]);
}

/// Resamples one row `x` to `n` samples with `taps`.
fn taps_row(x: &[f64], n: usize) -> Vec<f64> {
    let mut w = [0.0f64; MAX_TAPS];
    (0..n)
        .map(|i| {
            let (x0, k) = aa_bicubic_taps(x.len(), n, i, &mut w);
            (0..k).map(|j| w[j] * x[x0 + j]).sum()
        })
        .collect()
}

#[test]
fn bicubic_hand_computed() {
    // Keys' cubic (a = -0.5): f(1/6) = 15/16, f(1/2) = 9/16, f(7/6) = -25/432.
    // 2 -> 3 (upscale, support 2): output 0 sits at 1/3, taps 0 and 1 at distances 1/6 and 7/6,
    // weights (405, -25)/380; output 1 sits half-way: (1/2, 1/2).
    let x = [0.0f32, 1.0];
    let mut out = vec![0.0; 3];
    let mut tmp = vec![0.0; bicubic_aa_scratch_len(1, 3, 1)];
    resize_bicubic_aa(&x, 1, 2, 1, &mut out, 1, 3, &mut tmp);
    close(
        &out,
        &[-25.0 / 380.0, 0.5, 1.0 + 25.0 / 380.0],
        1e-6,
        "bicubic 2->3",
    );
    // 3 -> 2 (downscale 1.5, support 3): output 0 at 0.75, taps 0..3 at scaled distances
    // 1/6, 1/2, 7/6: weights (405, 243, -25)/623.
    let x = [0.0f32, 1.0, 2.0];
    let mut out = vec![0.0; 2];
    let mut tmp = vec![0.0; bicubic_aa_scratch_len(1, 2, 1)];
    resize_bicubic_aa(&x, 1, 3, 1, &mut out, 1, 2, &mut tmp);
    close(
        &out,
        &[193.0 / 623.0, 2.0 - 193.0 / 623.0],
        1e-6,
        "bicubic 3->2",
    );
    // The same along the height (the second pass), two channels.
    let x = [0.0f32, 5.0, 1.0, 5.0, 2.0, 5.0];
    let mut out = vec![0.0; 4];
    let mut tmp = vec![0.0; bicubic_aa_scratch_len(3, 1, 2)];
    resize_bicubic_aa(&x, 3, 1, 2, &mut out, 2, 1, &mut tmp);
    close(
        &out,
        &[193.0 / 623.0, 5.0, 2.0 - 193.0 / 623.0, 5.0],
        1e-6,
        "bicubic 3->2 vertical",
    );
    // f64 (PIL) taps give the same values.
    let r = taps_row(&[0.0, 1.0], 3);
    assert!((r[0] + 25.0 / 380.0).abs() < 1e-12 && (r[1] - 0.5).abs() < 1e-12);
    let r = taps_row(&[0.0, 1.0, 2.0], 2);
    assert!((r[0] - 193.0 / 623.0).abs() < 1e-12);
}

#[test]
fn bicubic_against_separable_reference_and_properties() {
    let mut rng = Rng(4);
    for &(h, w, oh, ow) in &[
        (7, 7, 4, 4),
        (7, 7, 9, 9),
        (7, 9, 4, 13),
        (37, 37, 28, 37),
        (37, 37, 37, 28),
        (5, 5, 5, 5),
        (40, 3, 2, 1),
    ] {
        let c = 3;
        let x = rng.vec(h * w * c, 1.0);
        let mut out = vec![f32::NAN; oh * ow * c];
        let mut tmp = vec![f32::NAN; bicubic_aa_scratch_len(h, ow, c)];
        resize_bicubic_aa(&x, h, w, c, &mut out, oh, ow, &mut tmp);
        // Reference: width pass then height pass with the f64 taps.
        let mut mid = vec![0.0f64; h * ow * c];
        for y in 0..h {
            for ch in 0..c {
                let row: Vec<f64> = (0..w).map(|xx| x[(y * w + xx) * c + ch] as f64).collect();
                for (ox, v) in taps_row(&row, ow).into_iter().enumerate() {
                    mid[(y * ow + ox) * c + ch] = v;
                }
            }
        }
        let mut want = vec![0.0f64; oh * ow * c];
        for ox in 0..ow {
            for ch in 0..c {
                let col: Vec<f64> = (0..h).map(|y| mid[(y * ow + ox) * c + ch]).collect();
                for (oy, v) in taps_row(&col, oh).into_iter().enumerate() {
                    want[(oy * ow + ox) * c + ch] = v;
                }
            }
        }
        // torch rounds the scale and tap centres to f32 (centres up to ~37 carry ~2e-6 of
        // error), so it, and this kernel, differ from the f64 taps by a few 1e-6.
        close(&out, &want, 1e-5, &format!("bicubic {h}x{w}->{oh}x{ow}"));
        if (h, w) == (oh, ow) {
            assert_eq!(out, x, "identity must be exact");
        }
        // Constant maps stay constant.
        let k = vec![0.75f32; h * w * c];
        resize_bicubic_aa(&k, h, w, c, &mut out, oh, ow, &mut tmp);
        assert!(
            out.iter().all(|v| (v - 0.75).abs() < 1e-6),
            "constant {h}x{w}->{oh}x{ow}"
        );
    }
    let mut out = vec![0.0; 4];
    let mut tmp = vec![0.0; 1];
    assert!(try_resize_bicubic_aa(&[1.0; 9], 3, 3, 1, &mut out, 2, 2, &mut tmp).is_err());
    assert!(try_resize_bicubic_aa(&[1.0; 8], 3, 3, 1, &mut out, 2, 2, &mut [0.0; 6]).is_err());
    assert!(try_resize_bicubic_aa(&[1.0; 9], 3, 3, 1, &mut out, 2, 2, &mut [0.0; 6]).is_ok());
}

#[test]
fn bicubic_taps_are_normalised_and_clipped() {
    let mut w64 = [0.0f64; MAX_TAPS];
    let mut w32 = [0.0f32; MAX_TAPS];
    for &(i_n, o_n) in &[
        (2, 3),
        (3, 2),
        (7, 4),
        (7, 9),
        (37, 28),
        (518, 37),
        (1000, 63),
        (5, 5),
        (1, 4),
        (4, 1),
    ] {
        for i in 0..o_n {
            let (x0, n) = aa_bicubic_taps(i_n, o_n, i, &mut w64);
            let (y0, m) = aa_bicubic_taps_f32(i_n, o_n, i, &mut w32);
            assert!(n >= 1 && x0 + n <= i_n, "{i_n}->{o_n} #{i}: taps {x0}+{n}");
            assert_eq!(
                (x0, n),
                (y0, m),
                "{i_n}->{o_n} #{i}: f32 and f64 tap ranges differ"
            );
            let s: f64 = w64[..n].iter().sum();
            assert!((s - 1.0).abs() < 1e-12, "{i_n}->{o_n} #{i}: f64 sum {s}");
            let s: f32 = w32[..m].iter().sum();
            assert!((s - 1.0).abs() < 1e-5, "{i_n}->{o_n} #{i}: f32 sum {s}");
            for j in 0..n {
                assert!(
                    (w64[j] - w32[j] as f64).abs() < 1e-5,
                    "{i_n}->{o_n} #{i} tap {j}"
                );
            }
        }
    }
}

// ---------------------------------------------------------------- norm, activations, rope

#[test]
fn layer_norm_matches_reference() {
    let mut rng = Rng(5);
    for &(rows, dim) in &[(3, 1), (4, 7), (5, 64), (2, 1027)] {
        // A large mean tests the two-pass variance.
        let x: Vec<f32> = rng
            .vec(rows * dim, 2.0)
            .into_iter()
            .map(|v| v + 30.0)
            .collect();
        let w = rng.vec(dim, 1.0);
        let b = rng.vec(dim, 1.0);
        for (wt, bs) in [
            (Some(&w[..]), Some(&b[..])),
            (None, None),
            (Some(&w[..]), None),
            (None, Some(&b[..])),
        ] {
            let n = Norm {
                weight: wt,
                bias: bs,
                eps: 1e-6,
                dim,
            };
            let mut want = vec![0.0f64; rows * dim];
            for r in 0..rows {
                let row = &x[r * dim..(r + 1) * dim];
                let mean = row.iter().map(|v| *v as f64).sum::<f64>() / dim as f64;
                let var = row.iter().map(|v| (*v as f64 - mean).powi(2)).sum::<f64>() / dim as f64;
                for i in 0..dim {
                    let y = (row[i] as f64 - mean) / (var + 1e-6).sqrt();
                    want[r * dim + i] =
                        y * wt.map_or(1.0, |w| w[i] as f64) + bs.map_or(0.0, |b| b[i] as f64);
                }
            }
            let mut a = x.clone();
            norm::layer_norm(&mut a, &n);
            let mut o = vec![0.0; x.len()];
            norm::layer_norm_into(&x, &mut o, &n);
            // Inputs carry ~30 * 2^-24 of rounding relative to their spread of 2.
            close(&a, &want, 2e-5, &format!("layer_norm {rows}x{dim}"));
            assert_eq!(a, o);
        }
    }
    let w = [1.0f32; 3];
    let n = Norm {
        weight: Some(&w),
        bias: None,
        eps: 1e-5,
        dim: 4,
    };
    assert!(norm::try_layer_norm(&mut [0.0; 8], &n).is_err());
    let n = Norm {
        weight: None,
        bias: None,
        eps: 1e-5,
        dim: 0,
    };
    assert!(norm::try_layer_norm(&mut [0.0; 8], &n).is_err());
    norm::layer_norm(&mut [0.0; 8], &n); // no panic
    let n = Norm {
        weight: None,
        bias: None,
        eps: 1e-5,
        dim: 3,
    };
    assert!(norm::try_layer_norm(&mut [0.0; 8], &n).is_err());
    assert!(norm::try_layer_norm_into(&[0.0; 6], &mut [0.0; 5], &n).is_err());
}

/// erf to ~1e-16 by its Taylor series (|x| < 3) or the continued fraction of erfc.
fn erf64(x: f64) -> f64 {
    let a = x.abs();
    let r = if a < 3.0 {
        let (mut term, mut sum, mut n) = (a, a, 0.0);
        loop {
            n += 1.0;
            term *= -a * a / n;
            let t = term / (2.0 * n + 1.0);
            sum += t;
            if t.abs() <= 1e-17 * sum.abs() || n > 200.0 {
                break;
            }
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    } else {
        // Lentz-free backward evaluation of erfc's continued fraction.
        let mut f = 0.0;
        for k in (1..60).rev() {
            f = (k as f64 / 2.0) / (a + f);
        }
        1.0 - (-a * a).exp() / std::f64::consts::PI.sqrt() / (a + f)
    };
    r.copysign(x)
}

#[test]
fn activations_match_reference() {
    let mut rng = Rng(6);
    let mut x = rng.vec(1001, 6.0);
    x.extend([
        0.0, -0.0, 1e-8, -1e-8, 10.0, -10.0, 30.0, -30.0, 88.0, -88.0,
    ]);
    let mut gs = vec![x.clone()];
    act::gelu(&mut gs[0]);
    for isa in Isa::ALL {
        let mut g = x.clone();
        act::gelu_isa(isa, &mut g);
        gs.push(g);
    }
    for (v, got) in gs.iter().flat_map(|g| x.iter().zip(g)) {
        let v64 = *v as f64;
        let want = 0.5 * v64 * (1.0 + erf64(v64 / 2f64.sqrt()));
        // torch's formula cancels for large negative x: allow f32 ulps of |x|.
        assert!(
            (*got as f64 - want).abs() <= 1e-6 * want.abs() + 1e-7 * v64.abs(),
            "gelu({v}) = {got}, want {want}"
        );
    }
    let mut s = x.clone();
    act::silu(&mut s);
    for (v, got) in x.iter().zip(&s) {
        let want = *v as f64 / (1.0 + (-*v as f64).exp());
        assert!(
            (*got as f64 - want).abs() <= 1e-6 * want.abs() + 1e-37,
            "silu({v}) = {got}, want {want}"
        );
    }
    let mut r = x.clone();
    act::relu(&mut r);
    for (v, got) in x.iter().zip(&r) {
        assert_eq!(*got, v.max(0.0));
    }
    for n in [1usize, 7, 64, 1037] {
        let mut x = rng.vec(n, 20.0);
        let m = x.iter().fold(f64::NEG_INFINITY, |m, v| m.max(*v as f64));
        let e: Vec<f64> = x.iter().map(|v| (*v as f64 - m).exp()).collect();
        let sum: f64 = e.iter().sum();
        let want: Vec<f64> = e.iter().map(|v| v / sum).collect();
        act::softmax(&mut x);
        for (g, w) in x.iter().zip(&want) {
            assert!(
                (*g as f64 - w).abs() <= 1e-5 * w + 1e-9,
                "softmax n {n}: {g} vs {w}"
            );
        }
    }
}

#[test]
fn rope_2d_matches_reference() {
    let mut rng = Rng(7);
    let base = 100.0f32;
    for &(heads, d, tokens, gap) in &[(2, 8, 5, 0), (3, 64, 17, 5), (1, 128, 9, 0), (2, 4, 3, 1)] {
        let max_pos = 11;
        let mut table = vec![f32::NAN; rope::rope_table_len(d, max_pos)];
        rope::rope_table(base, d, max_pos, &mut table);
        let stride = heads * d + gap;
        let x = rng.vec((tokens - 1) * stride + heads * d, 1.0);
        let pos = |t: usize| ((t * 5) % (max_pos + 1), (t * 7 + 3) % (max_pos + 1));
        let mut got = x.clone();
        rope::apply_rope_2d(&mut got, tokens, stride, heads, d, &table, &pos);
        // Upstream: each half of a head is x*cos + rotate_half(x)*sin, with the half's angles
        // p * base^(-2j/(d/2)) repeated twice; the first half uses the row, the second the column.
        let half = d / 2;
        let mut want = x.iter().map(|v| *v as f64).collect::<Vec<_>>();
        for t in 0..tokens {
            let (py, px) = pos(t);
            for h in 0..heads {
                for (part, p) in [(0, py), (half, px)] {
                    let o = t * stride + h * d + part;
                    let seg: Vec<f64> = (0..half).map(|i| x[o + i] as f64).collect();
                    for i in 0..half {
                        let j = i % (half / 2);
                        let ang = p as f64 * (base as f64).powf(-((2 * j) as f64) / half as f64);
                        let rot = if i < half / 2 {
                            -seg[i + half / 2]
                        } else {
                            seg[i - half / 2]
                        };
                        want[o + i] = seg[i] * ang.cos() + rot * ang.sin();
                    }
                }
            }
        }
        close(&got, &want, 1e-5, &format!("rope heads {heads} d {d}"));
        // Every instruction set's build gives the portable one's values, bit for bit.
        for isa in Isa::ALL {
            let mut other = x.clone();
            rope::try_apply_rope_2d_isa(isa, &mut other, tokens, stride, heads, d, &table, &pos).unwrap();
            let same = other.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "rope {isa:?} heads {heads} d {d} differs from the default build");
        }
        // Gaps between rows are untouched.
        for t in 0..tokens - 1 {
            for g in heads * d..stride {
                assert_eq!(got[t * stride + g], x[t * stride + g]);
            }
        }
        let far = |_t: usize| (max_pos + 1, 0);
        assert!(
            rope::try_apply_rope_2d(&mut got.clone(), tokens, stride, heads, d, &table, &far)
                .is_err()
        );
        assert!(rope::try_apply_rope_2d(
            &mut got[..x.len() - 1],
            tokens,
            stride,
            heads,
            d,
            &table,
            &pos
        )
        .is_err());
    }
    assert!(rope::try_rope_table(100.0, 64, 3, &mut [0.0; 127]).is_err());
    assert!(rope::try_rope_table(100.0, 6, 3, &mut [0.0; 100]).is_err());
}
