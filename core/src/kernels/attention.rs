//! Blockwise online-softmax attention (the FlashAttention recurrence): keys and values are
//! visited block by block with a running max and running sum per query, so the `Nq x Nk` score
//! matrix never exists and scratch is O(block), whatever the cache length.

use crate::error::{Error, Result};
use crate::parallel::{split_range, Parallel, SharedMut};
use half::f16;

/// Storage of one K or V block.
#[derive(Clone, Copy)]
pub enum KvData<'a> {
    F32(&'a [f32]),
    F16(&'a [f16]),
}

impl KvData<'_> {
    #[inline]
    fn get(&self, i: usize) -> f32 {
        match self {
            KvData::F32(d) => d[i],
            KvData::F16(d) => d[i].to_f32(),
        }
    }
}

/// `len` tokens of keys and values; element `d` of head `h` of token `t` is at
/// `t * token_stride + h * head_stride + d` in both `k` and `v`.
#[derive(Clone, Copy)]
pub struct KvBlock<'a> {
    pub k: KvData<'a>,
    pub v: KvData<'a>,
    pub len: usize,
    pub token_stride: usize,
    pub head_stride: usize,
}

/// A sequence of KV blocks, visited in order.
pub trait KvBlocks: Sync {
    fn for_each_block(&self, f: &mut dyn FnMut(&KvBlock<'_>));
}

impl KvBlocks for KvBlock<'_> {
    fn for_each_block(&self, f: &mut dyn FnMut(&KvBlock<'_>)) {
        f(self)
    }
}

impl KvBlocks for [KvBlock<'_>] {
    fn for_each_block(&self, f: &mut dyn FnMut(&KvBlock<'_>)) {
        for b in self {
            f(b)
        }
    }
}

/// Keys scored per step of the recurrence.
const TILE: usize = 64;

/// Scratch (f32 elements) for [`attention`] with `threads` tasks and heads of `head_dim`.
pub const fn attention_scratch_len(threads: usize, head_dim: usize) -> usize {
    threads * (TILE + head_dim)
}

/// The queries' shape: `n` tokens, `heads` heads of `head_dim`, query `i` head `h` at
/// `i * stride + h * head_dim`. The output uses the same layout with its own stride.
#[derive(Clone, Copy, Debug)]
pub struct Heads {
    pub n: usize,
    pub heads: usize,
    pub head_dim: usize,
}

/// `out = softmax(q · kᵀ / √d) · v` per head, over every block of `kv`.
pub fn attention(
    par: &dyn Parallel,
    shape: Heads,
    q: &[f32],
    q_stride: usize,
    kv: &dyn KvBlocks,
    out: &mut [f32],
    out_stride: usize,
    scratch: &mut [f32],
) -> Result<()> {
    let Heads { n, heads, head_dim: d } = shape;
    let width = heads * d;
    if n == 0 {
        return Ok(());
    }
    if q.len() < (n - 1) * q_stride + width || out.len() < (n - 1) * out_stride + width {
        return Err(Error::BadInput { what: "attention: query or output buffer too short" });
    }
    let tasks = par.threads().max(1).min(n);
    let per = TILE + d;
    if scratch.len() < tasks * per {
        return Err(Error::BufferTooSmall { what: "attention scratch", needed: (tasks * per) as u64, got: scratch.len() as u64 });
    }
    let scale = 1.0 / libm::sqrtf(d as f32);
    let o = SharedMut::new(out);
    let s = SharedMut::new(scratch);
    par.run(tasks, &|t| {
        let rows = split_range(n, tasks, t);
        if rows.is_empty() {
            return;
        }
        // SAFETY: task t owns rows `rows` of out and its scratch slice.
        let out = unsafe { o.slice(rows.start * out_stride..(rows.end - 1) * out_stride + width) };
        let scr = unsafe { s.slice(t * per..(t + 1) * per) };
        let (scores, acc) = scr.split_at_mut(TILE);
        for (i, qi) in rows.clone().enumerate() {
            for h in 0..heads {
                let qv = &q[qi * q_stride + h * d..qi * q_stride + (h + 1) * d];
                acc.fill(0.0);
                let mut max = f32::NEG_INFINITY;
                let mut sum = 0.0f32;
                kv.for_each_block(&mut |b| {
                    let mut t0 = 0;
                    while t0 < b.len {
                        let tl = TILE.min(b.len - t0);
                        let mut tile_max = f32::NEG_INFINITY;
                        for j in 0..tl {
                            let base = (t0 + j) * b.token_stride + h * b.head_stride;
                            let mut dot = 0.0f32;
                            for e in 0..d {
                                dot += qv[e] * b.k.get(base + e);
                            }
                            scores[j] = dot * scale;
                            tile_max = tile_max.max(scores[j]);
                        }
                        let new_max = max.max(tile_max);
                        let correction = libm::expf(max - new_max);
                        sum *= correction;
                        for a in acc.iter_mut() {
                            *a *= correction;
                        }
                        for j in 0..tl {
                            let p = libm::expf(scores[j] - new_max);
                            sum += p;
                            let base = (t0 + j) * b.token_stride + h * b.head_stride;
                            for e in 0..d {
                                acc[e] += p * b.v.get(base + e);
                            }
                        }
                        max = new_max;
                        t0 += tl;
                    }
                });
                let inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
                let dst = &mut out[i * out_stride + h * d..i * out_stride + (h + 1) * d];
                for (o, a) in dst.iter_mut().zip(acc.iter()) {
                    *o = a * inv;
                }
            }
        }
    });
    Ok(())
}
