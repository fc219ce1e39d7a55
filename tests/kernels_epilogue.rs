//! GEMM epilogues (`kernels::epilogue`): the fused GELU and LayerScaled residual add must give
//! exactly (bit for bit) what the product followed by a separate pass gives, on every GEMM
//! path, thread count, task order and awkward shape (tails, K > KC, N > NC, M > MC), touch no
//! padding, and reject short buffers before writing anything.

use ivggt_core::kernels::act;
use ivggt_core::kernels::dispatch::ComputeContext;
use ivggt_core::kernels::lowp::{self, PackedGemm};
use ivggt_core::kernels::epilogue::{linear_then, Epilogue};
use ivggt_core::kernels::gemm::{gemm_scratch_len, matmul_fused_with, matmul_with, Dense, GemmPath};
use ivggt_core::kernels::linear::{linear, linear_scratch_len};
use ivggt_core::weights::{Linear, Matrix, WeightData};
use ivggt_core::{Error, Parallel, Sequential};
use ivggt_suite::rng::Rng;

/// Runs tasks in reverse order, so no result may depend on the order tasks finish in.
struct Reverse(usize);
impl Parallel for Reverse {
    fn threads(&self) -> usize {
        self.0
    }
    fn run(&self, tasks: usize, job: &(dyn Fn(usize) + Sync)) {
        for t in (0..tasks).rev() {
            job(t);
        }
    }
}

fn paths() -> Vec<GemmPath> {
    GemmPath::ALL.into_iter().filter(|p| p.is_available()).collect()
}

/// (m, k, n): one and three rows (the camera head; few-row products skip packing, here also
/// split over tasks), tails of every micro-tile, K > KC = 512, N > NC = 256, M > MC = 1056.
const SHAPES: &[(usize, usize, usize)] = &[(1, 9, 9), (1, 1030, 300), (3, 64, 700), (7, 17, 33), (37, 1030, 70), (30, 50, 450), (1100, 27, 20)];

#[derive(Clone, Copy, Debug)]
enum Kind {
    Gelu,
    Residual,
}

#[test]
fn fused_epilogues_equal_product_then_pass_bit_for_bit() {
    let mut rng = Rng(0x2545f4914f6cdd1d);
    let pools: Vec<(String, Box<dyn Parallel>)> = vec![
        ("1 thread".into(), ivggt_cli::exec::executor(1).unwrap()),
        ("2 threads".into(), ivggt_cli::exec::executor(2).unwrap()),
        ("3 threads".into(), ivggt_cli::exec::executor(3).unwrap()),
        ("3 reversed".into(), Box::new(Reverse(3))),
    ];
    let mut checked = 0;
    for &(m, k, n) in SHAPES {
        let wv = rng.vec(n * k, 0.5);
        let w = Matrix { data: WeightData::F32(&wv), rows: n, cols: k, k_major: false };
        let a = rng.vec(m * k, 1.5);
        let bias = rng.vec(n, 1.0);
        let gamma = rng.vec(n, 0.3);
        let lx = n + 1;
        let x0 = rng.vec((m - 1) * lx + n, 2.0);
        for kind in [Kind::Gelu, Kind::Residual] {
            for ldy in [n, n + 3] {
                for path in paths() {
                    for (name, par) in &pools {
                        let threads = par.threads();
                        let mut scratch = vec![0.0f32; gemm_scratch_len(threads)];
                        let src = Dense::new(&a, m, k);
                        // Reference: the plain product, then the elementwise pass by hand.
                        let mut want = vec![f32::NAN; (m - 1) * ldy + n];
                        matmul_with(path, par.as_ref(), &src, &w, Some(&bias), &mut want, ldy, &mut scratch).unwrap();
                        let mut want_x = x0.clone();
                        for r in 0..m {
                            let yr = &mut want[r * ldy..r * ldy + n];
                            match kind {
                                Kind::Gelu => act::gelu(yr),
                                Kind::Residual => {
                                    for j in 0..n {
                                        want_x[r * lx + j] += gamma[j] * yr[j];
                                    }
                                }
                            }
                        }
                        let mut y = vec![f32::NAN; (m - 1) * ldy + n];
                        let mut x = x0.clone();
                        {
                            let ep = match kind {
                                Kind::Gelu => Epilogue::Gelu,
                                Kind::Residual => Epilogue::scaled_residual(&mut x, lx, &gamma),
                            };
                            matmul_fused_with(path, par.as_ref(), &src, &w, Some(&bias), &ep, &mut y, ldy, &mut scratch).unwrap();
                        }
                        let ctx = format!("{path:?} {kind:?} {name} m={m} k={k} n={n} ldy={ldy}");
                        for (i, (g, e)) in y.iter().zip(&want).enumerate() {
                            assert!(g.to_bits() == e.to_bits() || (g.is_nan() && e.is_nan()), "{ctx}: y[{i}] = {g}, want {e}");
                            if i % ldy >= n {
                                assert!(g.is_nan(), "{ctx}: wrote padding y[{i}]");
                            }
                        }
                        for (i, (g, e)) in x.iter().zip(&want_x).enumerate() {
                            assert_eq!(g.to_bits(), e.to_bits(), "{ctx}: x[{i}] = {g}, want {e}");
                        }
                        if matches!(kind, Kind::Residual) {
                            // The padding column of the residual stream stays as it was.
                            for r in 0..m - 1 {
                                assert_eq!(x[r * lx + n].to_bits(), x0[r * lx + n].to_bits(), "{ctx}: residual padding row {r}");
                            }
                        }
                        checked += 1;
                    }
                }
            }
        }
    }
    assert!(checked >= SHAPES.len() * 2 * 2 * pools.len());
}

#[test]
fn unfused_pass_and_k_zero_match_the_fused_result() {
    let mut rng = Rng(99);
    let (m, k, n) = (45, 70, 40);
    let wv = rng.vec(n * k, 0.5);
    let w = Matrix { data: WeightData::F32(&wv), rows: n, cols: k, k_major: false };
    let a = rng.vec(m * k, 1.0);
    let gamma = rng.vec(n, 0.5);
    let x0 = rng.vec(m * n, 1.0);
    let par = ivggt_cli::exec::executor(2).unwrap();
    let mut scratch = vec![0.0f32; gemm_scratch_len(2)];
    let src = Dense::new(&a, m, k);

    let (mut x_fused, mut x_pass) = (x0.clone(), x0.clone());
    let mut y = vec![0.0f32; m * n];
    matmul_fused_with(GemmPath::Scalar, par.as_ref(), &src, &w, None, &Epilogue::scaled_residual(&mut x_fused, n, &gamma), &mut y, n, &mut scratch).unwrap();
    let mut y2 = vec![0.0f32; m * n];
    matmul_with(GemmPath::Scalar, par.as_ref(), &src, &w, None, &mut y2, n, &mut scratch).unwrap();
    Epilogue::scaled_residual(&mut x_pass, n, &gamma).apply_rows(par.as_ref(), &mut y2, m, n, n).unwrap();
    assert_eq!(x_fused, x_pass);
    assert_ne!(x_fused, x0);

    // K = 0: the output is the bias, and the epilogue still runs on it.
    let b = [1.0f32, -2.0, 0.5];
    let empty: [f32; 0] = [];
    let w0 = Matrix { data: WeightData::F32(&empty), rows: 3, cols: 0, k_major: false };
    let mut y0 = [f32::NAN; 6];
    let src0 = Dense { data: &empty, rows: 2, cols: 0, stride: 0 };
    matmul_fused_with(GemmPath::Scalar, &Sequential, &src0, &w0, Some(&b), &Epilogue::Gelu, &mut y0, 3, &mut scratch).unwrap();
    let mut g = b;
    act::gelu(&mut g);
    assert_eq!(y0, [g[0], g[1], g[2], g[0], g[1], g[2]]);
}

#[test]
fn packed_layers_take_linear_then_the_pass() {
    let mut rng = Rng(5);
    let (m, k, n) = (20, 64, 48);
    let q: Vec<i8> = (0..n * k).map(|_| (rng.next() * 127.0) as i8).collect();
    let scale: Vec<f32> = (0..n).map(|_| 0.004).collect();
    let b = rng.vec(n, 0.2);
    let w = Matrix { data: WeightData::I8 { q: &q, scale: &scale }, rows: n, cols: k, k_major: false };
    let ctx = ComputeContext::scalar();
    let (qn, sn) = lowp::packed_i8_len(n, k);
    let (mut pq, mut ps) = (vec![0i8; qn], vec![0i32; sn]);
    let packed = lowp::pack_i8_for(ctx.gemm_i8(), &w, &mut pq, &mut ps).unwrap();
    let x = rng.vec(m * k, 1.0);
    let par = ivggt_cli::exec::executor(2).unwrap();
    let mut scratch = vec![0.0f32; linear_scratch_len(m, k, 2).max(lowp::i8_scratch_len(m, k))];
    // Unpacked, GELU is fused into the f32 GEMM's tiles; packed, the int8 kernel runs and then
    // the pass. Either way: that layer's own product, then GELU, bit for bit.
    for lin in [Linear::new(w, Some(&b)), Linear { packed: Some(PackedGemm::I8(packed, *ctx.gemm_i8())), ..Linear::new(w, Some(&b)) }] {
        let mut want = vec![0.0f32; m * n];
        linear(par.as_ref(), &x, m, &lin, &mut want, n, &mut scratch).unwrap();
        act::gelu(&mut want);
        let mut got = vec![0.0f32; m * n];
        linear_then(par.as_ref(), &x, m, &lin, &Epilogue::Gelu, &mut got, n, &mut scratch).unwrap();
        assert_eq!(got, want, "packed: {}", lin.packed.is_some());
    }
}

/// The GELU before a layer is picked by that consumer: the bounded one (< 2⁻¹⁵ relative) when
/// it is packed for int8 (its quantisation step is at least 2⁻⁸ of the row's maximum) or bf16
/// (rounding 2⁻⁹), the exact one when the f32 GEMM reads the values as they are.
#[test]
fn the_gelu_before_a_layer_is_the_bounded_one_only_when_that_layer_is_packed() {
    let mut rng = Rng(8);
    let (k, n) = (64, 32);
    let q: Vec<i8> = (0..n * k).map(|_| (rng.next() * 127.0) as i8).collect();
    let scale = vec![0.004f32; n];
    let wf = rng.vec(n * k, 0.5);
    let wi = Matrix { data: WeightData::I8 { q: &q, scale: &scale }, rows: n, cols: k, k_major: false };
    let wb = Matrix { data: WeightData::F32(&wf), rows: n, cols: k, k_major: false };
    let ctx = ComputeContext::scalar();
    let (qn, sn) = lowp::packed_i8_len(n, k);
    let (mut pq, mut ps) = (vec![0i8; qn], vec![0i32; sn]);
    let pi = lowp::pack_i8_for(ctx.gemm_i8(), &wi, &mut pq, &mut ps).unwrap();
    let mut pb = vec![0u16; lowp::packed_bf16_len(n, k)];
    let pb = lowp::pack_bf16_for(ctx.gemm_bf16(), &wb, &mut pb).unwrap();
    let int8 = Linear { packed: Some(PackedGemm::I8(pi, *ctx.gemm_i8())), ..Linear::new(wi, None) };
    let bf16 = Linear { packed: Some(PackedGemm::Bf16(pb, *ctx.gemm_bf16())), ..Linear::new(wb, None) };
    assert!(matches!(Epilogue::gelu_for(&int8), Epilogue::GeluRounded));
    assert!(matches!(Epilogue::gelu_for(&bf16), Epilogue::GeluRounded));
    assert!(matches!(Epilogue::gelu_for(&Linear::new(wb, None)), Epilogue::Gelu));
    assert!(matches!(Epilogue::gelu_for(&Linear::new(wi, None)), Epilogue::Gelu));
}

#[test]
fn short_gamma_or_residual_is_an_error_before_any_write() {
    let (m, k, n) = (4, 8, 6);
    let wv = vec![0.25f32; n * k];
    let w = Matrix { data: WeightData::F32(&wv), rows: n, cols: k, k_major: false };
    let a = vec![1.0f32; m * k];
    let src = Dense::new(&a, m, k);
    let mut scratch = vec![0.0f32; gemm_scratch_len(1)];
    for path in paths() {
        let mut y = vec![f32::NAN; m * n];
        let mut x = vec![0.0f32; m * n];
        let gamma = vec![1.0f32; n - 1];
        let e = matmul_fused_with(path, &Sequential, &src, &w, None, &Epilogue::scaled_residual(&mut x, n, &gamma), &mut y, n, &mut scratch).unwrap_err();
        assert!(matches!(e, Error::BadInput { what: "epilogue: LayerScale gamma shorter than the output width" }), "{path:?}: {e:?}");
        assert!(y.iter().all(|v| v.is_nan()), "{path:?}: wrote y before failing");

        let gamma = vec![1.0f32; n];
        let mut x = vec![0.0f32; m * n - 1];
        let e = matmul_fused_with(path, &Sequential, &src, &w, None, &Epilogue::scaled_residual(&mut x, n, &gamma), &mut y, n, &mut scratch).unwrap_err();
        assert!(
            matches!(e, Error::BufferTooSmall { what: "epilogue residual", needed, got } if needed == (m * n) as u64 && got == (m * n - 1) as u64),
            "{path:?}: {e:?}"
        );
        assert!(y.iter().all(|v| v.is_nan()) && x.iter().all(|v| *v == 0.0), "{path:?}: wrote before failing");

        // A residual stride narrower than the output would alias rows.
        let mut x = vec![0.0f32; m * n];
        let e = matmul_fused_with(path, &Sequential, &src, &w, None, &Epilogue::scaled_residual(&mut x, n - 1, &gamma), &mut y, n, &mut scratch).unwrap_err();
        assert!(matches!(e, Error::BufferTooSmall { what: "epilogue residual", .. }), "{path:?}: {e:?}");
    }
    // The unfused pass checks its output too.
    let mut y = vec![0.0f32; m * n - 1];
    let e = Epilogue::Gelu.apply_rows(&Sequential, &mut y, m, n, n).unwrap_err();
    assert!(matches!(e, Error::BufferTooSmall { what: "epilogue output", .. }), "{e:?}");
}
