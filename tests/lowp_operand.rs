//! Operands written straight into a low-precision GEMM's layout (`lowp::operand`): a
//! LayerNorm's rows converted as they are produced, and a bf16 GEMM's write-out rounding its
//! finished segments into the next GEMM's operand. Each must give bit-identical products to
//! the f32 round trip it replaces (the f32 rows written, then converted by the driver), for
//! every kernel this CPU runs, on ragged shapes (M, K, N not multiples of 32 / 64), on one and
//! two real threads, with the output stride wider than N.

use ivggt_core::kernels::cpu::Cpu;
use ivggt_core::kernels::epilogue::Epilogue;
use ivggt_core::kernels::lowp::operand::{row_max_scratch_len, Operand};
use ivggt_core::kernels::lowp::{
    pack_bf16_for, pack_i8_for, packed_bf16_len, packed_i8_len, Bf16Isa, Bf16Kernel, I8Isa, I8Kernel, PackedGemm,
};
use ivggt_core::kernels::norm;
use ivggt_core::weights::{Matrix, Norm, WeightData};
use ivggt_core::{Error, Parallel, Sequential};
use ivggt_suite::threads::OsThreads;
use ivggt_suite::rng::Rng;

fn bf16_kernels(cpu: &Cpu) -> Vec<Bf16Kernel> {
    let mut out = vec![Bf16Isa::Scalar.kernel(&Cpu::SCALAR).unwrap()];
    out.extend(Bf16Isa::ALL.iter().filter_map(|isa| isa.kernel(cpu)));
    out
}

fn i8_kernels(cpu: &Cpu) -> Vec<I8Kernel> {
    let mut out = vec![I8Isa::Scalar.kernel(&Cpu::SCALAR).unwrap()];
    out.extend(I8Isa::ALL.iter().filter_map(|isa| isa.kernel(cpu)));
    out
}

/// Owned packed weights of one layer, for one kernel.
struct Layer {
    bf: Vec<u16>,
    q: Vec<i8>,
    sums: Vec<i32>,
    wq: Vec<i8>,
    ws: Vec<f32>,
    wf: Vec<f32>,
    n: usize,
    k: usize,
}

impl Layer {
    fn new(rng: &mut Rng, n: usize, k: usize) -> Layer {
        let wf = rng.vec(n * k, 0.5);
        let wq = (0..n * k).map(|_| (rng.next() * 127.4).round() as i8).collect();
        let (ql, sl) = packed_i8_len(n, k);
        Layer { bf: vec![0; packed_bf16_len(n, k)], q: vec![0; ql], sums: vec![0; sl], wq, ws: rng.vec(n, 0.01), wf, n, k }
    }
    fn bf16(&mut self, kern: &Bf16Kernel) -> PackedGemm<'_> {
        let m = Matrix { data: WeightData::F32(&self.wf), rows: self.n, cols: self.k, k_major: false };
        PackedGemm::Bf16(pack_bf16_for(kern, &m, &mut self.bf).unwrap(), *kern)
    }
    fn i8(&mut self, kern: &I8Kernel) -> PackedGemm<'_> {
        let m = Matrix { data: WeightData::I8 { q: &self.wq, scale: &self.ws }, rows: self.n, cols: self.k, k_major: false };
        PackedGemm::I8(pack_i8_for(kern, &m, &mut self.q, &mut self.sums).unwrap(), *kern)
    }
}

fn assert_bits(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert_eq!(g.to_bits(), w.to_bits(), "{what}: [{i}] {g} vs {w}");
    }
}

/// (M, K = the LayerNorm width, N); int8 quantises rows up to 1024 from one production, longer
/// ones from two (the maximum, then the values).
const LN_SHAPES: [(usize, usize, usize); 7] =
    [(1, 64, 1), (17, 96, 47), (33, 100, 65), (65, 160, 161), (70, 130, 33), (5, 1024, 40), (3, 1100, 20)];

/// norm → GEMM: the LayerNorm's segments converted straight into the operand give the products
/// of `layer_norm_into` followed by `matmul_then`, bit for bit, with each of the four affine
/// forms, with and without an epilogue.
#[test]
fn layer_norm_operands_give_the_products_of_the_f32_rows() {
    let cpu = ivggt_cli::cpu::detect();
    let mut rng = Rng(0x5eed_0f1a_7e77);
    let mut runs = 0;
    for (m, k, n) in LN_SHAPES {
        // Rows with a large mean, as the residual stream has.
        let x: Vec<f32> = rng.vec(m * k, 3.0).iter().map(|v| v + 5.0).collect();
        let (w, b) = (rng.vec(k, 1.0), rng.vec(k, 0.5));
        let bias = rng.vec(n, 1.0);
        let ldy = n + 3;
        let mut layer = Layer::new(&mut rng, n, k);
        for (wi, bi) in [(true, true), (true, false), (false, true), (false, false)] {
            let nm = Norm { weight: wi.then_some(&w[..]), bias: bi.then_some(&b[..]), eps: 1e-6, dim: k };
            let mut h = vec![0f32; m * k];
            norm::try_layer_norm_into(&x, &mut h, &nm).unwrap();
            let produce = |r: usize, emit: &mut dyn FnMut(usize, &[f32])| norm::layer_norm_row_segments(&x[r * k..(r + 1) * k], &nm, emit);
            for par in [&Sequential as &dyn Parallel, &OsThreads(2)] {
                let bf = bf16_kernels(&cpu);
                let i8k = i8_kernels(&cpu);
                for j in 0..bf.len() + i8k.len() {
                    let p = if j < bf.len() { layer.bf16(&bf[j]) } else { layer.i8(&i8k[j - bf.len()]) };
                    for ep in [Epilogue::None, Epilogue::GeluRounded] {
                        let mut scratch = vec![f32::NAN; p.operand_scratch_len(m)];
                        let mut want = vec![-7.0f32; m * ldy];
                        p.matmul_then(par, &h, m, Some(&bias), &ep, &mut want, ldy, &mut scratch).unwrap();
                        let mut scratch2 = vec![f32::NAN; p.operand_scratch_len(m)];
                        let a = p.pack_operand(par, m, k, &produce, &mut scratch2).unwrap();
                        let mut got = vec![-7.0f32; m * ldy];
                        p.matmul_operand_then(par, &a, Some(&bias), &ep, &mut got, ldy).unwrap();
                        assert_bits(&got, &want, &format!("{} ({m}, {k}, {n}) affine {wi}/{bi}", p.kernel_name()));
                        runs += 1;
                    }
                }
            }
        }
    }
    assert!(runs >= LN_SHAPES.len() * 4 * 2 * 2 * 2, "the scalar kernels must always run");
}

/// (M, K, N1 = fc1's outputs = fc2's K, N2).
const MLP_SHAPES: [(usize, usize, usize, usize); 6] =
    [(1, 64, 32, 5), (17, 96, 47, 33), (65, 160, 161, 40), (40, 64, 100, 64), (33, 31, 1, 17), (70, 130, 4096, 9)];

/// fc1 → fc2 in bf16: fc1's write-out rounding its GELU'd segments into fc2's operand (in fc2's
/// kernel's layout, row-major or tiled, also when it differs from fc1's) gives fc2 the products, and its LayerScale
/// residual, of fc1's f32 rows converted by fc2's driver, bit for bit.
#[test]
fn gemm_written_operands_give_the_products_of_the_f32_round_trip() {
    let cpu = ivggt_cli::cpu::detect();
    let mut rng = Rng(0xfc1_fc2_0dd);
    let mut runs = 0;
    for (m, k, n1, n2) in MLP_SHAPES {
        let x = rng.vec(m * k, 2.0);
        let (b1, b2, gamma) = (rng.vec(n1, 1.0), rng.vec(n2, 1.0), rng.vec(n2, 0.3));
        let x0 = rng.vec(m * (n2 + 2), 1.0);
        let ldy = n2 + 1;
        let (mut l1, mut l2) = (Layer::new(&mut rng, n1, k), Layer::new(&mut rng, n2, n1));
        let rows = |r: usize, emit: &mut dyn FnMut(usize, &[f32])| {
            for (j, seg) in x[r * k..(r + 1) * k].chunks(64).enumerate() {
                emit(64 * j, seg);
            }
        };
        let kernels = bf16_kernels(&cpu);
        for par in [&Sequential as &dyn Parallel, &OsThreads(2)] {
            for k1 in &kernels {
                for k2 in &kernels {
                    let (p1, p2) = (l1.bf16(k1), l2.bf16(k2));
                    // The round trip: fc1 into f32 rows, fc2 converting them.
                    let mut mid = vec![0f32; m * n1];
                    let mut s1 = vec![f32::NAN; p1.operand_scratch_len(m).max(p2.operand_scratch_len(m))];
                    p1.matmul_then(par, &x, m, Some(&b1), &Epilogue::GeluRounded, &mut mid, n1, &mut s1).unwrap();
                    let (mut want_x, mut want_y) = (x0.clone(), vec![-7.0f32; m * ldy]);
                    p2.matmul_then(par, &mid, m, Some(&b2), &Epilogue::scaled_residual(&mut want_x, n2 + 2, &gamma), &mut want_y, ldy, &mut s1).unwrap();
                    // The direct flow.
                    let mut s = vec![f32::NAN; p1.operand_scratch_len(m)];
                    let a = p1.pack_operand(par, m, k, &rows, &mut s).unwrap();
                    let (mut dst, mut line) = (vec![f32::NAN; p2.operand_scratch_len(m)], vec![f32::NAN; n1]);
                    let a2 = p1.matmul_operand_into(par, &a, Some(&b1), &Epilogue::GeluRounded, &p2, &mut dst, &mut line).unwrap();
                    assert_eq!(a2.shape(), (m, n1));
                    let (mut got_x, mut got_y) = (x0.clone(), vec![-7.0f32; m * ldy]);
                    p2.matmul_operand_then(par, &a2, Some(&b2), &Epilogue::scaled_residual(&mut got_x, n2 + 2, &gamma), &mut got_y, ldy).unwrap();
                    let what = format!("{} -> {} ({m}, {k}, {n1}, {n2})", k1.name(), k2.name());
                    assert_bits(&got_y, &want_y, &what);
                    assert_bits(&got_x, &want_x, &what);
                    runs += 1;
                }
            }
        }
    }
    assert!(runs >= MLP_SHAPES.len() * 2, "the scalar kernel must always run");
}

/// fc1 → fc2 in int8: fc1's write-out recording each row's maximum, and fc2's operand
/// quantised from fc1's f32 rows in one pass with those maxima, give fc1's rows, fc2's products
/// and its LayerScale residual of the old flow (fc1 into f32 rows, fc2's driver taking each
/// row's maximum and then quantising), bit for bit, for every pair of int8 kernels this CPU
/// runs; the recorded maxima are the rows' own. Input rows with a NaN, an infinity (fc1 then
/// quantises the row to zeros), all zeros and only negative GELU outputs are among them.
#[test]
fn int8_rows_with_recorded_maxima_give_the_products_of_the_two_pass_quantiser() {
    let cpu = ivggt_cli::cpu::detect();
    let mut rng = Rng(0x18_fc1_fc2);
    let mut runs = 0;
    for (m, k, n1, n2) in MLP_SHAPES {
        let mut x = rng.vec(m * k, 2.0);
        if m > 5 {
            x[k..2 * k].fill(0.0);
            x[2 * k..3 * k].iter_mut().for_each(|v| *v = -v.abs() - 20.0);
            x[3 * k + k / 2] = f32::NAN;
            x[4 * k] = f32::INFINITY;
        }
        let (b1, b2, gamma) = (rng.vec(n1, 1.0), rng.vec(n2, 1.0), rng.vec(n2, 0.3));
        let x0 = rng.vec(m * (n2 + 2), 1.0);
        let ldy = n2 + 1;
        let (mut l1, mut l2) = (Layer::new(&mut rng, n1, k), Layer::new(&mut rng, n2, n1));
        let rows = |r: usize, emit: &mut dyn FnMut(usize, &[f32])| {
            for (j, seg) in x[r * k..(r + 1) * k].chunks(64).enumerate() {
                emit(64 * j, seg);
            }
        };
        let kernels = i8_kernels(&cpu);
        for par in [&Sequential as &dyn Parallel, &OsThreads(2)] {
            for k1 in &kernels {
                for k2 in &kernels {
                    let (p1, p2) = (l1.i8(k1), l2.i8(k2));
                    let scratch_len = p1.operand_scratch_len(m).max(p2.operand_scratch_len(m));
                    // The old flow: fc1 into f32 rows, fc2 quantising them itself.
                    let mut want_mid = vec![0f32; m * n1];
                    let mut s1 = vec![f32::NAN; scratch_len];
                    p1.matmul_then(par, &x, m, Some(&b1), &Epilogue::GeluRounded, &mut want_mid, n1, &mut s1).unwrap();
                    let (mut want_x, mut want_y) = (x0.clone(), vec![-7.0f32; m * ldy]);
                    p2.matmul_then(par, &want_mid, m, Some(&b2), &Epilogue::scaled_residual(&mut want_x, n2 + 2, &gamma), &mut want_y, ldy, &mut s1).unwrap();
                    // The new one.
                    let mut s = vec![f32::NAN; scratch_len];
                    let a = p1.pack_operand(par, m, k, &rows, &mut s).unwrap();
                    let (mut mid, mut amax) = (vec![f32::NAN; m * n1], vec![f32::NAN; row_max_scratch_len(m, n1)]);
                    p1.matmul_operand_then_amax(par, &a, Some(&b1), &Epilogue::GeluRounded, &mut mid, n1, &mut amax).unwrap();
                    let what = format!("{} -> {} ({m}, {k}, {n1}, {n2})", k1.name(), k2.name());
                    assert_bits(&mid, &want_mid, &what);
                    for (r, row) in want_mid.chunks(n1).enumerate() {
                        let own = row.iter().fold(0f32, |a, v| a.max(v.abs()));
                        assert_eq!(amax[r].to_bits(), own.to_bits(), "{what}: row {r}'s maximum");
                    }
                    let a2 = p2.pack_rows_with_max(par, &mid, m, &amax, &mut s).unwrap();
                    assert_eq!(a2.shape(), (m, n1));
                    let (mut got_x, mut got_y) = (x0.clone(), vec![-7.0f32; m * ldy]);
                    p2.matmul_operand_then(par, &a2, Some(&b2), &Epilogue::scaled_residual(&mut got_x, n2 + 2, &gamma), &mut got_y, ldy).unwrap();
                    assert_bits(&got_y, &want_y, &what);
                    assert_bits(&got_x, &want_x, &what);
                    runs += 1;
                }
            }
        }
    }
    assert!(runs >= MLP_SHAPES.len() * 2, "the scalar kernel must always run");
}

#[test]
fn mismatched_operands_and_short_buffers_are_refused_with_clear_errors() {
    let mut rng = Rng(3);
    let cpu = Cpu::SCALAR;
    let (bk, ik) = (Bf16Isa::Scalar.kernel(&cpu).unwrap(), I8Isa::Scalar.kernel(&cpu).unwrap());
    let (mut l1, mut l2) = (Layer::new(&mut rng, 40, 70), Layer::new(&mut rng, 40, 70));
    let (pb, pi) = (l1.bf16(&bk), l2.i8(&ik));
    let x = rng.vec(3 * 70, 1.0);
    let rows = |r: usize, emit: &mut dyn FnMut(usize, &[f32])| emit(0, &x[r * 70..(r + 1) * 70]);
    let (mut sb, mut si) = (vec![0f32; pb.operand_scratch_len(3)], vec![0f32; pi.operand_scratch_len(3)]);
    let mut y = vec![0f32; 3 * 40];

    let odd = |r: usize, emit: &mut dyn FnMut(usize, &[f32])| {
        emit(0, &x[r * 70..r * 70 + 10]);
        emit(10, &x[r * 70 + 10..(r + 1) * 70]);
    };
    for p in [&pb, &pi] {
        let mut s = vec![0f32; p.operand_scratch_len(3)];
        let e = p.pack_operand(&Sequential, 3, 70, &odd, &mut s).unwrap_err();
        assert_eq!(e.to_string(), "bad input: lowp::operand: a row producer's segments must start at multiples of 64 values, within K");
    }
    let e = pb.pack_operand(&Sequential, 3, 69, &rows, &mut sb).unwrap_err();
    assert_eq!(e.to_string(), "bad input: lowp::operand: row width differs from the weights' K");
    let short = pb.operand_scratch_len(3) - 1;
    let e = pb.pack_operand(&Sequential, 3, 70, &rows, &mut sb[..short]).unwrap_err();
    assert_eq!(e, Error::BufferTooSmall { what: "lowp::operand: scratch", needed: short as u64 + 1, got: short as u64 });

    let ai: Operand<'_> = pi.pack_operand(&Sequential, 3, 70, &rows, &mut si).unwrap();
    let e = pb.matmul_operand_then(&Sequential, &ai, None, &Epilogue::None, &mut y, 40).unwrap_err();
    assert_eq!(e.to_string(), "bad input: lowp::operand: activations converted for another kernel's precision or layout");
    let e = pi.matmul_operand_then(&Sequential, &ai, None, &Epilogue::None, &mut y[..119], 40).unwrap_err();
    assert_eq!(e.to_string(), "lowp: output too small: needs 120, got 119");
    let (mut dst, mut line) = (vec![0f32; 4096], vec![0f32; 40]);
    let e = pi.matmul_operand_into(&Sequential, &ai, None, &Epilogue::Gelu, &pb, &mut dst, &mut line).unwrap_err();
    assert_eq!(e.to_string(), "bad input: lowp::operand: a GEMM writes the next one's operand in bf16 only");

    let ab = pb.pack_operand(&Sequential, 3, 70, &rows, &mut sb).unwrap();
    // This layer's N is 40; `pb` as the next layer wants K = 70.
    let e = pb.matmul_operand_into(&Sequential, &ab, None, &Epilogue::Gelu, &pb, &mut dst, &mut line).unwrap_err();
    assert_eq!(e.to_string(), "bad input: lowp::operand: the next layer's K differs from this layer's N");
    let mut l4 = Layer::new(&mut rng, 8, 40);
    let next = l4.bf16(&bk);
    let e = pb.matmul_operand_into(&Sequential, &ab, None, &Epilogue::Gelu, &next, &mut dst, &mut line[..39]).unwrap_err();
    assert_eq!(e.to_string(), "lowp::operand: line too small: needs 40, got 39");
    let need = next.operand_scratch_len(3);
    let e = pb.matmul_operand_into(&Sequential, &ab, None, &Epilogue::Gelu, &next, &mut dst[..need - 1], &mut line).unwrap_err();
    assert_eq!(e, Error::BufferTooSmall { what: "lowp::operand: next operand", needed: need as u64, got: need as u64 - 1 });
    // Row maxima: int8 only, and a slot for each row's every 32-column segment.
    let mut amax = vec![0f32; row_max_scratch_len(3, 40)];
    assert_eq!(amax.len(), 6);
    let e = pb.matmul_operand_then_amax(&Sequential, &ab, None, &Epilogue::None, &mut y, 40, &mut amax).unwrap_err();
    assert_eq!(e.to_string(), "bad input: lowp::operand: row maxima are recorded for int8 layers only");
    let e = pi.matmul_operand_then_amax(&Sequential, &ai, None, &Epilogue::None, &mut y, 40, &mut amax[..5]).unwrap_err();
    assert_eq!(e.to_string(), "lowp::operand: row maxima too small: needs 6, got 5");
    let e = pb.pack_rows_with_max(&Sequential, &x, 3, &amax, &mut vec![0f32; pb.operand_scratch_len(3)]).unwrap_err();
    assert_eq!(e.to_string(), "bad input: lowp::operand: rows with known maxima are quantised for int8 layers only");
    let mut si2 = vec![0f32; pi.operand_scratch_len(3)];
    let e = pi.pack_rows_with_max(&Sequential, &x[..209], 3, &amax, &mut si2).unwrap_err();
    assert_eq!(e.to_string(), "lowp: input rows too small: needs 210, got 209");
    let e = pi.pack_rows_with_max(&Sequential, &x, 3, &amax[..2], &mut si2).unwrap_err();
    assert_eq!(e.to_string(), "lowp::operand: row maxima too small: needs 3, got 2");
    let short = pi.operand_scratch_len(3) - 1;
    let e = pi.pack_rows_with_max(&Sequential, &x, 3, &amax, &mut si2[..short]).unwrap_err();
    assert_eq!(e, Error::BufferTooSmall { what: "lowp::operand: scratch", needed: short as u64 + 1, got: short as u64 });
    // An operand of another layout (row-major for the scalar kernel) is refused by a tiled one.
    if let Some(amx) = Bf16Isa::AmxBf16.kernel(&ivggt_cli::cpu::detect()) {
        let mut l5 = Layer::new(&mut rng, 40, 70);
        let pa = l5.bf16(&amx);
        let e = pa.matmul_operand_then(&Sequential, &ab, None, &Epilogue::None, &mut y, 40).unwrap_err();
        assert_eq!(e.to_string(), "bad input: lowp::operand: activations converted for another kernel's precision or layout");
    }
}
