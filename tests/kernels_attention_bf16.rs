//! The bf16 attention (`kernels::attention::bf16`) on every path this CPU runs (the portable
//! definition, AVX512-BF16, AMX-BF16), against an exact (f64) softmax attention over the same bf16-rounded
//! operands, within a bound derived from the kernel's arithmetic (see [`bound`]); ragged shapes
//! (queries not a multiple of 16 or 256, keys not a multiple of the 64-key chunk, several
//! blocks, head dimensions that are not a multiple of 32), f32, f16 and int8 pages, the fused-qkv row
//! layout, 1 and 2 threads. Also: the dispatch (one decision for the kernel call and the
//! report), the f32 path unchanged bit for bit, and the exact errors.

use half::{bf16, f16};
use ivggt_core::kernels::attention::bf16::{bf16_bits, exp2_weight, Bf16AttnIsa, Bf16Attention};
use ivggt_core::kernels::attention::int8_dot::DotIsa;
use ivggt_core::kernels::attention::{
    attention, attention_isa, attention_scratch_len, AttentionKernel, AttentionPath, Heads, Isa, KvBlock, KvStorage, KvData,
};
use ivggt_core::kernels::cpu::Cpu;
use ivggt_core::kernels::kv_int8::quantise_row;
use ivggt_core::kernels::dispatch::{Compute, ComputeContext};
use ivggt_core::{Error, Parallel, Sequential};
use ivggt_suite::threads::OsThreads;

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
    fn bits(&mut self) -> u32 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let z = self.0;
        ((z ^ (z >> 29)).wrapping_mul(0xBF58_476D_1CE4_E5B9) >> 32) as u32
    }
    fn vec(&mut self, n: usize, amp: f32) -> Vec<f32> {
        (0..n).map(|_| self.next() * amp).collect()
    }
}

fn cpu() -> Cpu {
    Cpu::detect(ivggt_cli::cpu::request_amx_tiles())
}

/// Every bf16 path this CPU runs; prints the ones it cannot.
fn paths() -> Vec<Bf16Attention> {
    let cpu = cpu();
    Bf16AttnIsa::ALL
        .iter()
        .filter_map(|i| {
            let k = i.kernel(&cpu);
            if k.is_none() {
                eprintln!("bf16 attention path {} not run: this CPU lacks it", i.name());
            }
            k
        })
        .collect()
}

/// Keys and values `[t][h][e]` (f16-representable when stored as f16), stored as head-major
/// pages of `page` tokens (NaN in unused slots) or as token rows `gap` elements apart.
struct Kv {
    k: Vec<f32>,
    v: Vec<f32>,
    heads: usize,
    d: usize,
}

enum Store {
    F32(Vec<(Vec<f32>, Vec<f32>)>),
    F16(Vec<(Vec<f16>, Vec<f16>)>),
    I8(Vec<(Int8Rows, Int8Rows)>),
}

/// One buffer of int8 rows: bytes and one scale per `d` values (the KV arena's layout).
type Int8Rows = (Vec<i8>, Vec<f32>);

/// How the pages store the keys and values.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Pages {
    F32,
    F16,
    I8,
}

impl Pages {
    const ALL: [Pages; 3] = [Pages::F32, Pages::F16, Pages::I8];

    /// `x` (rows of `d`) moved to values this storage holds exactly: f16-rounded, or for
    /// int8 `q · 2ᵏ` per row with one `q = ±127` (so `quantise_row` gives back exactly `q`
    /// and the scale `2ᵏ`, and the reference sees the values the kernel reads).
    fn exact(self, x: Vec<f32>, d: usize) -> Vec<f32> {
        match self {
            Pages::F32 => x,
            Pages::F16 => x.into_iter().map(|v| f16::from_f32(v).to_f32()).collect(),
            Pages::I8 => x
                .chunks(d)
                .flat_map(|row| {
                    let (at, amax) = row.iter().enumerate().fold((0, 0.0f32), |(i, m), (j, v)| if v.abs() > m { (j, v.abs()) } else { (i, m) });
                    let s = if amax == 0.0 { 1.0 } else { 2f32.powi((amax / 127.0).log2().floor() as i32) };
                    let mut q: Vec<f32> = row.iter().map(|v| (v / s).round().clamp(-127.0, 127.0)).collect();
                    q[at] = 127f32.copysign(row[at]);
                    q.into_iter().map(move |v| v * s)
                })
                .collect(),
        }
    }
}

struct Blocks {
    store: Store,
    lens: Vec<usize>,
    token_stride: usize,
    head_stride: usize,
}

impl Blocks {
    fn paged(kv: &Kv, sizes: &[usize], page: usize, pages_as: Pages) -> Blocks {
        let (h, d) = (kv.heads, kv.d);
        let mut pages = Vec::new();
        let mut t0 = 0;
        for &len in sizes {
            let mut kp = vec![f32::NAN; h * page * d];
            let mut vp = vec![f32::NAN; h * page * d];
            for t in 0..len {
                for hh in 0..h {
                    let src = ((t0 + t) * h + hh) * d;
                    let dst = (hh * page + t) * d;
                    kp[dst..dst + d].copy_from_slice(&kv.k[src..src + d]);
                    vp[dst..dst + d].copy_from_slice(&kv.v[src..src + d]);
                }
            }
            pages.push((kp, vp));
            t0 += len;
        }
        Blocks { store: store(pages, pages_as, d), lens: sizes.to_vec(), token_stride: d, head_stride: page * d }
    }

    fn rows(kv: &Kv, sizes: &[usize], gap: usize, pages_as: Pages) -> Blocks {
        let w = kv.heads * kv.d;
        let ts = w + gap;
        let mut blocks = Vec::new();
        let mut t0 = 0;
        for &len in sizes {
            let mut kb = vec![f32::NAN; (len.max(1) - 1) * ts + w];
            let mut vb = kb.clone();
            for t in 0..len {
                kb[t * ts..t * ts + w].copy_from_slice(&kv.k[(t0 + t) * w..(t0 + t + 1) * w]);
                vb[t * ts..t * ts + w].copy_from_slice(&kv.v[(t0 + t) * w..(t0 + t + 1) * w]);
            }
            blocks.push((kb, vb));
            t0 += len;
        }
        Blocks { store: store(blocks, pages_as, kv.d), lens: sizes.to_vec(), token_stride: ts, head_stride: kv.d }
    }

    fn views(&self) -> Vec<KvBlock<'_>> {
        let mk = |i: usize, k, v| KvBlock { k, v, len: self.lens[i], token_stride: self.token_stride, head_stride: self.head_stride };
        match &self.store {
            Store::F32(b) => b.iter().enumerate().map(|(i, (k, v))| mk(i, KvData::F32(k), KvData::F32(v))).collect(),
            Store::F16(b) => b.iter().enumerate().map(|(i, (k, v))| mk(i, KvData::F16(k), KvData::F16(v))).collect(),
            Store::I8(b) => b
                .iter()
                .enumerate()
                .map(|(i, ((kq, ks), (vq, vs)))| mk(i, KvData::I8 { q: kq, scale: ks }, KvData::I8 { q: vq, scale: vs }))
                .collect(),
        }
    }
}

fn store(b: Vec<(Vec<f32>, Vec<f32>)>, pages: Pages, d: usize) -> Store {
    match pages {
        Pages::F32 => Store::F32(b),
        Pages::F16 => {
            let cv = |x: &Vec<f32>| x.iter().map(|v| f16::from_f32(*v)).collect::<Vec<_>>();
            Store::F16(b.iter().map(|(k, v)| (cv(k), cv(v))).collect())
        }
        Pages::I8 => {
            // Every d-long row quantised (unused slots are NaN rows: NaN scales, never read);
            // the values were made exact for it (`Pages::exact`), which this checks.
            let cv = |x: &Vec<f32>| {
                let mut q = vec![0i8; x.len().div_ceil(d) * d];
                let mut padded = x.clone();
                padded.resize(q.len(), 0.0);
                let s: Vec<f32> = padded.chunks(d).zip(q.chunks_mut(d)).map(|(r, q)| quantise_row(r, q)).collect();
                for (i, x) in x.iter().enumerate() {
                    assert!(x.is_nan() || q[i] as f32 * s[i / d] == *x, "{x} not exact in int8");
                }
                q.truncate(x.len());
                (q, s)
            };
            Store::I8(b.iter().map(|(k, v)| (cv(k), cv(v))).collect())
        }
    }
}

fn rb(x: f32) -> f64 {
    bf16::from_f32(x).to_f64()
}

/// γ_n = n·u / (1 − n·u) for f32 (u = 2⁻²⁴).
fn gamma(n: usize) -> f64 {
    let nu = n as f64 * 2f64.powi(-24);
    nu / (1.0 - nu)
}

/// The exact attention over the kernel's rounded operands, and the bound on each output.
///
/// Operands: `q̃ = bf16(q · c)` with the kernel's f32 `c = log2 e / √d`, `k̃`, `ṽ` = bf16; the
/// exact result is `o* = Σ_j w*_j ṽ_j`, `w*_j = 2^{s*_j} / Σ_i 2^{s*_i}`, `s*_j = Σ_e q̃_e k̃_je`.
/// The kernel's weight of key j is `ŵ_j = bf16(p_j) / l`, its f32 steps perturbing it by:
/// - the score sum: `|ŝ_j − s*_j| ≤ E_j = γ_dp · Σ_e |q̃_e k̃_je|` (any order of dp terms);
/// - `s − m` in f32: ≤ u·|s − m| ≤ 100u while `2^{s−m}` is not clamped (clamped weights are
///   below 2⁻¹⁰⁰ and go into the absolute term `N · 2⁻¹⁰⁰ · max|v|`);
/// - the exp2 polynomial (degree 5): relative η ≤ 1e-6 (< 3e-7 with its f32 steps, checked by
///   `the_softmax_exponential_is_within_eta`);
/// - the bf16 rounding of the numerator's weight: 2⁻⁸ (the sum `l` keeps the f32 weights);
/// - the f32 sums of `l` and of `Σ p̃ ṽ` over N keys, with one rescale per chunk (the same
///   factor multiplies both, so only its rounding counts): γ_{N + chunks} each;
/// - `out = acc · (1 / l)`: two roundings.
///
/// Numerator and denominator each move by these factors, so `ŵ_j / w*_j ≤ R` with
/// `R = 2^{2(E + 100u)} (1 + η)² (1 + 2⁻⁸) (1 + γ)² / (1 − γ) (1 + u)²`, and
/// `|o − o*| ≤ (R − 1) · Σ_j w*_j |ṽ_j| + N · 2⁻¹⁰⁰ · max|v| + 1e-30` (the AMX unit flushes
/// subnormal results).
fn reference(q: &[f32], nq: usize, kv: &Kv) -> (Vec<f64>, Vec<f64>) {
    let (h, d) = (kv.heads, kv.d);
    let nk = kv.k.len() / (h * d);
    let dp = d.div_ceil(32) * 32;
    let c = std::f32::consts::LOG2_E / (d as f32).sqrt();
    let u = 2f64.powi(-24);
    let chunks = nk.div_ceil(64) + 8; // blocks may split chunks: generous
    let g = gamma(nk + chunks);
    let kt: Vec<f64> = kv.k.iter().map(|&x| rb(x)).collect();
    let vt: Vec<f64> = kv.v.iter().map(|&x| rb(x)).collect();
    let vmax = vt.iter().fold(0.0f64, |a, b| a.max(b.abs()));
    let mut out = vec![0.0; nq * h * d];
    let mut bound = vec![0.0; nq * h * d];
    let mut s = vec![0.0f64; nk];
    for i in 0..nq {
        for hh in 0..h {
            let qi: Vec<f64> = q[(i * h + hh) * d..][..d].iter().map(|&x| rb(x * c)).collect();
            let mut e_max = 0.0f64;
            for (j, sj) in s.iter_mut().enumerate() {
                let kj = &kt[(j * h + hh) * d..][..d];
                *sj = qi.iter().zip(kj).map(|(a, b)| a * b).sum();
                e_max = e_max.max(gamma(dp) * qi.iter().zip(kj).map(|(a, b)| (a * b).abs()).sum::<f64>());
            }
            let m = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let w: Vec<f64> = s.iter().map(|x| (x - m).exp2()).collect();
            let sum: f64 = w.iter().sum();
            let r = 2f64.powf(2.0 * (e_max + 100.0 * u)) * (1.0 + 1e-6f64).powi(2) * (1.0 + 2f64.powi(-8)) * (1.0 + g).powi(2) / (1.0 - g) * (1.0 + u).powi(2);
            for e in 0..d {
                let (mut o, mut a) = (0.0, 0.0);
                for (j, wj) in w.iter().enumerate() {
                    let v = vt[(j * h + hh) * d + e];
                    o += wj / sum * v;
                    a += wj / sum * v.abs();
                }
                out[(i * h + hh) * d + e] = o;
                bound[(i * h + hh) * d + e] = (r - 1.0) * a + nk as f64 * 2f64.powi(-100) * vmax + 1e-30;
            }
        }
    }
    (out, bound)
}

struct Case {
    nq: usize,
    heads: usize,
    d: usize,
    amp: f32,
}

/// Runs `k` on one layout and checks every output against the bound; returns the worst
/// error as a share of its bound.
fn check(k: &Bf16Attention, par: &dyn Parallel, c: &Case, q: &[f32], blocks: &[KvBlock<'_>], want: &(Vec<f64>, Vec<f64>), what: &str) -> f64 {
    let w = c.heads * c.d;
    let (qs, os) = (w + 3, w + 5);
    let mut qbuf = vec![f32::NAN; (c.nq - 1) * qs + w];
    for i in 0..c.nq {
        qbuf[i * qs..i * qs + w].copy_from_slice(&q[i * w..(i + 1) * w]);
    }
    let sentinel = 12345.0f32;
    let mut out = vec![sentinel; (c.nq - 1) * os + w];
    let mut scratch = vec![f32::NAN; attention_scratch_len(par.threads(), c.d)];
    let shape = Heads { n: c.nq, heads: c.heads, head_dim: c.d };
    k.run(par, shape, &qbuf, qs, &blocks, &mut out, os, &mut scratch).unwrap();
    let mut worst = 0.0f64;
    for i in 0..c.nq {
        for e in 0..w {
            let got = out[i * os + e] as f64;
            let (r, b) = (want.0[i * w + e], want.1[i * w + e]);
            let err = (got - r).abs();
            assert!(err <= b, "{} {what}: query {i} elem {e}: {got} vs {r} (error {err:e}, bound {b:e})", k.name());
            worst = worst.max(err / b);
        }
        if i + 1 < c.nq {
            assert!(out[i * os + w..(i + 1) * os].iter().all(|&x| x == sentinel), "{what}: wrote between rows");
        }
    }
    worst
}

#[test]
fn rounding_matches_half_bit_for_bit() {
    let mut rng = Rng(7);
    let special = [0.0f32, -0.0, 1.0, f32::MAX, f32::MIN_POSITIVE, 1e-40, -1e-45, f32::INFINITY, f32::NEG_INFINITY, f32::NAN, f32::from_bits(0x3f80_8000), f32::from_bits(0x3f81_8000)];
    let mut xs: Vec<f32> = special.to_vec();
    xs.extend((0..200_000).map(|_| f32::from_bits(rng.bits())));
    // Ties: exactly halfway between two bf16 values, both parities.
    xs.extend((0..1000u32).map(|i| f32::from_bits(0x3f80_8000 + (i << 16))));
    for x in xs {
        assert_eq!(bf16_bits(x), bf16::from_f32(x).to_bits(), "{x:e} ({:#x})", x.to_bits());
    }
}

/// The η of [`reference`]'s bound: `exp2_weight` against f64 `exp2` over [-100, 0] (every f32
/// in [-1, 0] at a step of 2⁻¹⁶, whose reduced arguments cover [-1/2, 1/2] densely, then a
/// coarser sweep to -100; below, the clamp's 2⁻¹⁰⁰ is the bound's absolute term), and exactly
/// 1 at 0 (the rescale is skipped on that).
#[test]
fn the_softmax_exponential_is_within_eta() {
    assert_eq!(exp2_weight(0.0), 1.0);
    assert_eq!(exp2_weight(-1000.0), 2f32.powi(-100));
    let mut worst = 0.0f64;
    let xs = (0..=1 << 16).map(|i| -(i as f32) / 65536.0).chain((0..=100_000).map(|i| -(i as f32) * 1e-3).filter(|&x| x >= -100.0));
    for x in xs {
        let got = exp2_weight(x) as f64;
        let want = (x as f64).exp2();
        worst = worst.max((got / want - 1.0).abs());
    }
    eprintln!("exp2_weight: worst relative error {worst:e}");
    assert!(worst < 3e-7, "exp2_weight off by {worst:e} relative");
}

#[test]
fn bf16_paths_are_within_the_derived_bound() {
    let cases = [
        Case { nq: 1, heads: 1, d: 64, amp: 4.0 },
        Case { nq: 17, heads: 3, d: 64, amp: 4.0 },
        Case { nq: 300, heads: 2, d: 64, amp: 4.0 },
        Case { nq: 40, heads: 2, d: 64, amp: 30.0 }, // peaked softmax: the max moves often
        Case { nq: 33, heads: 2, d: 8, amp: 4.0 },   // the tiny model's heads
        Case { nq: 20, heads: 2, d: 40, amp: 4.0 },  // not a multiple of 32
        Case { nq: 5, heads: 1, d: 128, amp: 4.0 },  // the camera trunk's
        Case { nq: 19, heads: 1, d: 96, amp: 4.0 },  // 6 output tiles: 4 + the single ones
        Case { nq: 1170, heads: 1, d: 64, amp: 4.0 }, // 74 tiles: more than one work item holds
    ];
    let paths = paths();
    let mut rng = Rng(1);
    let mut worst = vec![0.0f64; paths.len()];
    for c in &cases {
        for (nk_sizes, page) in [(vec![1usize], 64usize), (vec![64, 64, 37], 64), (vec![63, 1, 64, 50], 64), (vec![100, 29], 128)] {
            let nk: usize = nk_sizes.iter().sum();
            for pages in Pages::ALL {
                let round = |x: Vec<f32>| pages.exact(x, c.d);
                let kv = Kv { k: round(rng.vec(nk * c.heads * c.d, c.amp)), v: round(rng.vec(nk * c.heads * c.d, 1.0)), heads: c.heads, d: c.d };
                let q = rng.vec(c.nq * c.heads * c.d, 1.0);
                let want = reference(&q, c.nq, &kv);
                let paged = Blocks::paged(&kv, &nk_sizes, page, pages);
                let rows = Blocks::rows(&kv, &[nk], 2 * c.heads * c.d, pages);
                for (pi, k) in paths.iter().enumerate() {
                    for par in [&Sequential as &dyn Parallel, &OsThreads(2)] {
                        let what = format!("nq {} heads {} d {} keys {nk_sizes:?} {pages:?} pages, threads {}", c.nq, c.heads, c.d, par.threads());
                        let a = check(k, par, c, &q, &paged.views(), &want, &format!("pages, {what}"));
                        let b = check(k, par, c, &q, &rows.views(), &want, &format!("rows, {what}"));
                        worst[pi] = worst[pi].max(a).max(b);
                    }
                }
            }
        }
    }
    for (k, w) in paths.iter().zip(&worst) {
        eprintln!("{}: worst error {w:.3} of the bound", k.name());
        // A kernel that ignored the rounding or a key would sit at or above the bound; one
        // this far below it would mean the bound is not exercised at all.
        assert!(*w > 1e-3, "{}: errors suspiciously small ({w:e} of the bound)", k.name());
    }
}

/// Each vector path (AVX512-BF16, AMX) against the portable definition on the model's shape
/// (1041 queries, 16 heads of 64, 64-token f16 pages): the scores differ only by the order of
/// f32 sums, so the outputs agree far inside the bound (reported); and bit for bit where no
/// order can matter: equal keys (every weight exactly 1) and values in multiples of 1/8
/// (every sum exact).
#[test]
fn vector_paths_agree_with_the_portable_definition() {
    let portable = Bf16AttnIsa::Portable.kernel(&cpu()).unwrap();
    let fast: Vec<Bf16Attention> = paths().into_iter().filter(|k| k.isa() != Bf16AttnIsa::Portable).collect();
    let (nq, h, d, nk) = (1041, 16, 64, 1000);
    let mut rng = Rng(3);
    let q = rng.vec(nq * h * d, 1.0);
    let shape = Heads { n: nq, heads: h, head_dim: d };
    for constant in [false, true] {
        let k = if constant { vec![0.5; nk * h * d] } else { rng.vec(nk * h * d, 4.0) };
        let v = if constant { rng.vec(nk * h * d, 8.0).into_iter().map(|x| x.round() / 8.0).collect() } else { rng.vec(nk * h * d, 1.0) };
        let kv = Kv { k, v, heads: h, d };
        let sizes: Vec<usize> = (0..nk.div_ceil(64)).map(|p| 64.min(nk - 64 * p)).collect();
        for pages in [Pages::F16, Pages::I8] {
            let kv = Kv { k: pages.exact(kv.k.clone(), d), v: pages.exact(kv.v.clone(), d), heads: h, d };
            let blocks = Blocks::paged(&kv, &sizes, 64, pages);
            let views = blocks.views();
            let run = |k: &Bf16Attention| {
                let mut out = vec![0.0f32; nq * h * d];
                let mut s = vec![f32::NAN; attention_scratch_len(2, d)];
                k.run(&OsThreads(2), shape, &q, h * d, &&views[..], &mut out, h * d, &mut s).unwrap();
                out
            };
            let want = run(&portable);
            for k in &fast {
                let got = run(k);
                let (mut max, mut sum) = (0.0f64, 0.0f64);
                for (a, b) in got.iter().zip(&want) {
                    let e = (a - b).abs() as f64;
                    max = max.max(e);
                    sum += e;
                }
                eprintln!("{} vs portable, {pages:?} pages, constant keys {constant}: max |diff| {max:e}, mean {:e}", k.name(), sum / got.len() as f64);
                if constant {
                    assert_eq!(got, want, "{}, {pages:?} pages: exact sums must give identical outputs", k.name());
                } else {
                    assert!(max < 2e-2, "{}, {pages:?} pages: differs from portable by {max:e}", k.name());
                }
            }
        }
    }
}

/// `--compute f32` runs exactly today's kernel; the dispatch names one path for the kernel
/// call and for the report.
#[test]
fn dispatch_names_one_path_and_keeps_f32_bit_identical() {
    let ctx = ComputeContext::new(cpu());
    assert_eq!(ctx.attention(Compute::F32), AttentionKernel::F32);
    let (nq, h, d, nk) = (300, 2, 64, 200);
    let mut rng = Rng(5);
    let q = rng.vec(nq * h * d, 1.0);
    let kv = Kv { k: rng.vec(nk * h * d, 4.0), v: rng.vec(nk * h * d, 1.0), heads: h, d };
    let shape = Heads { n: nq, heads: h, head_dim: d };
    for pages in [Pages::F32, Pages::F16] {
        let blocks = Blocks::paged(&kv, &[64, 64, 64, 8], 64, pages);
        let views = blocks.views();
        let run = |f: &dyn Fn(&mut [f32], &mut [f32])| {
            let mut out = vec![0.0f32; nq * h * d];
            let mut s = vec![f32::NAN; attention_scratch_len(1, d)];
            f(&mut out, &mut s);
            out
        };
        let old = run(&|o, s| attention_isa(Isa::best(), &Sequential, shape, &q, h * d, &&views[..], o, h * d, s).unwrap());
        let free = run(&|o, s| attention(&Sequential, shape, &q, h * d, &&views[..], o, h * d, s).unwrap());
        let ctx_f32 = run(&|o, s| ctx.attention(Compute::F32).run(&Sequential, shape, &q, h * d, &&views[..], o, h * d, s).unwrap());
        assert!(old.iter().zip(&free).all(|(a, b)| a.to_bits() == b.to_bits()), "attention() changed");
        assert!(old.iter().zip(&ctx_f32).all(|(a, b)| a.to_bits() == b.to_bits()), "the f32 context path changed");
        // bf16 compute runs the path it names.
        let k = ctx.attention(Compute::Bf16);
        let named = k.path(KvStorage::Float);
        let got = run(&|o, s| k.run(&Sequential, shape, &q, h * d, &&views[..], o, h * d, s).unwrap());
        match named {
            AttentionPath::Bf16(b) => {
                let want = run(&|o, s| b.run(&Sequential, shape, &q, h * d, &&views[..], o, h * d, s).unwrap());
                assert_eq!(got, want);
                assert_ne!(got, old, "bf16 attention gave the f32 result");
            }
            AttentionPath::F32(isa) => assert_eq!((isa, &got), (Isa::best(), &old)),
            AttentionPath::Int8Dot(_) => panic!("int8 path for float pages"),
        }
    }
    // Which path: AMX where the CPU has it, else `vdpbf16ps` where it has AVX512-BF16; the
    // portable definition in the scalar context; int8 pages on the precision's bf16 path
    // where it has one, else on the int8 dot products.
    let c = cpu();
    let want_bf16 = match (c.amx_bf16, c.avx512f && c.avx512_bf16) {
        (true, true) => "amx-bf16",
        (false, true) => "avx512-bf16",
        _ => "avx512-f32",
    };
    if Isa::best() == Isa::Avx512 {
        assert_eq!(ctx.attention(Compute::Bf16).path(KvStorage::Float).name(), want_bf16);
    }
    let scalar = ComputeContext::scalar();
    assert_eq!(scalar.attention(Compute::Bf16).path(KvStorage::Float).name(), "bf16-portable");
    assert_eq!(scalar.attention(Compute::Int8).path(KvStorage::Float).name(), "bf16-portable");
    assert_eq!(scalar.attention(Compute::F32).path(KvStorage::Float).name(), ivggt_core::kernels::attention::AttentionPath::F32(Isa::best()).name());
    for c in [Compute::F32, Compute::Bf16, Compute::Int8] {
        let want = match (ctx.attention(c), DotIsa::best()) {
            (AttentionKernel::Bf16(k), _) => k.name(),
            (AttentionKernel::F32, Some(i)) => i.name(),
            (AttentionKernel::F32, None) => AttentionPath::F32(Isa::best()).name(),
        };
        assert_eq!(ctx.attention(c).path(KvStorage::Int8).name(), want);
    }
    assert_eq!(scalar.attention(Compute::Bf16).path(KvStorage::Int8).name(), "bf16-portable");
}

#[test]
fn bad_calls_are_refused_with_exact_errors() {
    let k = Bf16AttnIsa::Portable.kernel(&Cpu::SCALAR).unwrap();
    let (h, d) = (2, 64);
    let shape = Heads { n: 3, heads: h, head_dim: d };
    let q = vec![0.1f32; 3 * h * d];
    let mut out = vec![0.0f32; 3 * h * d];
    let kd = vec![0.5f32; 64 * h * d];
    let blk = KvBlock { k: KvData::F32(&kd), v: KvData::F32(&kd), len: 64, token_stride: h * d, head_stride: d };
    let need = attention_scratch_len(1, d);
    let mut small = vec![0.0f32; 16];
    let e = k.run(&Sequential, shape, &q, h * d, &blk, &mut out, h * d, &mut small).unwrap_err();
    assert!(matches!(e, Error::BufferTooSmall { what: "attention scratch", got: 16, .. }), "{e:?}");
    let mut s = vec![0.0f32; need];
    let short = KvBlock { len: 65, ..blk };
    let e = k.run(&Sequential, shape, &q, h * d, &short, &mut out, h * d, &mut s).unwrap_err();
    assert!(matches!(e, Error::BadInput { what: "attention_bf16: KV block shorter than its strides imply" }), "{e:?}");
    // int8 rows need a scale each and must start on multiples of the head width.
    let (q8, sc) = (vec![1i8; 64 * h * d], vec![0.1f32; 64 * h]);
    let int8 = KvBlock { k: KvData::I8 { q: &q8, scale: &sc }, v: KvData::I8 { q: &q8, scale: &sc }, ..blk };
    for bad in [KvBlock { k: KvData::I8 { q: &q8, scale: &sc[1..] }, ..int8 }, KvBlock { token_stride: h * d + 1, len: 60, ..int8 }] {
        let e = k.run(&Sequential, shape, &q, h * d, &bad, &mut out, h * d, &mut s).unwrap_err();
        assert!(matches!(e, Error::BadInput { what: "attention_bf16: KV block shorter than its strides imply" }), "{e:?}");
    }
    let e = k.run(&Sequential, shape, &q[..10], h * d, &blk, &mut out, h * d, &mut s).unwrap_err();
    assert!(matches!(e, Error::BadInput { what: "attention: query or output buffer too short" }), "{e:?}");
    // int8 pages run (every key 0.1, so every output 0.1 within bf16 rounding).
    k.run(&Sequential, shape, &q, h * d, &int8, &mut out, h * d, &mut s).unwrap();
    assert!(out.iter().all(|x| (x - 0.1).abs() < 1e-3), "{:?}", &out[..4]);
    AttentionKernel::Bf16(k).run(&Sequential, shape, &q, h * d, &int8, &mut out, h * d, &mut s).unwrap();
    // No AMX without the tile permission.
    assert!(Bf16AttnIsa::Amx.kernel(&Cpu::detect(false)).is_none());
}
