//! Winograd F(2×2, 3×3) (`kernels::winograd`) against the exact convolution, within the bound
//! its arithmetic gives: every output is a sum of `n` rounded operations deep (weight
//! transform 2 + 2, input transform 1 + 1, the GEMM's `cin` FMAs and one add per K block of
//! its, output transform 2 + 2, the bias 1), so `|ŷ − y| ≤ γ_n · E`, where `E` is the same
//! computation on magnitudes: `|A|ᵀ [(|G| |g| |G|ᵀ) ⊙ (|B|ᵀ |d| |B|)] |A| + |b|`. The
//! reference and `E` are computed in f64. Ragged maps (odd sizes: clipped tiles), padding 0,
//! 1 and 2, channel counts not multiples of 16 or of the transforms' 64-channel chunks, the
//! input ReLU, blocks of a few tiles (a short `work`), 1 and 2 threads; f32 weights and int8
//! ones computing in f32. Also the DPT's call site (`conv2d_staged` with an unpacked layer and
//! a stage that holds the work) and the errors.

use ivggt_core::kernels::conv::{conv2d_staged, ConvShape};
use ivggt_core::kernels::gemm::gemm_scratch_len;
use ivggt_core::kernels::winograd::{conv2d, work_len};
use ivggt_core::model::packing::quantise_per_output;
use ivggt_core::weights::{Linear, Matrix, WeightData};
use ivggt_core::{Parallel, Sequential};
use ivggt_suite::rng::Rng;
use ivggt_suite::threads::OsThreads;

/// The exact convolution (f64) and the bound's `E` per output.
fn reference(x: &[f32], s: ConvShape, w: &[f32], b: &[f32], cout: usize, relu: bool) -> (Vec<f64>, Vec<f64>) {
    let (oh, ow) = s.out_hw();
    let cin = s.cin;
    let xr = |p: usize, c: usize| -> f64 {
        let v = x[p * cin + c] as f64;
        if relu {
            v.max(0.0)
        } else {
            v
        }
    };
    let mut y = vec![0f64; oh * ow * cout];
    for oy in 0..oh {
        for ox in 0..ow {
            for co in 0..cout {
                let mut acc = b[co] as f64;
                for ky in 0..3 {
                    for kx in 0..3 {
                        let (iy, ix) = (oy + ky, ox + kx);
                        if iy < s.pad || iy - s.pad >= s.h || ix < s.pad || ix - s.pad >= s.w {
                            continue;
                        }
                        let p = (iy - s.pad) * s.w + ix - s.pad;
                        for ci in 0..cin {
                            acc += w[co * cin * 9 + ci * 9 + ky * 3 + kx] as f64 * xr(p, ci);
                        }
                    }
                }
                y[(oy * ow + ox) * cout + co] = acc;
            }
        }
    }
    // E: the transforms on magnitudes. |G| has rows [1,0,0],[½,½,½],[½,½,½],[0,0,1]; |B|ᵀ rows
    // pick patch rows {0,2},{1,2},{1,2},{1,3}; |A|ᵀ rows {0,1,2},{1,2,3}.
    let gabs = [[1.0, 0.0, 0.0], [0.5, 0.5, 0.5], [0.5, 0.5, 0.5], [0.0, 0.0, 1.0]];
    let babs = [[1.0, 0.0, 1.0, 0.0], [0.0, 1.0, 1.0, 0.0], [0.0, 1.0, 1.0, 0.0], [0.0, 1.0, 0.0, 1.0]];
    let aabs = [[1.0, 1.0, 1.0, 0.0], [0.0, 1.0, 1.0, 1.0]];
    let mut u = vec![[0f64; 16]; cout * cin];
    for co in 0..cout {
        for ci in 0..cin {
            for i in 0..4 {
                for j in 0..4 {
                    let mut a = 0.0;
                    for ky in 0..3 {
                        for kx in 0..3 {
                            a += gabs[i][ky] * (w[co * cin * 9 + ci * 9 + ky * 3 + kx] as f64).abs() * gabs[j][kx];
                        }
                    }
                    u[co * cin + ci][4 * i + j] = a;
                }
            }
        }
    }
    let mut e = vec![0f64; oh * ow * cout];
    for ty in 0..oh.div_ceil(2) {
        for tx in 0..ow.div_ceil(2) {
            let mut v = vec![[0f64; 16]; cin];
            for (ci, vc) in v.iter_mut().enumerate() {
                for i in 0..4 {
                    for j in 0..4 {
                        let mut a = 0.0;
                        for p in 0..4 {
                            for q in 0..4 {
                                let (iy, ix) = (2 * ty + p, 2 * tx + q);
                                if iy < s.pad || iy - s.pad >= s.h || ix < s.pad || ix - s.pad >= s.w {
                                    continue;
                                }
                                a += babs[i][p] * xr((iy - s.pad) * s.w + ix - s.pad, ci).abs() * babs[j][q];
                            }
                        }
                        vc[4 * i + j] = a;
                    }
                }
            }
            for co in 0..cout {
                let mut m = [0f64; 16];
                for (ci, vc) in v.iter().enumerate() {
                    for (mx, (uv, vv)) in m.iter_mut().zip(u[co * cin + ci].iter().zip(vc)) {
                        *mx += uv * vv;
                    }
                }
                for a in 0..2 {
                    for bb in 0..2 {
                        let (oy, ox) = (2 * ty + a, 2 * tx + bb);
                        if oy >= oh || ox >= ow {
                            continue;
                        }
                        let mut t = (b[co] as f64).abs();
                        for i in 0..4 {
                            for j in 0..4 {
                                t += aabs[a][i] * m[4 * i + j] * aabs[bb][j];
                            }
                        }
                        e[(oy * ow + ox) * cout + co] = t;
                    }
                }
            }
        }
    }
    (y, e)
}

/// γ_n = n·u / (1 − n·u), u = 2⁻²⁴, for the depth of the Winograd sum over `cin` channels.
fn gamma(cin: usize) -> f64 {
    let n = (4 + 2 + cin + cin.div_ceil(512) + 4 + 1) as f64;
    let u = f64::powi(2.0, -24);
    n * u / (1.0 - n * u)
}

#[test]
fn winograd_is_the_convolution_within_its_rounding_bound() {
    let mut rng = Rng(0x3b7);
    // (h, w, cin, cout, pad)
    for &(h, w, cin, cout, pad) in &[(7, 9, 5, 3, 1), (8, 8, 17, 33, 1), (5, 11, 70, 20, 1), (9, 6, 13, 7, 0), (6, 5, 3, 19, 2), (1, 1, 8, 4, 1), (12, 13, 130, 66, 1)] {
        let s = ConvShape { h, w, cin, k: 3, stride: 1, pad };
        let (oh, ow) = s.out_hw();
        let x = rng.vec(h * w * cin, 1.0);
        let wv = rng.vec(cout * cin * 9, 0.5);
        let b = rng.vec(cout, 0.2);
        let (q, scale, wdq) = int8_weights(&wv, cout, cin * 9);
        let tiles = oh.div_ceil(2) * ow.div_ceil(2);
        // f32 weights, and int8 ones computing in f32 (against their dequantised values).
        for (wref, data) in [(&wv, WeightData::F32(&wv)), (&wdq, WeightData::I8 { q: &q, scale: &scale })] {
            let lin = Linear::new(Matrix { data, rows: cout, cols: cin * 9, k_major: false }, Some(&b));
            for relu in [false, true] {
                let (want, e) = reference(&x, s, wref, &b, cout, relu);
                let g = gamma(cin);
                // Blocks of 1 tile, of 3 (ragged last block), and all tiles in one.
                for block in [1, 3, tiles] {
                    for par in [&Sequential as &dyn Parallel, &OsThreads(2)] {
                        let mut work = vec![f32::NAN; work_len(cin, cout, block)];
                        let mut gemm = vec![0f32; gemm_scratch_len(par.threads())];
                        let mut got = vec![f32::NAN; oh * ow * cout];
                        conv2d(par, &x, s, &lin, relu, &mut got, &mut work, &mut gemm).unwrap();
                        let dtype = lin.w.dtype();
                        for (i, ((gv, r), ev)) in got.iter().zip(&want).zip(&e).enumerate() {
                            let err = (*gv as f64 - r).abs();
                            assert!(err <= g * ev, "{dtype:?} {h}x{w} {cin}->{cout} pad {pad} relu {relu} block {block} at {i}: {gv} vs {r} (err {err:e}, bound {:e})", g * ev);
                        }
                    }
                }
            }
        }
    }
}

/// `w` (`n × k`) quantised per output as an int8 file stores it, and its dequantised values
/// (`q · scale` in f32, as the weights are read when they compute in f32).
fn int8_weights(w: &[f32], n: usize, k: usize) -> (Vec<i8>, Vec<f32>, Vec<f32>) {
    let (mut q, mut scale) = (vec![0i8; n * k], vec![0f32; n]);
    quantise_per_output(&Matrix { data: WeightData::F32(w), rows: n, cols: k, k_major: false }, &mut q, &mut scale);
    let dq = q.iter().enumerate().map(|(i, &v)| v as f32 * scale[i / k]).collect();
    (q, scale, dq)
}

/// The DPT's call site: an f32 layer (or an int8 one computing in f32) with channels enough (128 → 128: cin·cout ≥ 64·(cin +
/// cout)) whose stage holds the work runs Winograd (within the bound); with a stage one short,
/// or too few channels (64 → 32) whatever the stage, the direct convolution (bit for bit
/// `conv2d`).
#[test]
fn staged_f32_convolutions_run_winograd_when_the_stage_holds_it() {
    use ivggt_core::kernels::conv::{conv2d as direct_conv, conv2d_relu_in};
    let mut rng = Rng(0x77);
    let par = OsThreads(2);
    let mut gemm = vec![0f32; gemm_scratch_len(2)];
    for (h, w, cin, cout, winograd) in [(9, 11, 128, 128, true), (9, 11, 64, 32, false)] {
        let s = ConvShape { h, w, cin, k: 3, stride: 1, pad: 1 };
        let (oh, ow) = s.out_hw();
        let x = rng.vec(h * w * cin, 1.0);
        let wv = rng.vec(cout * cin * 9, 0.5);
        let b = rng.vec(cout, 0.2);
        let (q, scale, wdq) = int8_weights(&wv, cout, cin * 9);
        for (wref, data) in [(&wv, WeightData::F32(&wv)), (&wdq, WeightData::I8 { q: &q, scale: &scale })] {
            let lin = Linear::new(Matrix { data, rows: cout, cols: cin * 9, k_major: false }, Some(&b));
            let dtype = lin.w.dtype();
            for relu in [false, true] {
                let (want, e) = reference(&x, s, wref, &b, cout, relu);
                let mut direct = vec![0f32; oh * ow * cout];
                if relu {
                    conv2d_relu_in(&par, &x, s, &lin, &mut direct, &mut gemm).unwrap();
                } else {
                    direct_conv(&par, &x, s, &lin, &mut direct, &mut gemm).unwrap();
                }
                // 64 tiles: the call site's smallest block.
                let need = work_len(cin, cout, 64);
                for (stage_len, wino) in [(need, winograd), (need - 1, false)] {
                    let mut stage = vec![f32::NAN; stage_len];
                    let mut got = vec![f32::NAN; oh * ow * cout];
                    conv2d_staged(&par, &x, s, &lin, &mut got, &mut gemm, &mut stage, relu).unwrap();
                    let same = got.iter().zip(&direct).all(|(a, b)| a.to_bits() == b.to_bits());
                    assert_eq!(same, !wino, "{dtype:?} {cin}->{cout} relu {relu} stage {stage_len}: Winograd expected {wino}");
                    for (i, ((gv, r), ev)) in got.iter().zip(&want).zip(&e).enumerate().filter(|_| wino) {
                        assert!((*gv as f64 - r).abs() <= gamma(cin) * ev, "staged {dtype:?} {cin}->{cout} relu {relu} at {i}: {gv} vs {r}");
                    }
                }
            }
        }
    }
}

#[test]
fn winograd_errors_name_the_problem() {
    let wv = vec![0f32; 4 * 3 * 9];
    let lin = Linear::new(Matrix { data: WeightData::F32(&wv), rows: 4, cols: 27, k_major: false }, None);
    let s = ConvShape { h: 4, w: 4, cin: 3, k: 3, stride: 1, pad: 1 };
    let x = vec![0f32; 48];
    let mut gemm = vec![0f32; gemm_scratch_len(1)];
    let mut out = vec![0f32; 64];
    let e = conv2d(&Sequential, &x, s, &lin, false, &mut out, &mut vec![0f32; work_len(3, 4, 1) - 1], &mut gemm).unwrap_err();
    assert_eq!(e.to_string(), format!("winograd work too small: needs {}, got {}", work_len(3, 4, 1), work_len(3, 4, 1) - 1));
    let mut work = vec![0f32; work_len(3, 4, 1)];
    let e = conv2d(&Sequential, &x, s, &lin, false, &mut out[..63], &mut work, &mut gemm).unwrap_err();
    assert_eq!(e.to_string(), "winograd output too small: needs 64, got 63");
    let e = conv2d(&Sequential, &x, ConvShape { stride: 2, ..s }, &lin, false, &mut out, &mut work, &mut gemm).unwrap_err();
    assert_eq!(e.to_string(), "bad input: winograd: not a stride-1 3x3 f32 convolution of this input");
    let e = conv2d(&Sequential, &x[..47], s, &lin, false, &mut out, &mut work, &mut gemm).unwrap_err();
    assert_eq!(e.to_string(), "bad input: winograd: not a stride-1 3x3 f32 convolution of this input");
}
