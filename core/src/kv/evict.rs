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

use super::arena::{KvArena, LayerHeads};
use crate::parallel::{split_range, Parallel, Sequential, SharedMut};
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

/// Scratch (f32 elements) for [`update_layer`] when a layer may hold `max_len` tokens;
/// [`update_layer_par`] uses one such piece per task.
pub const fn evict_scratch_len(max_len: usize, new_tokens: usize, head_dim: usize) -> usize {
    2 * (max_len + new_tokens) + 2 * head_dim
}

/// Scratch for [`update_layer_par`] with up to `threads` tasks.
pub const fn evict_scratch_len_par(max_len: usize, new_tokens: usize, head_dim: usize, threads: usize) -> usize {
    let t = if threads == 0 { 1 } else { threads };
    t * evict_scratch_len(max_len, new_tokens, head_dim)
}

/// Most heads whose eviction is split over tasks (their sums wait on the stack).
const MAX_PARALLEL_HEADS: usize = 64;

/// [`update_layer_par`] on the calling thread.
pub fn update_layer(
    arena: &mut KvArena<'_>,
    layer: usize,
    anchor: usize,
    new: &NewTokens<'_>,
    target: usize,
    scratch: &mut [f32],
) -> Result<Update> {
    update_layer_par(&Sequential, arena, layer, anchor, new, target, scratch)
}

/// Adds the frame's tokens to `layer`, evicting so that it holds at most `target` tokens.
///
/// The first frame a layer sees becomes its anchor, whatever the target. A target below the
/// anchor keeps the anchor alone (upstream raises there). If the pool has fewer free pages than
/// the target needs, the layer keeps what fits and the update reports `tightened`.
///
/// Heads are independent (their own keys, their own mean, their own kept set, their own rows
/// of each page), so they are split over the executor's tasks; each head's score sum is kept
/// apart and the sums are added in head order, so the result does not depend on the split.
/// With less scratch than [`evict_scratch_len_par`] for `par.threads()` tasks, fewer tasks run.
pub fn update_layer_par(
    par: &dyn Parallel,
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
        append(par, arena, layer, new, 0)?;
        return Ok(Update { score: None, tightened: false });
    }
    let wanted = target.max(anchor);
    let fits = arena.max_len(layer);
    let target = wanted.min(fits);
    if old + new.n <= target {
        append(par, arena, layer, new, old)?;
        return Ok(Update { score: None, tightened: false });
    }
    let tightened = target < wanted;
    if target < anchor || old < anchor {
        return Err(Error::BadInput { what: "KV arena cannot hold the anchor frame" });
    }
    let keep = target - anchor;
    let old_c = old - anchor;
    let m = old_c + new.n;
    let per_task = evict_scratch_len(old, new.n, d);
    if scratch.len() < per_task {
        return Err(Error::BufferTooSmall { what: "eviction scratch", needed: per_task as u64, got: scratch.len() as u64 });
    }
    // Each head's score sum waits in `sums` so they can be added in head order whatever the
    // split; more heads than it holds run on one task, which adds them in that order directly.
    let mut sums = [0.0f64; MAX_PARALLEL_HEADS];
    let tasks = if heads > MAX_PARALLEL_HEADS { 1 } else { par.threads().min(heads).min(scratch.len() / per_task) };

    // The kept tokens may reach past the pages held now (new tokens); grow first, shrink last.
    if anchor + keep > old {
        arena.resize_pages(layer, anchor + keep)?;
    }
    let mut score_sum = 0.0f64;
    {
        let view = arena.heads_view(layer);
        let head = |piece: &mut [f32], h: usize| {
            let (scores, rest) = piece.split_at_mut(m);
            let (idx_f, rest) = rest.split_at_mut(m);
            let (mean, rest) = rest.split_at_mut(d);
            let idx: &mut [u32] = bytemuck::cast_slice_mut(idx_f);
            // SAFETY: head `h` belongs to the calling task alone.
            unsafe { evict_head(&view, anchor, old_c, new, h, keep, scores, idx, mean, &mut rest[..d]) }
        };
        if tasks == 1 {
            for h in 0..heads {
                score_sum += head(&mut scratch[..per_task], h);
            }
        } else {
            let (out, pieces) = (SharedMut::new(&mut sums[..heads]), SharedMut::new(&mut scratch[..tasks * per_task]));
            par.run(tasks, &|t| {
                let r = split_range(heads, tasks, t);
                // SAFETY: task `t` alone uses piece `t` of the scratch and the sums of its heads.
                let (piece, out) = unsafe { (pieces.slice(t * per_task..(t + 1) * per_task), out.slice(r.clone())) };
                for (o, h) in out.iter_mut().zip(r) {
                    *o = head(piece, h);
                }
            });
            for s in &sums[..heads] {
                score_sum += s;
            }
        }
    }
    arena.set_len(layer, anchor + keep);
    arena.resize_pages(layer, anchor + keep)?;
    let score = (score_sum / (heads * m) as f64) as f32;
    Ok(Update { score: Some(score), tightened })
}

/// Scores head `h`'s `m` candidates and compacts the `keep` most diverse into place after the
/// anchor; returns the sum of the scores.
///
/// # Safety
/// No other task touches head `h` of the layer while this runs.
#[allow(clippy::too_many_arguments)]
unsafe fn evict_head(
    view: &LayerHeads<'_>,
    anchor: usize,
    old_c: usize,
    new: &NewTokens<'_>,
    h: usize,
    keep: usize,
    scores: &mut [f32],
    idx: &mut [u32],
    mean: &mut [f32],
    key: &mut [f32],
) -> f64 {
    let d = key.len();
    let m = scores.len();
    // SAFETY (the reads and writes below): head `h` is this task's (the caller's contract).
    let candidate = |j: usize, dst: &mut [f32]| {
        if j < old_c {
            unsafe { view.read_key(anchor + j, h, dst) };
        } else {
            view.as_stored(new.key(j - old_c, h, d), dst);
        }
    };
    // Pass 1: mean of the normalised candidate keys.
    mean.fill(0.0);
    for j in 0..m {
        candidate(j, key);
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
    let mut sum = 0.0f64;
    for j in 0..m {
        candidate(j, key);
        normalise(key);
        let s: f32 = key.iter().zip(mean.iter()).map(|(a, b)| a * b).sum();
        scores[j] = s;
        sum += s as f64;
        idx[j] = j as u32;
    }
    // Keep the `keep` lowest scores, then restore their original order.
    if keep < m && keep > 0 {
        idx.select_nth_unstable_by(keep - 1, |a, b| scores[*a as usize].total_cmp(&scores[*b as usize]));
    }
    let kept = &mut idx[..keep];
    kept.sort_unstable();
    // Compact in place: destinations never pass their sources, so a forward sweep is safe.
    for (r, &j) in kept.iter().enumerate() {
        let (j, dst) = (j as usize, anchor + r);
        if j < old_c {
            unsafe { view.copy_within(anchor + j, dst, h) };
        } else {
            let t = j - old_c;
            unsafe { view.write(dst, h, new.key(t, h, d), new.value(t, h, d)) };
        }
    }
    sum
}

/// Writes the frame's tokens at `at..`, the heads split over the executor.
fn append(par: &dyn Parallel, arena: &mut KvArena<'_>, layer: usize, new: &NewTokens<'_>, at: usize) -> Result<()> {
    let (heads, d) = (arena.heads(), arena.head_dim());
    arena.resize_pages(layer, at + new.n)?;
    {
        let view = arena.heads_view(layer);
        // Tiny appends (the camera trunk's one token) stay on this thread: a wake-up costs more.
        let tasks = if new.n * heads * d < MIN_PARALLEL_APPEND { 1 } else { par.threads().clamp(1, heads) };
        let job = |t: usize| {
            for h in split_range(heads, tasks, t) {
                for i in 0..new.n {
                    // SAFETY: head `h` belongs to this task alone.
                    unsafe { view.write(at + i, h, new.key(i, h, d), new.value(i, h, d)) };
                }
            }
        };
        if tasks == 1 {
            job(0);
        } else {
            par.run(tasks, &job);
        }
    }
    arena.set_len(layer, at + new.n);
    Ok(())
}

/// Elements of new keys below which [`append`] does not fan out.
const MIN_PARALLEL_APPEND: usize = 1 << 14;

/// `F.normalize(x, p=2, eps=1e-12)`.
fn normalise(x: &mut [f32]) {
    let n = libm::sqrtf(x.iter().map(|v| v * v).sum::<f32>()).max(1e-12);
    for v in x.iter_mut() {
        *v /= n;
    }
}
