//! int8 KV storage, kernel level: the row quantiser's error bound and edge cases, and the
//! blockwise attention on int8 pages against a naive f64 softmax over the dequantised values,
//! on every instruction set the CPU has and 1-3 threads (the widening is one portable loop,
//! so the portable variant is its scalar fallback), plus the blocks the kernel must refuse.

use ivggt_core::kernels::attention::{attention, attention_isa, attention_scratch_len, Heads, Isa, KvBlock, KvData};
use ivggt_core::kernels::kv_int8::{dequantise_row, quantise_row};
use ivggt_core::{Parallel, Sequential};

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

#[test]
fn quantised_rows_are_within_half_a_step() {
    let mut rng = Rng(1);
    for amp in [1e-6f32, 0.3, 1.0, 250.0] {
        let x: Vec<f32> = (0..64).map(|_| rng.next() * amp).collect();
        let mut q = vec![0i8; 64];
        let s = quantise_row(&x, &mut q);
        let amax = x.iter().fold(0f32, |m, v| m.max(v.abs()));
        assert_eq!(s, amax / 127.0);
        assert!(q.iter().all(|&v| v != -128), "-128 is never stored");
        assert!(q.iter().any(|&v| v.abs() == 127), "the largest value maps to ±127");
        let mut y = vec![0f32; 64];
        dequantise_row(&q, s, &mut y);
        for (a, b) in x.iter().zip(&y) {
            // Half a step, plus the f32 rounding of x/s and q·s.
            assert!((a - b).abs() <= s * (0.5 + 1e-5), "amp {amp}: {a} -> {b}, step {s}");
        }
    }
    let mut q = vec![5i8; 8];
    assert_eq!(quantise_row(&[0.0; 8], &mut q), 0.0);
    assert_eq!(q, vec![0; 8]);
    let mut bad = [1.0f32; 8];
    bad[3] = f32::NAN;
    assert!(quantise_row(&bad, &mut q).is_nan(), "a NaN row keeps a NaN scale");
    bad[3] = f32::INFINITY;
    assert!(quantise_row(&bad, &mut q).is_nan(), "an infinite row keeps a NaN scale");
}

/// int8 pages like the arena's: `[h][page][d]` rows, one scale per row.
struct Pages {
    kq: Vec<Vec<i8>>,
    ks: Vec<Vec<f32>>,
    vq: Vec<Vec<i8>>,
    vs: Vec<Vec<f32>>,
    lens: Vec<usize>,
    /// Dequantised `[t][h][e]`, what the attention must see.
    k: Vec<f32>,
    v: Vec<f32>,
}

fn paged(rng: &mut Rng, nk: usize, heads: usize, d: usize, page: usize) -> Pages {
    let mut p = Pages { kq: vec![], ks: vec![], vq: vec![], vs: vec![], lens: vec![], k: vec![0.0; nk * heads * d], v: vec![0.0; nk * heads * d] };
    let mut t0 = 0;
    while t0 < nk {
        let len = page.min(nk - t0);
        let mut kq = vec![99i8; heads * page * d];
        let mut vq = vec![99i8; heads * page * d];
        // Unused rows have NaN scales: reading them would poison the result.
        let mut ks = vec![f32::NAN; heads * page];
        let mut vs = vec![f32::NAN; heads * page];
        for t in 0..len {
            for h in 0..heads {
                let row = h * page + t;
                let kx: Vec<f32> = (0..d).map(|_| rng.next() * 2.0).collect();
                let vx: Vec<f32> = (0..d).map(|_| rng.next()).collect();
                ks[row] = quantise_row(&kx, &mut kq[row * d..(row + 1) * d]);
                vs[row] = quantise_row(&vx, &mut vq[row * d..(row + 1) * d]);
                let o = ((t0 + t) * heads + h) * d;
                dequantise_row(&kq[row * d..(row + 1) * d], ks[row], &mut p.k[o..o + d]);
                dequantise_row(&vq[row * d..(row + 1) * d], vs[row], &mut p.v[o..o + d]);
            }
        }
        p.kq.push(kq);
        p.ks.push(ks);
        p.vq.push(vq);
        p.vs.push(vs);
        p.lens.push(len);
        t0 += len;
    }
    p
}

fn reference(q: &[f32], nq: usize, k: &[f32], v: &[f32], heads: usize, d: usize) -> Vec<f64> {
    let nk = k.len() / (heads * d);
    let mut out = vec![0.0f64; nq * heads * d];
    for i in 0..nq {
        for h in 0..heads {
            let qi = &q[(i * heads + h) * d..][..d];
            let s: Vec<f64> = (0..nk)
                .map(|j| qi.iter().zip(&k[(j * heads + h) * d..][..d]).map(|(a, b)| *a as f64 * *b as f64).sum::<f64>() / (d as f64).sqrt())
                .collect();
            let m = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
            let sum: f64 = e.iter().sum();
            for (j, p) in e.iter().enumerate() {
                for x in 0..d {
                    out[(i * heads + h) * d + x] += p / sum * v[(j * heads + h) * d + x] as f64;
                }
            }
        }
    }
    out
}

#[test]
fn attention_on_int8_pages_matches_the_dequantised_reference() {
    let mut rng = Rng(5);
    let pars: Vec<Box<dyn Parallel>> = (1..=3).map(|t| ivggt_cli::exec::executor(t).unwrap()).collect();
    for &(nk, heads, d, nq) in &[(1usize, 2usize, 64usize, 1usize), (200, 3, 64, 70), (1037, 2, 64, 17), (130, 1, 8, 5)] {
        let p = paged(&mut rng, nk, heads, d, 64);
        let q: Vec<f32> = (0..nq * heads * d).map(|_| rng.next() * 1.5).collect();
        let refv = reference(&q, nq, &p.k, &p.v, heads, d);
        let views: Vec<KvBlock<'_>> = (0..p.lens.len())
            .map(|i| KvBlock {
                k: KvData::I8 { q: &p.kq[i], scale: &p.ks[i] },
                v: KvData::I8 { q: &p.vq[i], scale: &p.vs[i] },
                len: p.lens[i],
                token_stride: d,
                head_stride: 64 * d,
            })
            .collect();
        let w = heads * d;
        for isa in Isa::ALL.into_iter().filter(|i| i.is_available()) {
            for par in &pars {
                let mut out = vec![0f32; nq * w];
                let mut s = vec![f32::NAN; attention_scratch_len(par.threads(), d)];
                attention_isa(isa, par.as_ref(), Heads { n: nq, heads, head_dim: d }, &q, w, &&views[..], &mut out, w, &mut s).unwrap();
                let worst = out.iter().zip(&refv).map(|(a, b)| (*a as f64 - b).abs()).fold(0.0, f64::max);
                // The same tolerance as the f32/f16 kernel tests: the widening is exact.
                assert!(worst < 1e-5, "nk {nk} heads {heads} d {d} nq {nq} {isa:?} {} threads: error {worst:e}", par.threads());
            }
        }
    }
}

#[test]
fn malformed_int8_blocks_are_refused() {
    let (heads, d, nq) = (2usize, 8usize, 3usize);
    let w = heads * d;
    let q = vec![1.0f32; nq * w];
    let mut out = vec![0f32; nq * w];
    let mut s = vec![0f32; attention_scratch_len(1, d)];
    let shape = Heads { n: nq, heads, head_dim: d };
    let data = vec![1i8; 4 * w];
    let scales = vec![0.5f32; 4 * heads];
    let good = KvBlock { k: KvData::I8 { q: &data, scale: &scales }, v: KvData::I8 { q: &data, scale: &scales }, len: 4, token_stride: w, head_stride: d };
    attention(&Sequential, shape, &q, w, &good, &mut out, w, &mut s).unwrap();
    // softmax of equal scores averages equal values: 1 · 0.5 everywhere.
    assert!(out.iter().all(|v| (v - 0.5).abs() < 1e-6), "{out:?}");
    let err = |b: &KvBlock<'_>| {
        let mut o = vec![0f32; nq * w];
        attention(&Sequential, shape, &q, w, b, &mut o, w, &mut s.clone()).err().map(|e| e.to_string())
    };
    let want = Some("bad input: attention: KV block shorter than its strides imply".to_string());
    let short_scales = KvBlock { k: KvData::I8 { q: &data, scale: &scales[..scales.len() - 1] }, ..good };
    assert_eq!(err(&short_scales), want, "a row without its scale");
    let odd_stride = KvBlock { token_stride: w + 1, len: 3, ..good };
    assert_eq!(err(&odd_stride), want, "rows that do not start on a multiple of head_dim");
    let f32s = vec![0f32; 4 * w];
    let mixed = KvBlock { v: KvData::F32(&f32s), ..good };
    assert_eq!(err(&mixed), want, "int8 keys with f32 values");
}

#[test]
fn int8_arena_refuses_heads_longer_than_its_row_buffer() {
    use ivggt_core::kv::arena::{arena_bytes, KvArena};
    use ivggt_core::kv::KvDtype;
    let mut region = vec![0u8; arena_bytes(1, 1, 512, 64, KvDtype::I8) as usize];
    let e = KvArena::new(&mut region, 1, 1, 512, 64, KvDtype::I8).err().map(|e| e.to_string());
    assert_eq!(e.as_deref(), Some("invalid configuration: KV arena: int8 storage needs head_dim <= 256"));
    let mut region = vec![0u8; arena_bytes(1, 2, 256, 64, KvDtype::I8) as usize];
    assert!(KvArena::new(&mut region, 1, 2, 256, 64, KvDtype::I8).is_ok());
}
