//! 2D rotary position embedding as upstream's `RotaryPositionEmbedding2D`: the first half of each
//! head rotates by the token's row, the second half by its column; within a half, element `j`
//! pairs with `j + half/2` at frequency `base^(-2j/half)`.

use super::attention::Isa;
use crate::error::{Error, Result};

/// Length of the cos/sin table for positions `0..=max_pos` and `head_dim`.
pub const fn rope_table_len(head_dim: usize, max_pos: usize) -> usize {
    2 * (max_pos + 1) * (head_dim / 4)
}

/// Fills `table` with `[cos | sin]` rows, one per position, `head_dim/4` frequencies each.
/// Does nothing if `table` is shorter than [`rope_table_len`]; [`try_rope_table`] reports it.
pub fn rope_table(base: f32, head_dim: usize, max_pos: usize, table: &mut [f32]) {
    let _ = try_rope_table(base, head_dim, max_pos, table);
}

/// [`rope_table`], failing on a short table or a head width that is not a multiple of 4.
pub fn try_rope_table(base: f32, head_dim: usize, max_pos: usize, table: &mut [f32]) -> Result<()> {
    if !head_dim.is_multiple_of(4)
        || max_pos
            .checked_add(1)
            .and_then(|p| p.checked_mul(head_dim / 2))
            .is_none_or(|n| table.len() < n)
    {
        return Err(Error::BadInput {
            what: "rope_table: head_dim not a multiple of 4, or table too short",
        });
    }
    let nf = head_dim / 4;
    let half = (head_dim / 2) as f32;
    for p in 0..=max_pos {
        for j in 0..nf {
            // Upstream computes these in f32: inv_freq = 1 / base^(2j/half), angle = p * inv_freq.
            let inv_freq = 1.0 / libm::powf(base, (2 * j) as f32 / half);
            let angle = p as f32 * inv_freq;
            table[2 * p * nf + j] = libm::cosf(angle);
            table[2 * p * nf + nf + j] = libm::sinf(angle);
        }
    }
    Ok(())
}

/// Rotates `heads` heads of `tokens` rows of `x` (row stride `stride`, head `h` at `h*head_dim`).
/// `pos(t)` gives token `t`'s (row, column) position, both `<= max_pos` of `table`.
/// Does nothing if the shapes or positions are unusable; [`try_apply_rope_2d`] reports them.
pub fn apply_rope_2d(
    x: &mut [f32],
    tokens: usize,
    stride: usize,
    heads: usize,
    head_dim: usize,
    table: &[f32],
    pos: &dyn Fn(usize) -> (usize, usize),
) {
    let _ = try_apply_rope_2d(x, tokens, stride, heads, head_dim, table, pos);
}

/// [`apply_rope_2d`], failing (before touching `x`) on a head width that is not a multiple of
/// 4, a short `x`, or a position past the end of `table`.
pub fn try_apply_rope_2d(
    x: &mut [f32],
    tokens: usize,
    stride: usize,
    heads: usize,
    head_dim: usize,
    table: &[f32],
    pos: &dyn Fn(usize) -> (usize, usize),
) -> Result<()> {
    try_apply_rope_2d_isa(Isa::best(), x, tokens, stride, heads, head_dim, table, pos)
}

/// [`try_apply_rope_2d`] compiled for `isa` (AVX-512: the same loops at 16 lanes, bit-identical,
/// as no multiply and add are fused); the portable build when the CPU lacks it or for any other.
#[allow(clippy::too_many_arguments)]
pub fn try_apply_rope_2d_isa(
    isa: Isa,
    x: &mut [f32],
    tokens: usize,
    stride: usize,
    heads: usize,
    head_dim: usize,
    table: &[f32],
    pos: &dyn Fn(usize) -> (usize, usize),
) -> Result<()> {
    check_rope_2d(x.len(), tokens, stride, heads, head_dim, table, pos)?;
    if tokens == 0 {
        return Ok(());
    }
    #[cfg(target_arch = "x86_64")]
    if isa == Isa::Avx512 && isa.is_available() {
        // SAFETY: the CPU has AVX-512F (checked just above).
        unsafe { rotate_avx512(x, tokens, stride, heads, head_dim, table, pos) };
        return Ok(());
    }
    let _ = isa;
    rotate(x, tokens, stride, heads, head_dim, table, pos);
    Ok(())
}

/// # Safety
/// The CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn rotate_avx512(x: &mut [f32], tokens: usize, stride: usize, heads: usize, head_dim: usize, table: &[f32], pos: &dyn Fn(usize) -> (usize, usize)) {
    rotate(x, tokens, stride, heads, head_dim, table, pos)
}

/// The rotation of checked shapes (the caller ran [`check_rope_2d`]); inlined into each
/// instruction set's build.
#[inline(always)]
fn rotate(x: &mut [f32], tokens: usize, stride: usize, heads: usize, head_dim: usize, table: &[f32], pos: &dyn Fn(usize) -> (usize, usize)) {
    let rows = if head_dim == 0 { usize::MAX } else { table.len() / (head_dim / 2) };
    let nf = head_dim / 4;
    let half = head_dim / 2;
    for t in 0..tokens {
        let (py, px) = pos(t);
        if py.max(px) >= rows {
            continue; // only if `pos` changed its answer since the check
        }
        let row = &mut x[t * stride..t * stride + heads * head_dim];
        for h in 0..heads {
            let head = &mut row[h * head_dim..(h + 1) * head_dim];
            for (part, p) in [(0usize, py), (half, px)] {
                let cos = &table[2 * p * nf..2 * p * nf + nf];
                let sin = &table[2 * p * nf + nf..2 * p * nf + 2 * nf];
                let seg = &mut head[part..part + half];
                let (lo, hi) = seg.split_at_mut(nf);
                for (((a, b), c), s) in lo.iter_mut().zip(hi.iter_mut()).zip(cos).zip(sin) {
                    let (x0, x1) = (*a, *b);
                    *a = x0 * c - x1 * s;
                    *b = x1 * c + x0 * s;
                }
            }
        }
    }
}

/// The checks of [`try_apply_rope_2d`] on an `x` of `x_len` elements, without rotating: a
/// caller that splits the rows over threads checks all of them once, up front.
pub fn check_rope_2d(
    x_len: usize,
    tokens: usize,
    stride: usize,
    heads: usize,
    head_dim: usize,
    table: &[f32],
    pos: &dyn Fn(usize) -> (usize, usize),
) -> Result<()> {
    if tokens == 0 {
        return Ok(());
    }
    let width = heads.checked_mul(head_dim);
    let need = width.and_then(|w| (tokens - 1).checked_mul(stride)?.checked_add(w));
    if !head_dim.is_multiple_of(4) || need.is_none_or(|n| x_len < n) {
        return Err(Error::BadInput {
            what: "rope: head_dim not a multiple of 4, or x too short",
        });
    }
    let rows = if head_dim == 0 {
        usize::MAX
    } else {
        table.len() / (head_dim / 2)
    };
    if (0..tokens).any(|t| {
        let (py, px) = pos(t);
        py.max(px) >= rows
    }) {
        return Err(Error::BadInput {
            what: "rope: position past the end of the table",
        });
    }
    Ok(())
}
