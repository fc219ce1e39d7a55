//! `LayerBudget`: how the total token budget is split across layers for the next frame.
//!
//! Upstream: `floor(softmax((1 - s) / τ) · total)`, with `s` each layer's average key score at
//! its last eviction (0 before any) and τ = 0.5. Computed in f32 as torch does, so the integer
//! budgets match upstream's.

use crate::config::MAX_DEPTH;

/// Writes each layer's budget for the coming frame into `out` (as long as `last_scores`, at
/// most [`MAX_DEPTH`] layers).
pub fn layer_budgets(last_scores: &[f32], total: u64, temperature: f32, out: &mut [u64]) {
    let n = last_scores.len().min(out.len()).min(MAX_DEPTH);
    let mut exps = [0.0f32; MAX_DEPTH];
    let mut max = f32::NEG_INFINITY;
    for (e, &s) in exps.iter_mut().zip(&last_scores[..n]) {
        *e = (1.0 - s) / temperature;
        max = max.max(*e);
    }
    let mut sum = 0.0f32;
    for e in exps[..n].iter_mut() {
        *e = libm::expf(*e - max);
        sum += *e;
    }
    let inv = 1.0 / sum;
    let total = total as f32;
    for (o, e) in out[..n].iter_mut().zip(&exps[..n]) {
        let b = *e * inv * total;
        *o = if b.is_finite() && b > 0.0 { b as u64 } else { 0 };
    }
}
