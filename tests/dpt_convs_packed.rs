//! The DPT heads' convolutions on packed weights beyond `kernels_lowp.rs`'s: the 1×1
//! convolutions (`conv1x1`: the projections, the fusion blocks' `out_conv`, the last output
//! conv), and the transposed convolutions for int8 compute, whose f32/f16 weights packing
//! quantises per output (`packing::quantise_per_output`). Every ISA this CPU runs, 1 and 2
//! threads, ragged shapes, scratch for a few row blocks only.

use half::bf16;
use ivggt_core::kernels::conv::{conv1x1, conv_transpose, conv_transpose_scratch_len};
use ivggt_core::kernels::cpu::Cpu;
use ivggt_core::kernels::gemm::{gemm_scratch_len, matmul, Dense};
use ivggt_core::kernels::lowp::{
    bf16_scratch_len, i8_scratch_len, pack_bf16_taps, pack_i8_taps, packed_bf16_len, packed_i8_len, Bf16Isa, Bf16Kernel, I8Isa, I8Kernel, PackedGemm,
};
use ivggt_core::model::packing::quantise_per_output;
use ivggt_core::weights::{Linear, Matrix, WeightData};
use ivggt_core::{Error, Parallel, Sequential};
use ivggt_suite::threads::OsThreads;
use ivggt_suite::rng::Rng;

fn bf16_kernels(cpu: &Cpu) -> Vec<Bf16Kernel> {
    Bf16Isa::ALL.iter().filter_map(|isa| isa.kernel(cpu)).collect()
}

fn i8_kernels(cpu: &Cpu) -> Vec<I8Kernel> {
    I8Isa::ALL.iter().filter_map(|isa| isa.kernel(cpu)).collect()
}

/// The int8 definition of one output: the row quantised symmetric per row (round half to
/// even), exact i32 sums, `acc · (s_row · s_w) + b` in f32.
fn int8_row(v: &[f32], q: &[i8], sw: &[f32], bias: Option<&[f32]>, out: &mut [f32]) {
    let k = v.len();
    let amax = v.iter().fold(0f32, |m, x| m.max(x.abs()));
    let (sa, inv) = if amax > 0.0 { (amax / 127.0, 127.0 / amax) } else { (0.0, 0.0) };
    let qa: Vec<i32> = v.iter().map(|x| ((x * inv).round_ties_even() as i32).clamp(-127, 127)).collect();
    for (c, o) in out.iter_mut().enumerate() {
        let acc: i32 = qa.iter().zip(&q[c * k..(c + 1) * k]).map(|(a, w)| a * *w as i32).sum();
        *o = acc as f32 * (sa * sw[c]) + bias.map_or(0.0, |b| b[c]);
    }
}

#[test]
fn pointwise_convolutions_run_their_packed_weights() {
    let cpu = ivggt_cli::cpu::detect();
    let mut rng = Rng(0x1f1);
    let rb = |v: f32| bf16::from_f32(v).to_f32() as f64;
    // (pixels, cin, cout): ragged, one pixel, more rows than the scratch's blocks.
    for &(px, cin, cout) in &[(37, 40, 17), (1, 5, 3), (300, 64, 33), (129, 32, 4)] {
        let x = rng.vec(px * cin, 1.0);
        let wf = rng.vec(cout * cin, 0.5);
        let bias = rng.vec(cout, 1.0);
        let wm = Matrix { data: WeightData::F32(&wf), rows: cout, cols: cin, k_major: false };
        // f32 (no packed form): the f32 GEMM on the map's rows, bit for bit.
        let mut want = vec![0f32; px * cout];
        let mut gs = vec![0f32; gemm_scratch_len(2)];
        matmul(&Sequential, &Dense::new(&x, px, cin), &wm, Some(&bias), &mut want, cout, &mut gs).unwrap();
        let plain = Linear::new(wm, Some(&bias));
        for par in [&OsThreads(1) as &dyn Parallel, &OsThreads(2)] {
            let mut out = vec![f32::NAN; px * cout];
            conv1x1(par, &x, px, &plain, &mut out, &mut gs).unwrap();
            assert!(out.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()), "f32 conv1x1 {px}x{cin}->{cout}");
        }
        // int8: bit for bit against the definition.
        let sw: Vec<f32> = (0..cout).map(|c| wf[c * cin..(c + 1) * cin].iter().fold(0f32, |m, v| m.max(v.abs())) / 127.0).collect();
        let q: Vec<i8> = wf.iter().enumerate().map(|(i, v)| (v / sw[i / cin]).round() as i8).collect();
        let wq = Matrix { data: WeightData::I8 { q: &q, scale: &sw }, rows: cout, cols: cin, k_major: false };
        let mut want = vec![0f32; px * cout];
        for r in 0..px {
            int8_row(&x[r * cin..(r + 1) * cin], &q, &sw, Some(&bias), &mut want[r * cout..(r + 1) * cout]);
        }
        for kernel in i8_kernels(&cpu) {
            let (ql, sl) = packed_i8_len(cout, cin);
            let (mut qp, mut sums) = (vec![0i8; ql], vec![0i32; sl]);
            let lin = Linear { w: wq, b: Some(&bias), packed: Some(PackedGemm::I8(pack_i8_taps(&kernel, &wq, 1, &mut qp, &mut sums).unwrap(), kernel)) };
            for par in [&OsThreads(1) as &dyn Parallel, &OsThreads(2)] {
                let mut out = vec![f32::NAN; px * cout];
                let mut scratch = vec![0f32; 2 * i8_scratch_len(32, cin) + 5];
                conv1x1(par, &x, px, &lin, &mut out, &mut scratch).unwrap();
                for (i, (g, e)) in out.iter().zip(&want).enumerate() {
                    assert_eq!(g.to_bits(), e.to_bits(), "int8 {} conv1x1 {px}x{cin}->{cout} at {i}: {g} vs {e}", kernel.name());
                }
            }
        }
        // bf16: within the exact-sum bound of bf16(x) · bf16(w), K rounded up to the kernel's 32.
        let gamma = {
            let nu = cin.div_ceil(32) as f64 * 32.0 * 2f64.powi(-24);
            nu / (1.0 - nu)
        };
        for kernel in bf16_kernels(&cpu) {
            let mut wp = vec![0u16; packed_bf16_len(cout, cin)];
            let lin = Linear { w: wm, b: Some(&bias), packed: Some(PackedGemm::Bf16(pack_bf16_taps(&kernel, &wm, 1, &mut wp).unwrap(), kernel)) };
            for par in [&OsThreads(1) as &dyn Parallel, &OsThreads(2)] {
                let mut out = vec![f32::NAN; px * cout];
                let mut scratch = vec![0f32; 2 * bf16_scratch_len(32, cin) + 5];
                conv1x1(par, &x, px, &lin, &mut out, &mut scratch).unwrap();
                for r in 0..px {
                    for c in 0..cout {
                        let terms = x[r * cin..(r + 1) * cin].iter().zip(&wf[c * cin..(c + 1) * cin]).map(|(a, w)| rb(*a) * rb(*w));
                        let (exact, abs) = terms.fold((0f64, 0f64), |(e, a), t| (e + t, a + t.abs()));
                        let got = out[r * cout + c];
                        let tol = gamma * abs + (got.abs() as f64) * 2f64.powi(-23);
                        assert!(((got - bias[c]) as f64 - exact).abs() <= tol, "bf16 {} conv1x1 at ({r},{c}): {got} vs {exact}", kernel.name());
                    }
                }
            }
        }
    }
    // A short input is an error naming the operation.
    let (wf, b) = (vec![0f32; 12], vec![0f32; 3]);
    let lin = Linear::new(Matrix { data: WeightData::F32(&wf), rows: 3, cols: 4, k_major: false }, Some(&b));
    let e = conv1x1(&Sequential, &[0f32; 11], 3, &lin, &mut [0f32; 9], &mut vec![0f32; gemm_scratch_len(1)]).unwrap_err();
    assert!(matches!(e, Error::BadInput { .. }), "{e:?}");
    assert_eq!(e.to_string(), "bad input: conv1x1: input shorter than pixels*cin");
}

#[test]
fn transposed_convolutions_quantised_at_packing_run_on_int8() {
    let cpu = ivggt_cli::cpu::detect();
    let mut rng = Rng(0x7c0);
    // (h, w, cin, cout, k): the heads' x4 and x2 at small sizes, ragged.
    for &(h, w, cin, cout, k) in &[(5, 6, 12, 7, 2), (3, 4, 20, 5, 4), (1, 1, 3, 2, 2)] {
        let n = cout * k * k;
        let x = rng.vec(h * w * cin, 1.0);
        let mut wt: Vec<half::f16> = rng.vec(cin * n, 0.5).iter().map(|v| half::f16::from_f32(*v)).collect();
        // One output column all zero: its scale is 1, as `ivggt convert` writes it.
        for ci in 0..cin {
            wt[ci * n + 1] = half::f16::ZERO;
        }
        let bias = rng.vec(cout, 1.0);
        let wm = Matrix { data: WeightData::F16(&wt), rows: n, cols: cin, k_major: true };
        // Quantised as `ivggt convert` quantises an int8 matrix (row-major, per output).
        let rows: Vec<f32> = (0..n).flat_map(|o| (0..cin).map(move |ci| (o, ci))).map(|(o, ci)| wt[ci * n + o].to_f32()).collect();
        let want_s = ivggt_quant::int8_scales(&rows, n);
        let want_q = ivggt_quant::int8_quantize(&rows, &want_s);
        let (mut q, mut s) = (vec![0i8; n * cin], vec![0f32; n]);
        let wq = quantise_per_output(&wm, &mut q, &mut s);
        let WeightData::I8 { q: gq, scale: gs } = wq.data else { panic!("not int8") };
        assert_eq!(gq, &want_q[..]);
        assert!(gs.iter().zip(&want_s).all(|(a, b)| a.to_bits() == b.to_bits()));
        assert_eq!((wq.rows, wq.cols, wq.k_major), (n, cin, false));
        assert_eq!(gs[1], 1.0);
        // The transposed convolution on them: each input pixel's int8 product, scattered.
        let mut prod = vec![0f32; h * w * n];
        for p in 0..h * w {
            int8_row(&x[p * cin..(p + 1) * cin], gq, gs, None, &mut prod[p * n..(p + 1) * n]);
        }
        for kernel in i8_kernels(&cpu) {
            let (ql, sl) = packed_i8_len(n, cin);
            let (mut qp, mut sums) = (vec![0i8; ql], vec![0i32; sl]);
            let lin = Linear { w: wm, b: Some(&bias), packed: Some(PackedGemm::I8(pack_i8_taps(&kernel, &wq, 1, &mut qp, &mut sums).unwrap(), kernel)) };
            for par in [&OsThreads(1) as &dyn Parallel, &OsThreads(2)] {
                let mut out = vec![f32::NAN; h * k * w * k * cout];
                let mut scratch = vec![0f32; conv_transpose_scratch_len(2, h, w, cout, k)];
                conv_transpose(par, &x, h, w, &lin, k, &mut out, &mut scratch).unwrap();
                for iy in 0..h * k {
                    for ix in 0..w * k {
                        for co in 0..cout {
                            let (pix, a, b) = ((iy / k) * w + ix / k, iy % k, ix % k);
                            let e = prod[pix * n + (co * k + a) * k + b] + bias[co];
                            let g = out[(iy * w * k + ix) * cout + co];
                            assert_eq!(g.to_bits(), e.to_bits(), "int8 {} conv_transpose {h}x{w} k {k} at ({iy},{ix},{co}): {g} vs {e}", kernel.name());
                        }
                    }
                }
            }
        }
    }
}

/// `conv2d_relu_in` / `conv1x1_relu_in` (the residual units' activations applied as rows are
/// gathered) are bit-identical to a ReLU pass followed by the plain convolution, on the f32
/// GEMM (tap-major and torch-order gathers) and on packed bf16 / int8 weights.
#[test]
fn relu_while_gathering_is_a_relu_pass_then_the_convolution() {
    use ivggt_core::kernels::conv::{conv1x1_relu_in, conv2d, conv2d_relu_in, conv_taps, ConvShape};
    let cpu = ivggt_cli::cpu::detect();
    let mut rng = Rng(0x3e1);
    // (h, w, cin, cout, k, stride, pad): tap-major 3x3, stride 2, torch order (cin < k), 1x1.
    for &(h, w, cin, cout, k, stride, pad) in &[(9, 7, 5, 6, 3, 1, 1), (10, 11, 8, 33, 3, 2, 1), (8, 8, 2, 5, 3, 1, 1), (6, 5, 40, 17, 1, 1, 0)] {
        let s = ConvShape { h, w, cin, k, stride, pad };
        let (oh, ow) = s.out_hw();
        let kk = cin * k * k;
        let x = rng.vec(h * w * cin, 1.0);
        let xr: Vec<f32> = x.iter().map(|v| v.max(0.0)).collect();
        let wf = rng.vec(cout * kk, 0.5);
        let bias = rng.vec(cout, 1.0);
        let wm = Matrix { data: WeightData::F32(&wf), rows: cout, cols: kk, k_major: false };
        let taps = conv_taps(cin, k);
        let mut wp = vec![0u16; packed_bf16_len(cout, kk)];
        let sw: Vec<f32> = (0..cout).map(|c| wf[c * kk..(c + 1) * kk].iter().fold(0f32, |m, v| m.max(v.abs())) / 127.0).collect();
        let q: Vec<i8> = wf.iter().enumerate().map(|(i, v)| (v / sw[i / kk]).round() as i8).collect();
        let wq = Matrix { data: WeightData::I8 { q: &q, scale: &sw }, rows: cout, cols: kk, k_major: false };
        let (ql, sl) = packed_i8_len(cout, kk);
        let (mut qp, mut sums) = (vec![0i8; ql], vec![0i32; sl]);
        let mut lins = vec![Linear::new(wm, Some(&bias))];
        if let Some(kernel) = bf16_kernels(&cpu).pop() {
            lins.push(Linear { w: wm, b: Some(&bias), packed: Some(PackedGemm::Bf16(pack_bf16_taps(&kernel, &wm, taps, &mut wp).unwrap(), kernel)) });
        }
        if let Some(kernel) = i8_kernels(&cpu).pop() {
            lins.push(Linear { w: wq, b: Some(&bias), packed: Some(PackedGemm::I8(pack_i8_taps(&kernel, &wq, taps, &mut qp, &mut sums).unwrap(), kernel)) });
        }
        for lin in &lins {
            for par in [&OsThreads(1) as &dyn Parallel, &OsThreads(2)] {
                let mut scratch = vec![0f32; gemm_scratch_len(2)];
                let (mut want, mut got) = (vec![0f32; oh * ow * cout], vec![f32::NAN; oh * ow * cout]);
                conv2d(par, &xr, s, lin, &mut want, &mut scratch).unwrap();
                conv2d_relu_in(par, &x, s, lin, &mut got, &mut scratch).unwrap();
                assert!(got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()), "conv2d_relu_in {h}x{w} cin {cin} k {k} ({})", ivggt_core::kernels::linear::kernel_name(lin));
                if k == 1 {
                    got.fill(f32::NAN);
                    conv1x1_relu_in(par, &x, h * w, lin, &mut got, &mut scratch).unwrap();
                    assert!(got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()), "conv1x1_relu_in {h}x{w} cin {cin}");
                }
            }
        }
    }
}

/// `conv2d_staged` (the input map converted to bf16 once, or its per-pixel int8 maxima) is bit
/// for bit `conv2d` / `conv2d_relu_in` on every bf16 and int8 kernel this CPU runs: stride 1
/// and 2, with and without the input ReLU, outputs narrower than a column block per thread
/// (rows split over the threads), channels that only bf16 stages (96: not whole int8
/// segments), a stage one value short (the gathering path), 1 and 2 threads, scratch for a few
/// row blocks.
#[test]
fn staged_convolutions_are_bit_identical_to_the_gathering_ones() {
    use ivggt_core::kernels::conv::{conv2d, conv2d_relu_in, conv2d_staged, conv_stage_len, conv_taps, ConvShape};
    let cpu = ivggt_cli::cpu::detect();
    let mut rng = Rng(0x5a9);
    // (h, w, cin, cout, stride)
    for &(h, w, cin, cout, stride) in &[(7, 9, 64, 40, 1), (9, 8, 128, 70, 2), (11, 6, 64, 4, 1), (10, 7, 64, 32, 1), (5, 6, 96, 33, 1), (1, 1, 64, 3, 1)] {
        let s = ConvShape { h, w, cin, k: 3, stride, pad: 1 };
        let (oh, ow) = s.out_hw();
        let kk = cin * 9;
        let mut x = rng.vec(h * w * cin, 1.0);
        // A pixel whose maximum is its last segment's, and an all-zero pixel.
        x[cin - 1] = 3.0;
        if h * w >= 2 {
            x[cin..2 * cin].fill(0.0);
        }
        let wf = rng.vec(cout * kk, 0.5);
        let bias = rng.vec(cout, 1.0);
        let wm = Matrix { data: WeightData::F32(&wf), rows: cout, cols: kk, k_major: false };
        let taps = conv_taps(cin, 3);
        let sw: Vec<f32> = (0..cout).map(|c| wf[c * kk..(c + 1) * kk].iter().fold(0f32, |m, v| m.max(v.abs())) / 127.0).collect();
        let q: Vec<i8> = wf.iter().enumerate().map(|(i, v)| (v / sw[i / kk]).round() as i8).collect();
        let wq = Matrix { data: WeightData::I8 { q: &q, scale: &sw }, rows: cout, cols: kk, k_major: false };
        let mut packs: Vec<(Vec<u16>, Vec<i8>, Vec<i32>)> = Vec::new();
        let (bk, ik) = (bf16_kernels(&cpu), i8_kernels(&cpu));
        for _ in 0..bk.len().max(ik.len()) {
            let (ql, sl) = packed_i8_len(cout, kk);
            packs.push((vec![0u16; packed_bf16_len(cout, kk)], vec![0i8; ql], vec![0i32; sl]));
        }
        let mut lins = Vec::new();
        let mut packs = packs.iter_mut();
        for i in 0..bk.len().max(ik.len()) {
            let (wp, qp, sums) = packs.next().unwrap();
            if let Some(kernel) = bk.get(i) {
                lins.push(Linear { w: wm, b: Some(&bias), packed: Some(PackedGemm::Bf16(pack_bf16_taps(kernel, &wm, taps, wp).unwrap(), *kernel)) });
            }
            if let Some(kernel) = ik.get(i) {
                lins.push(Linear { w: wq, b: Some(&bias), packed: Some(PackedGemm::I8(pack_i8_taps(kernel, &wq, taps, qp, sums).unwrap(), *kernel)) });
            }
        }
        let blocks = 3 * bf16_scratch_len(32, kk).max(i8_scratch_len(32, kk)) + 5;
        for lin in &lins {
            let name = ivggt_core::kernels::linear::kernel_name(lin);
            for par in [&OsThreads(1) as &dyn Parallel, &OsThreads(2)] {
                for relu in [false, true] {
                    let mut scratch = vec![0f32; blocks];
                    let mut want = vec![0f32; oh * ow * cout];
                    if relu {
                        conv2d_relu_in(par, &x, s, lin, &mut want, &mut scratch).unwrap();
                    } else {
                        conv2d(par, &x, s, lin, &mut want, &mut scratch).unwrap();
                    }
                    let need = conv_stage_len(h, w, cin);
                    for stage_len in [need, need - 1] {
                        let mut stage = vec![f32::NAN; stage_len];
                        let mut got = vec![f32::NAN; oh * ow * cout];
                        conv2d_staged(par, &x, s, lin, &mut got, &mut scratch, &mut stage, relu).unwrap();
                        for (i, (g, e)) in got.iter().zip(&want).enumerate() {
                            assert_eq!(g.to_bits(), e.to_bits(), "{name} staged {h}x{w} cin {cin} -> {cout} stride {stride} relu {relu} stage {stage_len} at {i}: {g} vs {e}");
                        }
                    }
                }
            }
        }
        // Scratch below one row block, and a short output, are errors naming the buffer.
        // (The first layer is bf16 on the scalar kernel, which every CPU runs.)
        if let Some(lin) = lins.first() {
            let mut stage = vec![0f32; conv_stage_len(h, w, cin)];
            let mut out = vec![0f32; oh * ow * cout];
            let e = conv2d_staged(&OsThreads(2), &x, s, lin, &mut out, &mut [0f32; 7], &mut stage, false).unwrap_err();
            assert_eq!(e.to_string(), format!("conv: row-block scratch too small: needs {}, got 7", bf16_scratch_len(32, kk)));
            let e = conv2d_staged(&OsThreads(2), &x, s, lin, &mut out[1..], &mut vec![0f32; blocks], &mut stage, false).unwrap_err();
            assert_eq!(e.to_string(), format!("conv output too small: needs {}, got {}", oh * ow * cout, oh * ow * cout - 1));
        }
    }
}

/// `lowp::matmul_bf16_taps` refuses taps that are not whole 64-byte runs of K.
#[test]
fn bf16_taps_of_partial_runs_are_refused() {
    use ivggt_core::kernels::lowp::matmul_bf16_taps;
    let kernel = Bf16Isa::Scalar.kernel(&Cpu::SCALAR).unwrap();
    let wf = vec![0.5f32; 2 * 360];
    let wm = Matrix { data: WeightData::F32(&wf), rows: 2, cols: 360, k_major: false };
    let mut wp = vec![0u16; packed_bf16_len(2, 360)];
    let w = pack_bf16_taps(&kernel, &wm, 9, &mut wp).unwrap();
    let run = [0u16; 40];
    let mut scratch = vec![0f32; bf16_scratch_len(3, 360)];
    let e = matmul_bf16_taps(&Sequential, &kernel, 3, 40, &|_, _| Some(&run[..]), &w, None, &mut [0f32; 6], 2, &mut scratch).unwrap_err();
    assert_eq!(e.to_string(), "bad input: lowp::matmul_bf16_taps: taps are not whole 64-byte runs of K");
}

/// The transposed convolution's scatter, split over the threads: the same bits on 1 and 2
/// threads, and the definition `out[iy·k + a, ix·k + b, co] = Σ x[iy, ix, ci] · W[ci, co, a, b]
/// + bias[co]` within f32 rounding, on a map large enough to be split.
#[test]
fn transposed_convolution_scatter_is_split_without_changing_a_bit() {
    let mut rng = Rng(0x2c4);
    let (h, w, cin, cout, k) = (12, 14, 8, 24, 4);
    let n = cout * k * k;
    let x = rng.vec(h * w * cin, 1.0);
    let wf = rng.vec(cin * n, 0.5);
    let bias = rng.vec(cout, 1.0);
    let lin = Linear::new(Matrix { data: WeightData::F32(&wf), rows: n, cols: cin, k_major: true }, Some(&bias));
    let mut outs = Vec::new();
    for par in [&OsThreads(1) as &dyn Parallel, &OsThreads(2)] {
        let mut out = vec![f32::NAN; h * w * n];
        let mut scratch = vec![0f32; conv_transpose_scratch_len(2, h, w, cout, k)];
        conv_transpose(par, &x, h, w, &lin, k, &mut out, &mut scratch).unwrap();
        outs.push(out);
    }
    assert!(outs[0].iter().zip(&outs[1]).all(|(a, b)| a.to_bits() == b.to_bits()), "1 vs 2 threads");
    let ow = w * k;
    for iy in 0..h {
        for ix in 0..w {
            for a in 0..k {
                for b in 0..k {
                    for co in 0..cout {
                        let col = co * k * k + a * k + b;
                        let terms = (0..cin).map(|ci| x[(iy * w + ix) * cin + ci] as f64 * wf[ci * n + col] as f64);
                        let (exact, abs) = terms.fold((0f64, 0f64), |(e, s), t| (e + t, s + t.abs()));
                        let got = outs[1][((iy * k + a) * ow + ix * k + b) * cout + co] as f64;
                        let tol = (cin as f64 + 1.0) * 2f64.powi(-24) * (abs + bias[co].abs() as f64) * 1.01;
                        assert!((got - exact - bias[co] as f64).abs() <= tol, "({iy},{ix},{a},{b},{co}): {got} vs {}", exact + bias[co] as f64);
                    }
                }
            }
        }
    }
}

/// `conv2d_tap_outputs` (a narrow 3×3 packed with its taps as output rows, each input pixel
/// converted once): int8 bit for bit against its definition (each pixel quantised with its own
/// scale, exact i32 sums per tap scaled by `s_pixel · s_w`, then `((b + P₀) + P₁) + …` in tap
/// order), bf16 within `γ_m · (Σ|a·b| + |b|)` of the exact sum of the bf16 operands (`m`: the
/// padded `cin`, plus one addition per tap and the bias); every kernel this CPU runs, with and
/// without the input ReLU, padding 1 and 0, rows wider than a row block, 1 and 2 threads, a
/// stage for fewer threads than asked for; and the errors.
#[test]
fn tap_output_convolutions_match_their_definition() {
    use ivggt_core::kernels::conv::{conv2d_tap_outputs, packed_as_tap_outputs, tap_outputs_stage_len, ConvShape};
    use ivggt_core::model::packing::{tap_outputs_f32, tap_outputs_i8};
    let cpu = ivggt_cli::cpu::detect();
    let mut rng = Rng(0x7a0);
    let rb = |v: f32| bf16::from_f32(v).to_f32() as f64;
    // (h, w, cin, cout, pad)
    for &(h, w, cin, cout, pad) in &[(7, 9, 64, 32, 1), (5, 6, 128, 4, 1), (1, 1, 64, 3, 1), (12, 10, 40, 17, 1), (3, 40, 32, 32, 1), (6, 7, 32, 8, 0)] {
        let s = ConvShape { h, w, cin, k: 3, stride: 1, pad };
        let (oh, ow) = s.out_hw();
        let (kk, nn) = (cin * 9, cout * 9);
        let mut x = rng.vec(h * w * cin, 1.0);
        x[cin - 1] = 3.0; // one pixel with a larger maximum than its neighbours
        let wf = rng.vec(cout * kk, 0.5);
        let bias = rng.vec(cout, 1.0);
        let wm = Matrix { data: WeightData::F32(&wf), rows: cout, cols: kk, k_major: false };
        let sw: Vec<f32> = (0..cout).map(|c| wf[c * kk..(c + 1) * kk].iter().fold(0f32, |m, v| m.max(v.abs())) / 127.0).collect();
        let q: Vec<i8> = wf.iter().enumerate().map(|(i, v)| (v / sw[i / kk]).round() as i8).collect();
        let wq = Matrix { data: WeightData::I8 { q: &q, scale: &sw }, rows: cout, cols: kk, k_major: false };
        let mut tf = vec![0f32; nn * cin];
        tap_outputs_f32(&wm, 3, &mut tf);
        let (mut tq, mut tsw) = (vec![0i8; nn * cin], vec![0f32; nn]);
        tap_outputs_i8(&q, &sw, cout, cin, 3, &mut tq, &mut tsw);
        // Row t·cout + co, column ci: torch's w[co][ci][t]; each row keeps its output's scale.
        for (t, co, ci) in (0..9).flat_map(|t| (0..cout).flat_map(move |co| (0..cin).map(move |ci| (t, co, ci)))) {
            let (at, from) = ((t * cout + co) * cin + ci, co * kk + ci * 9 + t);
            assert!(tf[at] == wf[from] && tq[at] == q[from] && tsw[t * cout + co] == sw[co], "tap {t} of output {co}, input {ci}");
        }
        let tm = Matrix { data: WeightData::F32(&tf), rows: nn, cols: cin, k_major: false };
        let tqm = Matrix { data: WeightData::I8 { q: &tq, scale: &tsw }, rows: nn, cols: cin, k_major: false };
        // Output (oy, ox)'s taps: (tap, input pixel) in tap order.
        let taps = |oy: usize, ox: usize| -> Vec<(usize, usize)> {
            (0..9)
                .filter_map(|t| {
                    let (iy, ix) = (oy + t / 3, ox + t % 3);
                    (iy >= pad && iy - pad < h && ix >= pad && ix - pad < w).then(|| (t, (iy - pad) * w + ix - pad))
                })
                .collect()
        };
        for relu in [false, true] {
            let xr: Vec<f32> = x.iter().map(|v| if relu { v.max(0.0) } else { *v }).collect();
            // int8: each pixel's tap products by the definition, then the sum in tap order.
            let mut prod = vec![0f32; h * w * nn];
            for p in 0..h * w {
                int8_row(&xr[p * cin..(p + 1) * cin], &tq, &tsw, None, &mut prod[p * nn..(p + 1) * nn]);
            }
            let mut want = vec![0f32; oh * ow * cout];
            for (o, px) in want.chunks_exact_mut(cout).enumerate() {
                px.copy_from_slice(&bias);
                for (t, p) in taps(o / ow, o % ow) {
                    for (c, v) in px.iter_mut().enumerate() {
                        *v += prod[p * nn + t * cout + c];
                    }
                }
            }
            for kernel in i8_kernels(&cpu) {
                let (ql, sl) = packed_i8_len(nn, cin);
                let (mut qp, mut sums) = (vec![0i8; ql], vec![0i32; sl]);
                let lin = Linear { w: wq, b: Some(&bias), packed: Some(PackedGemm::I8(pack_i8_taps(&kernel, &tqm, 1, &mut qp, &mut sums).unwrap(), kernel)) };
                assert!(packed_as_tap_outputs(&lin, 3));
                for (par, stage_threads) in [(&OsThreads(1) as &dyn Parallel, 1), (&OsThreads(2), 2), (&OsThreads(2), 1)] {
                    let mut stage = vec![f32::NAN; tap_outputs_stage_len(stage_threads, s, cout)];
                    let mut got = vec![f32::NAN; oh * ow * cout];
                    conv2d_tap_outputs(par, &x, s, &lin, &mut got, &mut stage, relu).unwrap();
                    for (i, (g, e)) in got.iter().zip(&want).enumerate() {
                        assert_eq!(g.to_bits(), e.to_bits(), "int8 {} tap outputs {h}x{w} cin {cin} -> {cout} pad {pad} relu {relu} at {i}: {g} vs {e}", kernel.name());
                    }
                }
            }
            // bf16: the exact sum of the rounded operands, and its bound.
            let m = cin.div_ceil(32) * 32 + 9 + 1;
            let u = (-24f64).exp2();
            let gamma = m as f64 * u / (1.0 - m as f64 * u);
            let mut exact = vec![0f64; oh * ow * cout];
            let mut bound = vec![0f64; oh * ow * cout];
            for o in 0..oh * ow {
                for c in 0..cout {
                    let (mut e, mut a) = (bias[c] as f64, (bias[c] as f64).abs());
                    for (t, p) in taps(o / ow, o % ow) {
                        for ci in 0..cin {
                            let v = rb(xr[p * cin + ci]) * rb(wf[c * kk + ci * 9 + t]);
                            e += v;
                            a += v.abs();
                        }
                    }
                    exact[o * cout + c] = e;
                    bound[o * cout + c] = gamma * a;
                }
            }
            for kernel in bf16_kernels(&cpu) {
                let mut wp = vec![0u16; packed_bf16_len(nn, cin)];
                let lin = Linear { w: wm, b: Some(&bias), packed: Some(PackedGemm::Bf16(pack_bf16_taps(&kernel, &tm, 1, &mut wp).unwrap(), kernel)) };
                assert!(packed_as_tap_outputs(&lin, 3));
                for par in [&OsThreads(1) as &dyn Parallel, &OsThreads(2)] {
                    let mut stage = vec![f32::NAN; tap_outputs_stage_len(2, s, cout)];
                    let mut got = vec![f32::NAN; oh * ow * cout];
                    conv2d_tap_outputs(par, &x, s, &lin, &mut got, &mut stage, relu).unwrap();
                    for (i, g) in got.iter().enumerate() {
                        let err = (*g as f64 - exact[i]).abs();
                        assert!(err <= bound[i], "bf16 {} tap outputs {h}x{w} cin {cin} -> {cout} pad {pad} relu {relu} at {i}: {g} vs {} (bound {:.2e})", kernel.name(), exact[i], bound[i]);
                    }
                }
            }
        }
        // Errors: a stage for no thread, stride 2, a layer packed the im2col way.
        let kernel = Bf16Isa::Scalar.kernel(&Cpu::SCALAR).unwrap();
        let mut wp = vec![0u16; packed_bf16_len(nn, cin)];
        let lin = Linear { w: wm, b: Some(&bias), packed: Some(PackedGemm::Bf16(pack_bf16_taps(&kernel, &tm, 1, &mut wp).unwrap(), kernel)) };
        let mut out = vec![0f32; oh * ow * cout];
        let need = tap_outputs_stage_len(1, s, cout);
        let e = conv2d_tap_outputs(&Sequential, &x, s, &lin, &mut out, &mut vec![0f32; need - 1], false).unwrap_err();
        assert_eq!(e.to_string(), format!("conv: tap-output stage too small: needs {need}, got {}", need - 1));
        let s2 = ConvShape { stride: 2, ..s };
        let e = conv2d_tap_outputs(&Sequential, &x, s2, &lin, &mut out, &mut vec![0f32; need], false).unwrap_err();
        assert_eq!(e.to_string(), "bad input: conv2d_tap_outputs: needs stride 1, k <= 8 and weights packed with their taps as outputs");
        let mut wp2 = vec![0u16; packed_bf16_len(cout, kk)];
        let im2col = Linear { w: wm, b: Some(&bias), packed: Some(PackedGemm::Bf16(pack_bf16_taps(&kernel, &wm, 9, &mut wp2).unwrap(), kernel)) };
        assert!(!packed_as_tap_outputs(&im2col, 3));
        let e = conv2d_tap_outputs(&Sequential, &x, s, &im2col, &mut out, &mut vec![0f32; need], false).unwrap_err();
        assert_eq!(e.to_string(), "bad input: conv2d_tap_outputs: needs stride 1, k <= 8 and weights packed with their taps as outputs");
    }
}
