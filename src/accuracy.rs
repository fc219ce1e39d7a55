//! Comparing two runs of a stream: each output's relative error, and how much of two KV caches'
//! kept-token sets agree (the accuracy tests of KV storage and of compute precisions share it).

use ivggt_core::kernels::attention::{KvBlocks, KvData};
use ivggt_core::kv::KvArena;

/// (max, mean) of |a − r| / (1 + |r|); a NaN counts as an infinite error.
pub fn rel(a: &[f32], r: &[f32]) -> (f64, f64) {
    let (mut max, mut sum) = (0f64, 0f64);
    for (x, y) in a.iter().zip(r) {
        let e = (*x as f64 - *y as f64).abs() / (1.0 + (*y as f64).abs());
        max = max.max(if e.is_nan() { f64::INFINITY } else { e });
        sum += e;
    }
    (max, sum / a.len() as f64)
}

/// Every layer's cached keys: `[layer][head][token]` rows of `head_dim`, dequantised.
pub type Keys = Vec<Vec<Vec<Vec<f32>>>>;

/// The keys an arena holds now.
pub fn keys(arena: &KvArena<'_>) -> Keys {
    let (heads, d) = (arena.heads(), arena.head_dim());
    (0..arena.layers())
        .map(|l| {
            let mut per_head = vec![Vec::new(); heads];
            arena.blocks(l).for_each_block(&mut |b| {
                for (h, out) in per_head.iter_mut().enumerate() {
                    for t in 0..b.len {
                        let o = t * b.token_stride + h * b.head_stride;
                        out.push(match b.k {
                            KvData::F32(s) => s[o..o + d].to_vec(),
                            KvData::F16(s) => s[o..o + d].iter().map(|v| v.to_f32()).collect(),
                            KvData::I8 { q, scale } => q[o..o + d].iter().map(|&v| v as f32 * scale[o / d]).collect(),
                        });
                    }
                }
            });
            per_head
        })
        .collect()
}

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum();
    let na: f64 = a.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    dot / (na * nb).max(1e-30)
}

/// How many of one frame's kept tokens (over all layers and heads) the two caches share, and
/// how many each holds. A cached token of `b` is the same token as one of `a` when each is the
/// other's most similar key and their cosine is above 0.999 (int8 rounding moves a 64-wide key
/// by about 1e-5 in cosine; two different tokens of these frames are below 0.99, checked by the
/// f32-against-itself case that must give identical sets).
pub fn shared_tokens(a: &Keys, b: &Keys) -> (usize, usize) {
    let (mut shared, mut total) = (0, 0);
    for (la, lb) in a.iter().zip(b) {
        for (ha, hb) in la.iter().zip(lb) {
            total += ha.len().max(hb.len());
            let best = |k: &[f32], set: &[Vec<f32>]| {
                set.iter()
                    .enumerate()
                    .map(|(i, x)| (i, cosine(k, x)))
                    .fold((usize::MAX, f64::MIN), |m, c| if c.1 > m.1 { c } else { m })
            };
            for (j, kb) in hb.iter().enumerate() {
                let (i, c) = best(kb, ha);
                if c > 0.999 && best(&ha[i], hb).0 == j {
                    shared += 1;
                }
            }
        }
    }
    (shared, total)
}
