//! Winograd F(2×2, 3×3) for stride-1 3×3 convolutions in f32 (the DPT heads' large maps).
//!
//! Each 2×2 output tile is `Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A` of its 4×4 input patch `d`: per tile
//! and channel pair, 16 products instead of 36 (2.25× fewer multiplies). Over the channels the
//! 16 element-wise products become 16 GEMMs, `M_ξ = V_ξ · U_ξᵀ` (tiles × cin by cout × cin),
//! run on the f32 GEMM ([`super::gemm::matmul`]). The transforms cost O(channels) per tile.
//!
//! All memory is the caller's: the transformed weights `U` (16 · cout · cin) and, per block of
//! at most [`TILES`] tiles, the transformed inputs `V` and products `M`, in one `work` slice
//! ([`work_len`]); blocking over tiles keeps that bounded whatever the map's size.
//!
//! Not bit-identical to the direct convolution (the transforms round differently); the error
//! is bounded by γ_n · E with E the transform of the magnitudes (see `tests/winograd.rs`).

use super::conv::ConvShape;
use super::gemm::{matmul, Dense};
use crate::error::{Error, Result};
use crate::parallel::{split_range, Parallel, SharedMut};
use crate::weights::{Linear, Matrix, WeightData};

/// Tiles per block: each of the 16 GEMMs then has this many rows (one packed A block of the
/// GEMM's, so its weight panels are packed once per block).
pub const TILES: usize = 512;

/// Channels the transforms handle at once (stack arrays, vectorised by the compiler).
const CH: usize = 64;

/// f32 elements of the transformed weights of a `cin → cout` convolution.
pub const fn weights_len(cin: usize, cout: usize) -> usize {
    16 * cin * cout
}

/// f32 elements of `work` for [`conv2d`] of a `cin → cout` convolution with blocks of `tiles`
/// tiles: the transformed weights, then one block's transformed inputs and products.
pub const fn work_len(cin: usize, cout: usize, tiles: usize) -> usize {
    weights_len(cin, cout) + 16 * tiles * (cin + cout)
}

/// Whether [`conv2d`] computes this convolution: 3×3, stride 1, weights in torch's
/// `[cout][cin][3][3]` row-major layout (f32, f16, or int8 computing in f32: the transform
/// reads them dequantised), not packed for a low-precision kernel.
pub fn applies(s: &ConvShape, conv: &Linear<'_>) -> bool {
    s.k == 3 && s.stride == 1 && s.pad <= 2 && !conv.w.k_major && conv.packed.is_none() && conv.w.cols == 9 * s.cin
}

/// `U_ξ[co][ci] = (G g Gᵀ)_ξ` for every output `co` and input `ci` of `w` (`cout × 9·cin`, K in
/// torch's `(ci, ky, kx)` order), into `u` (`16 · cout · cin`, plane ξ = 4i + j row-major).
pub fn transform_weights(par: &dyn Parallel, w: &Matrix<'_>, u: &mut [f32]) -> Result<()> {
    let (cout, k) = (w.rows, w.cols);
    if w.k_major || !k.is_multiple_of(9) || u.len() < 16 * cout * (k / 9) {
        return Err(Error::BadInput { what: "winograd: weights are not a row-major 3x3 convolution's, or u is short" });
    }
    let cin = k / 9;
    let plane = cout * cin;
    let us = SharedMut::new(&mut u[..16 * plane]);
    let tasks = par.threads().clamp(1, cout.max(1));
    par.run(tasks, &|t| {
        let rows = split_range(cout, tasks, t);
        // SAFETY: task `t` writes rows `rows` of every plane only.
        let mut planes: [&mut [f32]; 16] = core::array::from_fn(|x| unsafe { us.slice(x * plane + rows.start * cin..x * plane + rows.end * cin) });
        // A block of channels at a time, so each plane is written in runs of `CB`, not one
        // value in every plane per channel (16 streams 4·cout·cin bytes apart).
        const CB: usize = 16;
        let mut tile = [[0f32; CB]; 16];
        for (r, co) in rows.clone().enumerate() {
            for c0 in (0..cin).step_by(CB) {
                let c = CB.min(cin - c0);
                for (i, ci) in (c0..c0 + c).enumerate() {
                    let mut g = [0f32; 9];
                    match w.data {
                        WeightData::F32(d) => g.copy_from_slice(&d[co * k + ci * 9..co * k + ci * 9 + 9]),
                        _ => g.iter_mut().enumerate().for_each(|(t, v)| *v = w.at(co, ci * 9 + t)),
                    }
                    for (x, v) in weight_tile(&g).into_iter().enumerate() {
                        tile[x][i] = v;
                    }
                }
                for (pl, t) in planes.iter_mut().zip(&tile) {
                    pl[r * cin + c0..r * cin + c0 + c].copy_from_slice(&t[..c]);
                }
            }
        }
    });
    Ok(())
}

/// `G g Gᵀ` of one 3×3 kernel (row-major), G = [[1,0,0],[½,½,½],[½,−½,½],[0,0,1]].
fn weight_tile(g: &[f32; 9]) -> [f32; 16] {
    let col = |a: f32, b: f32, c: f32| [a, 0.5 * (a + b + c), 0.5 * (a - b + c), c];
    // Over the rows (ky), then the columns (kx).
    let t: [[f32; 4]; 3] = core::array::from_fn(|kx| col(g[kx], g[3 + kx], g[6 + kx]));
    let mut u = [0f32; 16];
    for i in 0..4 {
        let r = col(t[0][i], t[1][i], t[2][i]);
        u[4 * i..4 * i + 4].copy_from_slice(&r);
    }
    u
}

/// The convolution of `x` (of `relu(x)` if `relu`) with `conv` (see [`applies`]), out HWC.
/// `work`: at least [`work_len`]`(cin, cout, 1)`, the blocks as many tiles as it holds (up to
/// [`TILES`]); `gemm`: the f32 GEMM's scratch.
#[allow(clippy::too_many_arguments)] // the convolution's operands plus its two scratch areas
pub fn conv2d(par: &dyn Parallel, x: &[f32], s: ConvShape, conv: &Linear<'_>, relu: bool, out: &mut [f32], work: &mut [f32], gemm: &mut [f32]) -> Result<()> {
    if !applies(&s, conv) || x.len() < s.h * s.w * s.cin || s.h + 2 * s.pad < 3 || s.w + 2 * s.pad < 3 {
        return Err(Error::BadInput { what: "winograd: not a stride-1 3x3 f32 convolution of this input" });
    }
    let (cin, cout) = (s.cin, conv.out_dim());
    let (oh, ow) = s.out_hw();
    if out.len() < oh * ow * cout {
        return Err(Error::BufferTooSmall { what: "winograd output", needed: (oh * ow * cout) as u64, got: out.len() as u64 });
    }
    if conv.b.is_some_and(|b| b.len() < cout) {
        return Err(Error::BadInput { what: "winograd: bias shorter than cout" });
    }
    let need = work_len(cin, cout, 1);
    if work.len() < need {
        return Err(Error::BufferTooSmall { what: "winograd work", needed: need as u64, got: work.len() as u64 });
    }
    let (u, rest) = work.split_at_mut(weights_len(cin, cout));
    transform_weights(par, &conv.w, u)?;
    let u: &[f32] = u;
    let (th, tw) = (oh.div_ceil(2), ow.div_ceil(2));
    let tiles = th * tw;
    let tb = (rest.len() / (16 * (cin + cout))).min(TILES).min(tiles.max(1));
    let (v, m) = rest[..16 * tb * (cin + cout)].split_at_mut(16 * tb * cin);
    let mut t0 = 0;
    while t0 < tiles {
        let n = tb.min(tiles - t0);
        input_transform(par, x, &s, tw, t0, n, relu, &mut v[..16 * n * cin]);
        for xi in 0..16 {
            let a = Dense::new(&v[xi * n * cin..(xi + 1) * n * cin], n, cin);
            let w = Matrix { data: WeightData::F32(&u[xi * cout * cin..(xi + 1) * cout * cin]), rows: cout, cols: cin, k_major: false };
            matmul(par, &a, &w, None, &mut m[xi * n * cout..(xi + 1) * n * cout], cout, gemm)?;
        }
        output_transform(par, &m[..16 * n * cout], (oh, ow), tw, t0, n, cout, conv.b, out);
        t0 += n;
    }
    Ok(())
}

/// Tiles `t0 .. t0 + n` (row-major over the `tw`-wide tile grid) into `v`: plane ξ holds
/// `(Bᵀ d B)_ξ` of each tile's channels, `n × cin`.
#[allow(clippy::too_many_arguments)] // the map, its geometry and the block of tiles
fn input_transform(par: &dyn Parallel, x: &[f32], s: &ConvShape, tw: usize, t0: usize, n: usize, relu: bool, v: &mut [f32]) {
    let cin = s.cin;
    let plane = n * cin;
    let vs = SharedMut::new(v);
    let tasks = par.threads().clamp(1, n);
    par.run(tasks, &|task| {
        let mine = split_range(n, tasks, task);
        // SAFETY: task `task` writes rows `mine` of every plane only.
        let mut planes: [&mut [f32]; 16] = core::array::from_fn(|p| unsafe { vs.slice(p * plane + mine.start * cin..p * plane + mine.end * cin) });
        // Patch, half-transformed and transformed values, on the stack once per task.
        let (mut d, mut t, mut o) = ([[0f32; CH]; 16], [[0f32; CH]; 16], [[0f32; CH]; 16]);
        for (r, tile) in mine.clone().enumerate() {
            let (ty, tx) = ((t0 + tile) / tw, (t0 + tile) % tw);
            // Padded coordinates of the patch's corner: the image pixel is (iy - pad, ix - pad).
            let (y0, x0) = (2 * ty, 2 * tx);
            let pix = |i: usize, j: usize| -> Option<usize> {
                let (iy, ix) = (y0 + i, x0 + j);
                (iy >= s.pad && iy - s.pad < s.h && ix >= s.pad && ix - s.pad < s.w).then(|| (iy - s.pad) * s.w + ix - s.pad)
            };
            let at: [Option<usize>; 16] = core::array::from_fn(|p| pix(p / 4, p % 4));
            for c0 in (0..cin).step_by(CH) {
                let c = CH.min(cin - c0);
                for (dp, a) in d.iter_mut().zip(&at) {
                    match a {
                        Some(p) => load(dp, &x[p * cin + c0..p * cin + c0 + c]),
                        None => dp.iter_mut().for_each(|v| *v = 0.0),
                    }
                    if relu {
                        dp.iter_mut().for_each(|v| *v = v.max(0.0));
                    }
                }
                transform_in(&d, &mut t, &mut o);
                for (pl, op) in planes.iter_mut().zip(&o) {
                    store(&mut pl[r * cin + c0..r * cin + c0 + c], op);
                }
            }
        }
    });
}

/// `Bᵀ d B` for `CH` channels of a 4×4 patch (d[4i + j]), Bᵀ = [[1,0,−1,0],[0,1,1,0],[0,−1,1,0],
/// [0,1,0,−1]].
#[inline(always)]
fn transform_in(d: &[[f32; CH]; 16], t: &mut [[f32; CH]; 16], o: &mut [[f32; CH]; 16]) {
    // Over the rows i (for each column j), then the columns.
    for j in 0..4 {
        for k in 0..CH {
            let (a, b, e, f) = (d[j][k], d[4 + j][k], d[8 + j][k], d[12 + j][k]);
            t[j][k] = a - e;
            t[4 + j][k] = b + e;
            t[8 + j][k] = e - b;
            t[12 + j][k] = b - f;
        }
    }
    for i in 0..4 {
        for k in 0..CH {
            let (a, b, e, f) = (t[4 * i][k], t[4 * i + 1][k], t[4 * i + 2][k], t[4 * i + 3][k]);
            o[4 * i][k] = a - e;
            o[4 * i + 1][k] = b + e;
            o[4 * i + 2][k] = e - b;
            o[4 * i + 3][k] = b - f;
        }
    }
}

/// The block's products `m` (16 planes of `n × cout`) to output tiles: `Aᵀ M A + bias`, with
/// Aᵀ = [[1,1,1,0],[0,1,−1,−1]], clipped to the `oh × ow` map.
#[allow(clippy::too_many_arguments)] // the products, the map's geometry and the bias
fn output_transform(par: &dyn Parallel, m: &[f32], (oh, ow): (usize, usize), tw: usize, t0: usize, n: usize, cout: usize, bias: Option<&[f32]>, out: &mut [f32]) {
    let plane = n * cout;
    let outs = SharedMut::new(&mut out[..oh * ow * cout]);
    let tasks = par.threads().clamp(1, n);
    par.run(tasks, &|task| {
        let (mut mt, mut s, mut y, mut bv) = ([[0f32; CH]; 16], [[0f32; CH]; 8], [[0f32; CH]; 4], [0f32; CH]);
        for t in split_range(n, tasks, task) {
            let (ty, tx) = ((t0 + t) / tw, (t0 + t) % tw);
            for c0 in (0..cout).step_by(CH) {
                let c = CH.min(cout - c0);
                for (p, mv) in mt.iter_mut().enumerate() {
                    load(mv, &m[p * plane + t * cout + c0..p * plane + t * cout + c0 + c]);
                }
                if let Some(b) = bias {
                    load(&mut bv, &b[c0..c0 + c]);
                }
                // s[4a + j] = (Aᵀ M)[a][j]
                for j in 0..4 {
                    for k in 0..CH {
                        let (a, b, e, f) = (mt[j][k], mt[4 + j][k], mt[8 + j][k], mt[12 + j][k]);
                        s[j][k] = a + b + e;
                        s[4 + j][k] = b - e - f;
                    }
                }
                for a in 0..2 {
                    for k in 0..CH {
                        y[2 * a][k] = s[4 * a][k] + s[4 * a + 1][k] + s[4 * a + 2][k] + bv[k];
                        y[2 * a + 1][k] = s[4 * a + 1][k] - s[4 * a + 2][k] - s[4 * a + 3][k] + bv[k];
                    }
                }
                for (q, yq) in y.iter().enumerate() {
                    let (oy, ox) = (2 * ty + q / 2, 2 * tx + q % 2);
                    if oy < oh && ox < ow {
                        let at = (oy * ow + ox) * cout + c0;
                        // SAFETY: each output pixel belongs to one tile, each tile to one task.
                        store(unsafe { outs.slice(at..at + c) }, yq);
                    }
                }
            }
        }
    });
}

/// `src` (at most `CH` values) into the front of `dst`; a whole chunk as one fixed-size copy
/// (inlined vector moves, not a `memmove` call per 256 bytes).
#[inline(always)]
fn load(dst: &mut [f32; CH], src: &[f32]) {
    match <&[f32; CH]>::try_from(src) {
        // Element-wise: an aggregate copy this size is lowered to a `memmove` call.
        Ok(full) => dst.iter_mut().zip(full).for_each(|(d, s)| *d = *s),
        Err(_) => dst[..src.len()].copy_from_slice(src),
    }
}

/// The front of `src` into `dst` (at most `CH` values), as [`load`].
#[inline(always)]
fn store(dst: &mut [f32], src: &[f32; CH]) {
    let n = dst.len();
    match <&mut [f32; CH]>::try_from(&mut *dst) {
        Ok(full) => full.iter_mut().zip(src).for_each(|(d, s)| *d = *s),
        Err(_) => dst.copy_from_slice(&src[..n]),
    }
}
