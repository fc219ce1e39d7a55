//! Blockwise attention against a naive f64 softmax(QKᵀ/√d)·V, on every instruction set the CPU
//! has, over the layouts the model uses: the fused qkv buffer as one block (frame attention),
//! head-major 64-token pages (the KV arena), ragged blocks, f32 and f16 storage, strided
//! queries and outputs, and 1-3 threads.

use half::f16;
use ivggt_core::kernels::attention::{
    attention, attention_isa, attention_scratch_len, f16_to_f32, Heads, Isa, KvBlock, KvBlocks,
    KvData,
};
use ivggt_core::{Parallel, Sequential};

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        // splitmix64 → uniform in [-1, 1)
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

/// Keys and values of `nk` tokens, `heads x d`, held either as token-major rows (`k[t][h][e]`)
/// or paged head-major like the KV arena, in f32 or f16.
struct Kv {
    /// Logical values (f16-rounded when stored as f16): `[t][h][e]`.
    k: Vec<f32>,
    v: Vec<f32>,
    heads: usize,
    d: usize,
}

impl Kv {
    fn new(rng: &mut Rng, nk: usize, heads: usize, d: usize, amp: f32, half: bool) -> Kv {
        let round = |x: Vec<f32>| {
            if half {
                x.into_iter().map(|v| f16::from_f32(v).to_f32()).collect()
            } else {
                x
            }
        };
        Kv {
            k: round(rng.vec(nk * heads * d, amp)),
            v: round(rng.vec(nk * heads * d, 1.0)),
            heads,
            d,
        }
    }
    fn nk(&self) -> usize {
        self.k.len() / (self.heads * self.d)
    }
}

/// Owned storage for a list of blocks.
enum Store {
    F32(Vec<(Vec<f32>, Vec<f32>)>),
    F16(Vec<(Vec<f16>, Vec<f16>)>),
}

struct Blocks {
    store: Store,
    lens: Vec<usize>,
    token_stride: usize,
    head_stride: usize,
}

impl Blocks {
    /// Head-major pages: block sizes `sizes`, each page `[h][t][e]` with room for `page` tokens.
    fn paged(kv: &Kv, sizes: &[usize], page: usize, half: bool) -> Blocks {
        let (h, d) = (kv.heads, kv.d);
        assert_eq!(sizes.iter().sum::<usize>(), kv.nk());
        let mut pages = Vec::new();
        let mut t0 = 0;
        for &len in sizes {
            assert!(len <= page);
            // Unused page slots are NaN: reading them would poison the result.
            let mut kp = vec![f32::NAN; h * page * d];
            let mut vp = vec![f32::NAN; h * page * d];
            for t in 0..len {
                for hh in 0..h {
                    for e in 0..d {
                        let src = ((t0 + t) * h + hh) * d + e;
                        kp[(hh * page + t) * d + e] = kv.k[src];
                        vp[(hh * page + t) * d + e] = kv.v[src];
                    }
                }
            }
            pages.push((kp, vp));
            t0 += len;
        }
        Blocks {
            store: to_store(pages, half),
            lens: sizes.to_vec(),
            token_stride: d,
            head_stride: page * d,
        }
    }

    /// Token-major rows with `gap` unused elements after each token's heads (like the fused
    /// qkv buffer), cut into blocks of `sizes`.
    fn rows(kv: &Kv, sizes: &[usize], gap: usize, half: bool) -> Blocks {
        let (h, d) = (kv.heads, kv.d);
        let ts = h * d + gap;
        let mut blocks = Vec::new();
        let mut t0 = 0;
        for &len in sizes {
            let mut kb = vec![f32::NAN; len * ts];
            let mut vb = vec![f32::NAN; len * ts];
            for t in 0..len {
                kb[t * ts..t * ts + h * d]
                    .copy_from_slice(&kv.k[(t0 + t) * h * d..(t0 + t + 1) * h * d]);
                vb[t * ts..t * ts + h * d]
                    .copy_from_slice(&kv.v[(t0 + t) * h * d..(t0 + t + 1) * h * d]);
            }
            // Trim the trailing gap of the last token, as the real buffers may end there.
            if len > 0 {
                kb.truncate((len - 1) * ts + h * d);
                vb.truncate((len - 1) * ts + h * d);
            }
            blocks.push((kb, vb));
            t0 += len;
        }
        Blocks {
            store: to_store(blocks, half),
            lens: sizes.to_vec(),
            token_stride: ts,
            head_stride: d,
        }
    }

    fn views(&self) -> Vec<KvBlock<'_>> {
        let mk = |i: usize, k, v| KvBlock {
            k,
            v,
            len: self.lens[i],
            token_stride: self.token_stride,
            head_stride: self.head_stride,
        };
        match &self.store {
            Store::F32(b) => b
                .iter()
                .enumerate()
                .map(|(i, (k, v))| mk(i, KvData::F32(k), KvData::F32(v)))
                .collect(),
            Store::F16(b) => b
                .iter()
                .enumerate()
                .map(|(i, (k, v))| mk(i, KvData::F16(k), KvData::F16(v)))
                .collect(),
        }
    }
}

fn to_store(b: Vec<(Vec<f32>, Vec<f32>)>, half: bool) -> Store {
    if half {
        let cv = |x: &Vec<f32>| x.iter().map(|v| f16::from_f32(*v)).collect::<Vec<_>>();
        Store::F16(b.iter().map(|(k, v)| (cv(k), cv(v))).collect())
    } else {
        Store::F32(b)
    }
}

/// softmax(q·kᵀ/√d)·v in f64; `q` rows `[i][h][e]` dense.
fn reference(q: &[f32], nq: usize, kv: &Kv) -> Vec<f64> {
    let (h, d, nk) = (kv.heads, kv.d, kv.nk());
    let mut out = vec![0.0f64; nq * h * d];
    let scale = 1.0 / (d as f64).sqrt();
    let mut s = vec![0.0f64; nk];
    for i in 0..nq {
        for hh in 0..h {
            let qi = &q[(i * h + hh) * d..][..d];
            for (j, sj) in s.iter_mut().enumerate() {
                let kj = &kv.k[(j * h + hh) * d..][..d];
                *sj = qi
                    .iter()
                    .zip(kj)
                    .map(|(a, b)| *a as f64 * *b as f64)
                    .sum::<f64>()
                    * scale;
            }
            let m = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let mut sum = 0.0;
            for sj in s.iter_mut() {
                *sj = (*sj - m).exp();
                sum += *sj;
            }
            let o = &mut out[(i * h + hh) * d..][..d];
            for (j, p) in s.iter().enumerate() {
                let vj = &kv.v[(j * h + hh) * d..][..d];
                for (oe, ve) in o.iter_mut().zip(vj) {
                    *oe += p / sum * *ve as f64;
                }
            }
        }
    }
    out
}

struct Case {
    nq: usize,
    heads: usize,
    d: usize,
    q_gap: usize,
    out_gap: usize,
}

/// Runs one case on `isa` and `par`, returning the worst error relative to max|v| (= 1).
fn run(
    isa: Isa,
    par: &dyn Parallel,
    c: &Case,
    q: &[f32],
    kv: &dyn KvBlocks,
    reference: &[f64],
) -> f64 {
    let (h, d) = (c.heads, c.d);
    let w = h * d;
    let (qs, os) = (w + c.q_gap, w + c.out_gap);
    let mut qbuf = vec![f32::NAN; (c.nq - 1) * qs + w];
    for i in 0..c.nq {
        qbuf[i * qs..i * qs + w].copy_from_slice(&q[i * w..(i + 1) * w]);
    }
    let sentinel = 12345.0f32;
    let mut out = vec![sentinel; (c.nq - 1) * os + w];
    let mut scratch = vec![f32::NAN; attention_scratch_len(par.threads(), d)];
    attention_isa(
        isa,
        par,
        Heads {
            n: c.nq,
            heads: h,
            head_dim: d,
        },
        &qbuf,
        qs,
        kv,
        &mut out,
        os,
        &mut scratch,
    )
    .unwrap();
    let mut worst = 0.0f64;
    for i in 0..c.nq {
        for e in 0..w {
            let got = out[i * os + e] as f64;
            let err = (got - reference[i * w + e]).abs();
            assert!(
                err.is_finite(),
                "non-finite output at query {i} elem {e}: {got}"
            );
            worst = worst.max(err);
        }
        for g in w..os.min(out.len() - i * os) {
            assert_eq!(
                out[i * os + g],
                sentinel,
                "gap element written at query {i}"
            );
        }
    }
    worst
}

fn isas() -> Vec<Isa> {
    Isa::ALL.into_iter().filter(|i| i.is_available()).collect()
}

fn executors() -> Vec<Box<dyn Parallel>> {
    (1..=3)
        .map(|t| ivggt_cli::exec::executor(t).unwrap())
        .collect()
}

/// f32 sums over 1000+ keys: allow a few f32 ulps of max|v|.
const TOL: f64 = 1e-5;

#[test]
fn matches_reference_over_layouts_dtypes_threads_isas() {
    let mut rng = Rng(7);
    let pars = executors();
    for &(nk, d, heads) in &[
        (1usize, 64usize, 2usize),
        (7, 8, 3),
        (1037, 64, 2),
        (1000, 128, 2),
        (300, 8, 1),
    ] {
        for half in [false, true] {
            let kv = Kv::new(&mut rng, nk, heads, d, 1.5, half);
            let nq = [1usize, 17, 70][nk % 3];
            let q = rng.vec(nq * heads * d, 1.5);
            let refv = reference(&q, nq, &kv);
            // Ragged blocks: sizes that divide neither the length, the page, nor the chunk.
            let mut ragged = Vec::new();
            let mut left = nk;
            let mut s = 1;
            while left > 0 {
                let len = s.min(left);
                ragged.push(len);
                left -= len;
                s = (s * 7 + 3) % 64 + 1;
            }
            ragged.insert(ragged.len() / 2, 0); // an empty block is skipped
            let mut pages = vec![64; nk / 64];
            if nk % 64 != 0 {
                pages.push(nk % 64);
            }
            let layouts = [
                (
                    "one fused block",
                    Blocks::rows(&kv, &[nk], 2 * heads * d, half),
                ),
                ("64-token pages", Blocks::paged(&kv, &pages, 64, half)),
                ("ragged pages", Blocks::paged(&kv, &ragged, 64, half)),
                ("ragged rows", Blocks::rows(&kv, &ragged, 3, half)),
            ];
            for (name, blocks) in &layouts {
                let views = blocks.views();
                for isa in isas() {
                    for par in &pars {
                        let c = Case {
                            nq,
                            heads,
                            d,
                            q_gap: if nq.is_multiple_of(2) { 5 } else { 0 },
                            out_gap: if nq > 1 { 3 } else { 0 },
                        };
                        let err = run(isa, par.as_ref(), &c, &q, &&views[..], &refv);
                        assert!(
                            err < TOL,
                            "{name}: nk {nk} d {d} heads {heads} nq {nq} f16 {half} {isa:?} {} threads: error {err:e}",
                            par.threads()
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn many_queries_and_peaky_scores() {
    // Several groups of 64 queries (plus a partial tile), large scores so that the running max
    // changes a lot between chunks, with the largest key last and first.
    let mut rng = Rng(11);
    let (nq, heads, d, nk) = (150, 3, 64, 777);
    let mut kv = Kv::new(&mut rng, nk, heads, d, 4.0, false);
    for e in 0..heads * d {
        kv.k[e] *= 3.0;
        kv.k[(nk - 1) * heads * d + e] *= 3.0;
    }
    let q = rng.vec(nq * heads * d, 4.0);
    let refv = reference(&q, nq, &kv);
    let blocks = Blocks::paged(
        &kv,
        &[64; 12].iter().copied().chain([9]).collect::<Vec<_>>(),
        64,
        false,
    );
    let views = blocks.views();
    for isa in isas() {
        for par in executors() {
            let c = Case {
                nq,
                heads,
                d,
                q_gap: 0,
                out_gap: 0,
            };
            let err = run(isa, par.as_ref(), &c, &q, &&views[..], &refv);
            assert!(
                err < TOL,
                "{isa:?} {} threads: error {err:e}",
                par.threads()
            );
        }
    }
}

/// More queries than one work item holds (74 tiles of 16: two items per head), on every
/// instruction set and thread count: the groups split where they should and every query row
/// is written once.
#[test]
fn queries_beyond_one_work_item() {
    let mut rng = Rng(13);
    let (nq, heads, d, nk) = (1170, 2, 16, 150);
    let kv = Kv::new(&mut rng, nk, heads, d, 4.0, false);
    let q = rng.vec(nq * heads * d, 4.0);
    let refv = reference(&q, nq, &kv);
    let blocks = Blocks::paged(&kv, &[64, 64, 22], 64, false);
    let views = blocks.views();
    for isa in isas() {
        for par in executors() {
            let c = Case { nq, heads, d, q_gap: 3, out_gap: 5 };
            let err = run(isa, par.as_ref(), &c, &q, &&views[..], &refv);
            assert!(err < TOL, "{isa:?} {} threads: error {err:e}", par.threads());
        }
    }
}

#[test]
fn default_entry_point_matches_portable() {
    let mut rng = Rng(3);
    let (nq, heads, d, nk) = (33, 2, 64, 200);
    let kv = Kv::new(&mut rng, nk, heads, d, 1.0, true);
    let q = rng.vec(nq * heads * d, 1.0);
    let blocks = Blocks::paged(&kv, &[64, 64, 64, 8], 64, true);
    let views = blocks.views();
    let w = heads * d;
    let shape = Heads {
        n: nq,
        heads,
        head_dim: d,
    };
    let mut a = vec![0.0; nq * w];
    let mut b = vec![0.0; nq * w];
    let mut s = vec![0.0; attention_scratch_len(1, d)];
    attention(&Sequential, shape, &q, w, &&views[..], &mut a, w, &mut s).unwrap();
    attention_isa(
        Isa::Portable,
        &Sequential,
        shape,
        &q,
        w,
        &&views[..],
        &mut b,
        w,
        &mut s,
    )
    .unwrap();
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() < 1e-5, "{x} vs {y}");
    }
}

#[test]
fn no_keys_gives_zeros_and_bad_inputs_are_errors() {
    let (nq, heads, d) = (5, 2, 8);
    let w = heads * d;
    let q = vec![1.0; nq * w];
    let mut out = vec![7.0; nq * w];
    let mut s = vec![0.0; attention_scratch_len(1, d)];
    let shape = Heads {
        n: nq,
        heads,
        head_dim: d,
    };
    let empty: [KvBlock<'_>; 0] = [];
    attention(&Sequential, shape, &q, w, &empty, &mut out, w, &mut s).unwrap();
    assert!(out.iter().all(|v| *v == 0.0));

    let k = vec![0.5f32; 3 * w];
    let good = KvBlock {
        k: KvData::F32(&k),
        v: KvData::F32(&k),
        len: 3,
        token_stride: w,
        head_stride: d,
    };
    let short = KvBlock { len: 4, ..good };
    assert!(attention(&Sequential, shape, &q, w, &short, &mut out, w, &mut s).is_err());
    let kh = vec![f16::ZERO; 3 * w];
    let mixed = KvBlock {
        v: KvData::F16(&kh),
        ..good
    };
    assert!(attention(&Sequential, shape, &q, w, &mixed, &mut out, w, &mut s).is_err());
    let mut small = vec![0.0; attention_scratch_len(1, d) - 1];
    assert!(attention(&Sequential, shape, &q, w, &good, &mut out, w, &mut small).is_err());
    assert!(attention(
        &Sequential,
        shape,
        &q[..q.len() - 1],
        w,
        &good,
        &mut out,
        w,
        &mut s
    )
    .is_err());
    assert!(attention(
        &Sequential,
        shape,
        &q,
        w,
        &good,
        &mut out[..nq * w - 1],
        w,
        &mut s
    )
    .is_err());
    assert!(attention(&Sequential, shape, &q, w, &good, &mut out, w - 1, &mut s).is_err());
    attention(&Sequential, shape, &q, w, &good, &mut out, w, &mut s).unwrap();
    // Constant values: the output is that constant whatever the weights.
    assert!(out.iter().all(|v| (v - 0.5).abs() < 1e-6));
}

#[test]
fn f16_widening_is_exact_for_every_value() {
    let all: Vec<f16> = (0..=u16::MAX).map(f16::from_bits).collect();
    let mut got = vec![0.0f32; all.len()];
    f16_to_f32(&all, &mut got);
    for (h, g) in all.iter().zip(&got) {
        let want = h.to_f32();
        assert!(
            want.to_bits() == g.to_bits() || (want.is_nan() && g.is_nan()),
            "{:#06x}: {g} vs {want}",
            h.to_bits()
        );
    }
}

#[test]
fn several_groups_and_partial_register_blocks() {
    // 256 queries share each K/V chunk and the micro-kernel takes 4 tiles of 16 at a time:
    // these counts leave a last group of 3 tiles (304), 5 tiles (336: 4 + 1) and 5.5 tiles
    // (600: 4 + 2, the last one partial), with 64-wide heads (the packed fast path) and 48-wide
    // ones (the generic path, an element tail in every block).
    let mut rng = Rng(19);
    let pars = executors();
    for &(nq, d) in &[(304usize, 64usize), (336, 48), (600, 64), (600, 48)] {
        let (heads, nk) = (2, 300);
        for half in [false, true] {
            let kv = Kv::new(&mut rng, nk, heads, d, 2.0, half);
            let q = rng.vec(nq * heads * d, 2.0);
            let refv = reference(&q, nq, &kv);
            let blocks = Blocks::paged(&kv, &[64, 64, 64, 64, 44], 64, half);
            let views = blocks.views();
            for isa in isas() {
                for par in &pars {
                    let c = Case {
                        nq,
                        heads,
                        d,
                        q_gap: 1,
                        out_gap: 2,
                    };
                    let err = run(isa, par.as_ref(), &c, &q, &&views[..], &refv);
                    assert!(
                        err < TOL,
                        "nq {nq} d {d} f16 {half} {isa:?} {} threads: error {err:e}",
                        par.threads()
                    );
                }
            }
        }
    }
}
