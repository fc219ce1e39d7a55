//! Key-diversity eviction, as upstream's `Attention.eviction`, and the cache update that runs it.
//!
//! A layer's cache is its anchor (every token of the first frame, kept forever) followed by
//! candidates. When the frame's tokens would push the layer past its target, the candidates are
//! the cached ones *and* the frame's own; per head, each candidate key is L2-normalised, their
//! mean is taken (not renormalised), and a key scores its dot product with that mean. The
//! `target - anchor` lowest scores (the most diverse keys) are kept, in their original order.
//!
//! Unlike upstream (which concatenates, then prunes), the kept tokens are written straight into
//! place, so the cache never holds more than its target, not even for one frame.

use super::arena::KvArena;
use crate::error::{Error, Result};

/// The frame's new keys and values: head `h` of token `t` at `t * stride + k_off + h * head_dim`
/// (values at `v_off`), as in the fused qkv projection's output.
#[derive(Clone, Copy)]
pub struct NewTokens<'x> {
    pub data: &'x [f32],
    pub n: usize,
    pub stride: usize,
    pub k_off: usize,
    pub v_off: usize,
}

impl NewTokens<'_> {
    fn key(&self, t: usize, h: usize, d: usize) -> &[f32] {
        let o = t * self.stride + self.k_off + h * d;
        &self.data[o..o + d]
    }
    fn value(&self, t: usize, h: usize, d: usize) -> &[f32] {
        let o = t * self.stride + self.v_off + h * d;
        &self.data[o..o + d]
    }
}

/// What one cache update did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Update {
    /// Mean key score over heads and candidates, when an eviction ran.
    pub score: Option<f32>,
    /// The pool could not honour the target, so the layer kept less than it.
    pub tightened: bool,
}

/// Scratch (f32 elements) for [`update_layer`] when a layer may hold `max_len` tokens.
pub const fn evict_scratch_len(max_len: usize, new_tokens: usize, head_dim: usize) -> usize {
    2 * (max_len + new_tokens) + 2 * head_dim
}

/// Adds the frame's tokens to `layer`, evicting so that it holds at most `target` tokens.
///
/// The first frame a layer sees becomes its anchor, whatever the target. A target below the
/// anchor keeps the anchor alone (upstream raises there). If the pool has fewer free pages than
/// the target needs, the layer keeps what fits and the update reports `tightened`.
pub fn update_layer(
    arena: &mut KvArena<'_>,
    layer: usize,
    anchor: usize,
    new: &NewTokens<'_>,
    target: usize,
    scratch: &mut [f32],
) -> Result<Update> {
    let (heads, d) = (arena.heads(), arena.head_dim());
    let old = arena.len(layer);
    if old == 0 {
        append(arena, layer, new, 0)?;
        return Ok(Update { score: None, tightened: false });
    }
    let wanted = target.max(anchor);
    let fits = arena.max_len(layer);
    let target = wanted.min(fits);
    if old + new.n <= target {
        append(arena, layer, new, old)?;
        return Ok(Update { score: None, tightened: false });
    }
    let tightened = target < wanted;
    if target < anchor || old < anchor {
        return Err(Error::BadInput { what: "KV arena cannot hold the anchor frame" });
    }
    let keep = target - anchor;
    let old_c = old - anchor;
    let m = old_c + new.n;
    if scratch.len() < evict_scratch_len(old, new.n, d) {
        return Err(Error::BufferTooSmall {
            what: "eviction scratch",
            needed: evict_scratch_len(old, new.n, d) as u64,
            got: scratch.len() as u64,
        });
    }
    let (scores, rest) = scratch.split_at_mut(m);
    let (idx_f, rest) = rest.split_at_mut(m);
    let (mean, rest) = rest.split_at_mut(d);
    let key = &mut rest[..d];
    let idx: &mut [u32] = bytemuck::cast_slice_mut(idx_f);

    // The kept tokens may reach past the pages held now (new tokens); grow first, shrink last.
    if anchor + keep > old {
        arena.resize_pages(layer, anchor + keep)?;
    }
    let mut score_sum = 0.0f64;
    for h in 0..heads {
        // Pass 1: mean of the normalised candidate keys.
        mean.fill(0.0);
        for j in 0..m {
            candidate_key(arena, layer, anchor, old_c, new, j, h, key);
            normalise(key);
            for (a, k) in mean.iter_mut().zip(key.iter()) {
                *a += *k;
            }
        }
        let inv_m = 1.0 / m as f32;
        for a in mean.iter_mut() {
            *a *= inv_m;
        }
        // Pass 2: each candidate's score against that mean.
        for j in 0..m {
            candidate_key(arena, layer, anchor, old_c, new, j, h, key);
            normalise(key);
            let s: f32 = key.iter().zip(mean.iter()).map(|(a, b)| a * b).sum();
            scores[j] = s;
            score_sum += s as f64;
            idx[j] = j as u32;
        }
        // Keep the `keep` lowest scores, then restore their original order.
        if keep < m
            && keep > 0 {
                idx.select_nth_unstable_by(keep - 1, |a, b| scores[*a as usize].total_cmp(&scores[*b as usize]));
            }
        let kept = &mut idx[..keep];
        kept.sort_unstable();
        // Compact in place: destinations never pass their sources, so a forward sweep is safe.
        for (r, &j) in kept.iter().enumerate() {
            let (j, dst) = (j as usize, anchor + r);
            if j < old_c {
                arena.copy_within(layer, anchor + j, dst, h);
            } else {
                let t = j - old_c;
                arena.write(layer, dst, h, new.key(t, h, d), new.value(t, h, d));
            }
        }
    }
    arena.set_len(layer, anchor + keep);
    arena.resize_pages(layer, anchor + keep)?;
    let score = (score_sum / (heads * m) as f64) as f32;
    Ok(Update { score: Some(score), tightened })
}

fn append(arena: &mut KvArena<'_>, layer: usize, new: &NewTokens<'_>, at: usize) -> Result<()> {
    let (heads, d) = (arena.heads(), arena.head_dim());
    arena.resize_pages(layer, at + new.n)?;
    for t in 0..new.n {
        for h in 0..heads {
            arena.write(layer, at + t, h, new.key(t, h, d), new.value(t, h, d));
        }
    }
    arena.set_len(layer, at + new.n);
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn candidate_key(arena: &KvArena<'_>, layer: usize, anchor: usize, old_c: usize, new: &NewTokens<'_>, j: usize, h: usize, dst: &mut [f32]) {
    if j < old_c {
        arena.read_key(layer, anchor + j, h, dst);
    } else {
        arena.as_stored(new.key(j - old_c, h, dst.len()), dst);
    }
}

/// `F.normalize(x, p=2, eps=1e-12)`.
fn normalise(x: &mut [f32]) {
    let n = libm::sqrtf(x.iter().map(|v| v * v).sum::<f32>()).max(1e-12);
    for v in x.iter_mut() {
        *v /= n;
    }
}
