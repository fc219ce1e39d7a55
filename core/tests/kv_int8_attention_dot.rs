//! Attention over int8 KV pages on the int8 dot-product paths (`kernels::attention::int8_dot`):
//! - every SIMD path (AVX512-VNNI, AVX-VNNI, SDOT) bit-identical to the scalar path, on the
//!   arena's paged layout and a strided one, ragged key counts, several blocks, 1 and 2 threads,
//!   both P·V arithmetics;
//! - the scalar path within a bound derived from its arithmetic, against an f64 model with the
//!   queries quantised as documented and QK in exact integers (so only the P quantisation, which
//!   the bound covers exactly, and f32 rounding remain);
//! - against the f32 kernel on the dequantised pages, within the query rounding's and the P
//!   quantisation's derived bounds;
//! - `attention` takes the dot path for int8 pages where the CPU has one, and only then;
//! - refusals, and the scratch fitting the f32 kernel's.
//!
//! On aarch64 CI runs these under qemu twice (plain: scalar only; `+dotprod`: SDOT too). Each
//! test prints the paths this CPU could not run.

use ivggt_core::kernels::attention::{attention, attention_isa, attention_scratch_len, Heads, Isa, KvBlock, KvData};
use ivggt_core::kernels::attention::int8_dot::{attention_i8, attention_i8_scratch_len, DotIsa, Pv};
use ivggt_core::kernels::kv_int8::{dequantise_row, quantise_row};
use ivggt_core::{Error, Parallel, Sequential};
use half::f16;

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// Each task on its own OS thread (real concurrency on the scratch and output splits).
struct Threads(usize);
impl Parallel for Threads {
    fn threads(&self) -> usize {
        self.0
    }
    fn run(&self, tasks: usize, job: &(dyn Fn(usize) + Sync)) {
        std::thread::scope(|s| {
            for t in 0..tasks {
                s.spawn(move || job(t));
            }
        });
    }
}

fn pars() -> Vec<Box<dyn Parallel>> {
    vec![Box::new(Sequential), Box::new(Threads(2))]
}

fn available() -> Vec<DotIsa> {
    let (yes, no): (Vec<DotIsa>, Vec<DotIsa>) = DotIsa::ALL.into_iter().partition(|i| i.is_available());
    if !no.is_empty() {
        eprintln!("int8 dot paths this CPU/build cannot run (not tested here): {no:?}");
    }
    yes
}

/// One block: K bytes and scales, V bytes and scales, length, token stride, head stride.
type Block = (Vec<i8>, Vec<f32>, Vec<i8>, Vec<f32>, usize, usize, usize);

/// int8 KV in blocks, with the dequantised values `[t][h][e]` and the raw rows.
struct Kv {
    heads: usize,
    d: usize,
    /// Per block: K and V bytes, their scales, length, token and head stride.
    blocks: Vec<Block>,
    /// Per key, dequantised `[t][h][e]`, and the stored `(scale, row)` per (t, h).
    k: Vec<f32>,
    v: Vec<f32>,
    krows: Vec<(f32, Vec<i8>)>,
    vrows: Vec<(f32, Vec<i8>)>,
    /// Chunk index of each key (a block's keys in runs of 64, blocks in order).
    chunk: Vec<usize>,
}

impl Kv {
    /// `paged`: the arena's pages (`[h][64][d]` rows, unused rows' scales NaN); else one
    /// strided block per length (`[t][h][d]`, token stride `heads · d`).
    fn new(rng: &mut Rng, lens: &[usize], heads: usize, d: usize, paged: bool) -> Kv {
        let nk: usize = lens.iter().sum();
        let mut kv = Kv { heads, d, blocks: vec![], k: vec![0.0; nk * heads * d], v: vec![0.0; nk * heads * d], krows: vec![(0.0, vec![]); nk * heads], vrows: vec![(0.0, vec![]); nk * heads], chunk: vec![] };
        let mut t0 = 0;
        let mut chunk = 0;
        for &len in lens {
            let cap = if paged { 64 } else { len };
            let (ts, hs) = if paged { (d, 64 * d) } else { (heads * d, d) };
            let rows = heads * cap;
            let (mut kq, mut vq) = (vec![99i8; rows * d], vec![99i8; rows * d]);
            let (mut ks, mut vs) = (vec![f32::NAN; rows], vec![f32::NAN; rows]);
            for t in 0..len {
                for h in 0..heads {
                    let o = t * ts + h * hs;
                    let r = o / d;
                    // Keys of varied magnitude per row, so the scores spread.
                    let amp = 1.0 + 2.0 * (rng.next() + 1.0);
                    let kx: Vec<f32> = (0..d).map(|_| rng.next() * amp).collect();
                    let vx: Vec<f32> = (0..d).map(|_| rng.next()).collect();
                    ks[r] = quantise_row(&kx, &mut kq[o..o + d]);
                    vs[r] = quantise_row(&vx, &mut vq[o..o + d]);
                    let g = ((t0 + t) * heads + h) * d;
                    dequantise_row(&kq[o..o + d], ks[r], &mut kv.k[g..g + d]);
                    dequantise_row(&vq[o..o + d], vs[r], &mut kv.v[g..g + d]);
                    kv.krows[(t0 + t) * heads + h] = (ks[r], kq[o..o + d].to_vec());
                    kv.vrows[(t0 + t) * heads + h] = (vs[r], vq[o..o + d].to_vec());
                }
                kv.chunk.push(chunk + t / 64);
            }
            chunk += len.div_ceil(64);
            kv.blocks.push((kq, ks, vq, vs, len, ts, hs));
            t0 += len;
        }
        kv
    }

    fn views(&self) -> Vec<KvBlock<'_>> {
        self.blocks
            .iter()
            .map(|(kq, ks, vq, vs, len, ts, hs)| KvBlock {
                k: KvData::I8 { q: kq, scale: ks },
                v: KvData::I8 { q: vq, scale: vs },
                len: *len,
                token_stride: *ts,
                head_stride: *hs,
            })
            .collect()
    }

    fn nk(&self) -> usize {
        self.chunk.len()
    }
}

fn run_i8(isa: DotIsa, pv: Pv, par: &dyn Parallel, kv: &Kv, q: &[f32], nq: usize) -> Vec<f32> {
    let (heads, d) = (kv.heads, kv.d);
    let w = heads * d;
    let mut out = vec![f32::NAN; nq * w];
    let mut s = vec![f32::NAN; attention_i8_scratch_len(par.threads(), d)];
    let views = kv.views();
    attention_i8(isa, pv, par, Heads { n: nq, heads, head_dim: d }, q, w, &&views[..], &mut out, w, &mut s).unwrap();
    out
}

/// Per (query, head, element): the exact-arithmetic output with quantised queries and f64
/// softmax, the derived bound on the P quantisation's error (`Pv::Int8`), and the derived bound
/// on the query rounding's effect (against unquantised queries).
struct Model {
    out: Vec<f64>,
    p_bound: Vec<f64>,
    q_bound: Vec<f64>,
}

fn model(kv: &Kv, q: &[f32], nq: usize) -> Model {
    let (heads, d, nk) = (kv.heads, kv.d, kv.nk());
    let n = nq * heads * d;
    let mut m = Model { out: vec![0.0; n], p_bound: vec![0.0; n], q_bound: vec![0.0; n] };
    let c = 1.0 / (d as f64).sqrt();
    let chunks = kv.chunk.last().map_or(0, |c| c + 1);
    for i in 0..nq {
        for h in 0..heads {
            let qi = &q[(i * heads + h) * d..][..d];
            let mut q8 = vec![0i8; d];
            let sq = quantise_row(qi, &mut q8) as f64;
            let mut s = vec![0f64; nk];
            let mut delta = 0f64;
            for (j, sj) in s.iter_mut().enumerate() {
                let kr = &kv.k[(j * heads + h) * d..][..d];
                let (sk, k8) = &kv.krows[j * heads + h];
                let sk = *sk as f64;
                let dot: i64 = q8.iter().zip(k8).map(|(a, b)| *a as i64 * *b as i64).sum();
                *sj = dot as f64 * sq * sk * c;
                let exact: f64 = qi.iter().zip(kr).map(|(a, b)| *a as f64 * *b as f64).sum::<f64>() * c;
                delta = delta.max((*sj - exact).abs());
            }
            let mx = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let wts: Vec<f64> = s.iter().map(|x| (x - mx).exp()).collect();
            let l: f64 = wts.iter().sum();
            let base = (i * heads + h) * d;
            let vmax = (0..nk).map(|j| kv.v[(j * heads + h) * d..][..d].iter().fold(0f64, |a, b| a.max(b.abs() as f64))).fold(0f64, f64::max);
            for e in 0..d {
                let mut o = 0f64;
                for (j, wj) in wts.iter().enumerate() {
                    o += wj * kv.v[(j * heads + h) * d + e] as f64;
                }
                m.out[base + e] = o / l;
                m.q_bound[base + e] = ((2.0 * delta).exp() - 1.0) * vmax;
            }
            // Per chunk: weights rounded to σ_c/2, σ_c = max_j w_j s_v,j / 255 (final scale).
            for ch in 0..chunks {
                let js: Vec<usize> = (0..nk).filter(|&j| kv.chunk[j] == ch).collect();
                let sigma = js.iter().map(|&j| wts[j] * kv.vrows[j * heads + h].0 as f64).fold(0f64, f64::max) / 255.0;
                for e in 0..d {
                    let sum8: f64 = js.iter().map(|&j| (kv.vrows[j * heads + h].1[e] as f64).abs()).sum();
                    m.p_bound[base + e] += sigma / 2.0 * sum8 / l;
                }
            }
        }
    }
    m
}

fn queries(rng: &mut Rng, nq: usize, heads: usize, d: usize) -> Vec<f32> {
    (0..nq * heads * d).map(|_| rng.next() * 1.5).collect()
}

/// (key lengths per block, heads, head_dim, queries): one key, ragged chunks (not multiples of
/// 4 or 64), several blocks and groups, d not a multiple of 16, d above 64.
const CASES: [(&[usize], usize, usize, usize); 6] = [
    (&[1], 2, 64, 1),
    (&[64, 64, 37], 3, 64, 70),
    (&[200], 2, 64, 17),
    (&[5, 130, 2], 1, 8, 5),
    (&[64, 61], 2, 20, 33),
    (&[99], 1, 128, 16),
];

#[test]
fn every_dot_path_is_bit_identical_to_the_scalar_path() {
    let mut rng = Rng(11);
    let isas = available();
    for (lens, heads, d, nq) in CASES {
        for paged in [true, false] {
            if paged && lens.iter().any(|&l| l > 64) {
                continue; // a page holds 64 tokens
            }
            let kv = Kv::new(&mut rng, lens, heads, d, paged);
            let q = queries(&mut rng, nq, heads, d);
            for pv in [Pv::Int8, Pv::F32] {
                let want = run_i8(DotIsa::Scalar, pv, &Sequential, &kv, &q, nq);
                assert!(want.iter().all(|v| v.is_finite()));
                for &isa in &isas {
                    for par in pars() {
                        let got = run_i8(isa, pv, par.as_ref(), &kv, &q, nq);
                        let same = got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits());
                        assert!(same, "{isa:?} {pv:?} lens {lens:?} heads {heads} d {d} nq {nq} paged {paged} {} threads: not bit-identical to the scalar path", par.threads());
                    }
                }
            }
        }
    }
}

#[test]
fn the_scalar_path_is_within_the_derived_bound_of_its_arithmetic() {
    let mut rng = Rng(12);
    for (lens, heads, d, nq) in CASES {
        let kv = Kv::new(&mut rng, lens, heads, d, false);
        let q = queries(&mut rng, nq, heads, d);
        let m = model(&kv, &q, nq);
        for pv in [Pv::Int8, Pv::F32] {
            let got = run_i8(DotIsa::Scalar, pv, &Sequential, &kv, &q, nq);
            let (mut worst, mut worst_bound) = (0f64, 0f64);
            for (x, ((r, pb), _)) in got.iter().zip(m.out.iter().zip(&m.p_bound).zip(&m.q_bound)) {
                // f32 rounding of the scores, exponentials and sums: 1e-5 (the f32 kernel's own
                // tolerance against f64) on top of the exact P-quantisation bound.
                let bound = if pv == Pv::Int8 { *pb } else { 0.0 } + 1e-5;
                let err = (*x as f64 - r).abs();
                assert!(err <= bound, "{pv:?} lens {lens:?} heads {heads} d {d}: error {err:e} > bound {bound:e}");
                worst = worst.max(err);
                worst_bound = worst_bound.max(bound);
            }
            eprintln!("scalar {pv:?} lens {lens:?} d {d}: worst error {worst:.2e} (largest bound {worst_bound:.2e})");
        }
    }
}

#[test]
fn dot_attention_is_within_the_rounding_bounds_of_f32_attention_on_dequantised_pages() {
    let mut rng = Rng(13);
    let isas = available();
    for (lens, heads, d, nq) in CASES {
        let kv = Kv::new(&mut rng, lens, heads, d, false);
        let q = queries(&mut rng, nq, heads, d);
        let m = model(&kv, &q, nq);
        let w = heads * d;
        let mut f32_out = vec![0f32; nq * w];
        let mut s = vec![0f32; attention_scratch_len(1, d)];
        let views = kv.views();
        attention_isa(Isa::Portable, &Sequential, Heads { n: nq, heads, head_dim: d }, &q, w, &&views[..], &mut f32_out, w, &mut s).unwrap();
        for &isa in &isas {
            for pv in [Pv::Int8, Pv::F32] {
                let got = run_i8(isa, pv, &Threads(2), &kv, &q, nq);
                let (mut worst, mut mean) = (0f64, 0f64);
                for (k, (x, r)) in got.iter().zip(&f32_out).enumerate() {
                    let pb = if pv == Pv::Int8 { m.p_bound[k] } else { 0.0 };
                    let bound = m.q_bound[k] + pb + 2e-5;
                    let err = (*x as f64 - *r as f64).abs();
                    assert!(err <= bound, "{isa:?} {pv:?} lens {lens:?} d {d}: {x} vs f32 {r}: error {err:e} > bound {bound:e}");
                    worst = worst.max(err);
                    mean += err / got.len() as f64;
                }
                eprintln!("{isa:?} {pv:?} lens {lens:?} d {d}: against f32 attention max {worst:.2e} mean {mean:.2e}");
            }
        }
    }
}

/// Zero keys make every score 0 and every weight exactly 1, so the P·V step alone decides the
/// output: per chunk `u_j = (s_v,j · 255 / max s_v + 0.5) as u8`, `o = o · 1 + (Σ_j u_j v8_je)
/// · (max s_v / 255)`, then `o / n` — written out here in the same f32 operations, so every path
/// must match it bit for bit (rounding, scale and the ragged last chunk included).
#[test]
fn int8_pv_is_exactly_the_documented_weight_quantisation() {
    let mut rng = Rng(16);
    let (heads, d, nq) = (2usize, 16usize, 20usize);
    let lens = [64usize, 37];
    let mut kv = Kv::new(&mut rng, &lens, heads, d, true);
    for b in &mut kv.blocks {
        b.0.fill(0);
        b.1.iter_mut().for_each(|s| *s = if s.is_nan() { f32::NAN } else { 0.0 });
    }
    let q = queries(&mut rng, nq, heads, d);
    let n = lens.iter().sum::<usize>() as f32;
    let mut want = vec![0f32; nq * heads * d];
    for h in 0..heads {
        let mut o = vec![0f32; d];
        for (bi, &len) in lens.iter().enumerate() {
            let (_, _, vq, vs, _, ts, hs) = &kv.blocks[bi];
            let rows: Vec<usize> = (0..len).map(|t| t * ts + h * hs).collect();
            let pmax = rows.iter().map(|&o| vs[o / d]).fold(0f32, |a, b| if b > a { b } else { a });
            let inv = 255.0 / pmax;
            let u: Vec<i32> = rows.iter().map(|&o| (vs[o / d] * inv + 0.5) as u8 as i32).collect();
            for (e, oe) in o.iter_mut().enumerate() {
                let acc: i32 = rows.iter().zip(&u).map(|(&r, &u)| u * vq[r + e] as i32).sum();
                *oe = *oe * 1.0 + acc as f32 * (pmax / 255.0);
            }
        }
        for i in 0..nq {
            for e in 0..d {
                want[(i * heads + h) * d + e] = o[e] * (1.0 / n);
            }
        }
    }
    for isa in available() {
        let got = run_i8(isa, Pv::Int8, &Threads(2), &kv, &q, nq);
        for (k, (a, b)) in got.iter().zip(&want).enumerate() {
            assert_eq!(a.to_bits(), b.to_bits(), "{isa:?} element {k}: {a} vs {b}");
        }
    }
}

#[test]
fn attention_takes_the_dot_path_for_int8_pages_where_the_cpu_has_one() {
    let mut rng = Rng(14);
    let (heads, d, nq) = (2usize, 64usize, 40usize);
    let kv = Kv::new(&mut rng, &[64, 64, 9], heads, d, true);
    let q = queries(&mut rng, nq, heads, d);
    let w = heads * d;
    let shape = Heads { n: nq, heads, head_dim: d };
    // The callers' scratch size, the f32 kernel's.
    let mut s = vec![0f32; attention_scratch_len(2, d)];
    let views = kv.views();
    let mut got = vec![0f32; nq * w];
    attention(&Threads(2), shape, &q, w, &&views[..], &mut got, w, &mut s).unwrap();
    let want = match DotIsa::best() {
        Some(isa) => {
            eprintln!("attention on int8 pages runs {} here", isa.name());
            run_i8(isa, Pv::Int8, &Sequential, &kv, &q, nq)
        }
        None => {
            eprintln!("no int8 dot path here: attention dequantises int8 pages per chunk");
            let mut o = vec![0f32; nq * w];
            attention_isa(Isa::best(), &Sequential, shape, &q, w, &&views[..], &mut o, w, &mut s).unwrap();
            o
        }
    };
    assert!(got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()));
    // A mix of int8 and f16 blocks is the f32 kernel's, whatever the CPU.
    let k16: Vec<f16> = kv.k[..64 * w].iter().map(|x| f16::from_f32(*x)).collect();
    let v16: Vec<f16> = kv.v[..64 * w].iter().map(|x| f16::from_f32(*x)).collect();
    let mixed = [views[0], KvBlock { k: KvData::F16(&k16), v: KvData::F16(&v16), len: 64, token_stride: w, head_stride: d }];
    let mut a = vec![0f32; nq * w];
    let mut b = vec![0f32; nq * w];
    attention(&Sequential, shape, &q, w, &mixed, &mut a, w, &mut s).unwrap();
    attention_isa(Isa::best(), &Sequential, shape, &q, w, &mixed, &mut b, w, &mut s).unwrap();
    assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
    // head_dim not a multiple of 4: the f32 kernel's too.
    let kv6 = Kv::new(&mut rng, &[10], 1, 6, false);
    let q6 = queries(&mut rng, 3, 1, 6);
    let v6 = kv6.views();
    let (mut a, mut b) = (vec![0f32; 18], vec![0f32; 18]);
    let sh = Heads { n: 3, heads: 1, head_dim: 6 };
    attention(&Sequential, sh, &q6, 6, &&v6[..], &mut a, 6, &mut s).unwrap();
    attention_isa(Isa::best(), &Sequential, sh, &q6, 6, &&v6[..], &mut b, 6, &mut s).unwrap();
    assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
}

#[test]
fn bad_calls_are_refused_with_clear_errors() {
    let mut rng = Rng(15);
    let kv = Kv::new(&mut rng, &[10], 1, 8, false);
    let views = kv.views();
    let q = queries(&mut rng, 2, 1, 8);
    let mut out = vec![0f32; 16];
    let mut s = vec![0f32; attention_i8_scratch_len(1, 8)];
    let shape = Heads { n: 2, heads: 1, head_dim: 8 };
    let msg = |r: Result<(), Error>| match r {
        Err(Error::BadInput { what }) => what.to_string(),
        Err(Error::BufferTooSmall { what, needed, got }) => format!("{what}: {needed} > {got}"),
        other => panic!("expected an error, got {other:?}"),
    };
    let k16 = vec![f16::ZERO; 80];
    let f16_block = [KvBlock { k: KvData::F16(&k16), v: KvData::F16(&k16), len: 10, token_stride: 8, head_stride: 8 }];
    assert_eq!(
        msg(attention_i8(DotIsa::Scalar, Pv::Int8, &Sequential, shape, &q, 8, &f16_block, &mut out, 8, &mut s)),
        "attention_i8: KV block is not int8 or shorter than its strides imply"
    );
    let (kq, ks) = (vec![0i8; 79], vec![1f32; 10]);
    let short = [KvBlock { k: KvData::I8 { q: &kq, scale: &ks }, v: KvData::I8 { q: &kq, scale: &ks }, len: 10, token_stride: 8, head_stride: 8 }];
    assert_eq!(
        msg(attention_i8(DotIsa::Scalar, Pv::Int8, &Sequential, shape, &q, 8, &short, &mut out, 8, &mut s)),
        "attention_i8: KV block is not int8 or shorter than its strides imply"
    );
    let six = Heads { n: 2, heads: 1, head_dim: 6 };
    assert_eq!(
        msg(attention_i8(DotIsa::Scalar, Pv::Int8, &Sequential, six, &q, 6, &&views[..], &mut out, 6, &mut s)),
        "attention_i8: head_dim must be a multiple of 4, at most 65536"
    );
    assert_eq!(
        msg(attention_i8(DotIsa::Scalar, Pv::Int8, &Sequential, shape, &q[..15], 8, &&views[..], &mut out, 8, &mut s)),
        "attention: query or output buffer too short"
    );
    let need = attention_i8_scratch_len(1, 8);
    assert_eq!(
        msg(attention_i8(DotIsa::Scalar, Pv::Int8, &Sequential, shape, &q, 8, &&views[..], &mut out, 8, &mut s[..need - 1])),
        format!("attention_i8 scratch: {need} > {}", need - 1)
    );
    for isa in DotIsa::ALL.into_iter().filter(|i| !i.is_available()) {
        assert_eq!(
            msg(attention_i8(isa, Pv::Int8, &Sequential, shape, &q, 8, &&views[..], &mut out, 8, &mut s)),
            "attention_i8: instruction set not supported by this CPU"
        );
    }
    // Callers size scratch by the f32 kernel's formula: it must hold the int8 kernel's too.
    for d in (8..=512).step_by(4) {
        for t in 1..=4 {
            assert!(attention_i8_scratch_len(t, d) <= attention_scratch_len(t, d), "d {d} threads {t}");
        }
    }
}

#[test]
fn the_build_has_the_dot_paths_its_target_promises() {
    available();
    assert!(DotIsa::Scalar.is_available());
    if cfg!(all(target_arch = "aarch64", target_feature = "dotprod")) {
        assert!(DotIsa::Sdot.is_available());
        assert_eq!(DotIsa::best(), Some(DotIsa::Sdot));
    }
    if !cfg!(target_arch = "x86_64") {
        assert!(!DotIsa::Avx512Vnni.is_available() && !DotIsa::AvxVnni.is_available());
    }
    if !cfg!(target_arch = "aarch64") {
        assert!(!DotIsa::Sdot.is_available());
    }
    assert_ne!(DotIsa::best(), Some(DotIsa::Scalar));
}
