//! LayerNorm over the last dimension (torch `nn.LayerNorm`: biased variance, eps inside the root).

use crate::weights::Norm;

/// Normalises each `norm.dim`-wide row of `x` in place.
pub fn layer_norm(x: &mut [f32], norm: &Norm<'_>) {
    for row in x.chunks_exact_mut(norm.dim) {
        layer_norm_row(row, norm);
    }
}

/// Normalises each row of `src` into the matching row of `dst`.
pub fn layer_norm_into(src: &[f32], dst: &mut [f32], norm: &Norm<'_>) {
    for (s, d) in src.chunks_exact(norm.dim).zip(dst.chunks_exact_mut(norm.dim)) {
        d.copy_from_slice(s);
        layer_norm_row(d, norm);
    }
}

fn layer_norm_row(row: &mut [f32], norm: &Norm<'_>) {
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    let inv = 1.0 / libm::sqrtf(var + norm.eps);
    match (norm.weight, norm.bias) {
        (Some(w), Some(b)) => {
            for ((v, w), b) in row.iter_mut().zip(w).zip(b) {
                *v = (*v - mean) * inv * w + b;
            }
        }
        _ => {
            for v in row.iter_mut() {
                *v = (*v - mean) * inv;
            }
        }
    }
}
