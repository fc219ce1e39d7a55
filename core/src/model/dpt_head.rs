//! `DptHead`: a dense prediction head (DPT) turning four aggregator layers into a per-pixel map
//! and its confidence. Used twice: depth (`exp`, 1 channel) and world points (`inv_log`, 3).
//!
//! Per level: LayerNorm the patch tokens, project (1x1) to the level's width, add the UV
//! sin/cos positional embedding, resize (transposed conv x4, x2, identity, 3x3 stride-2 conv),
//! then a 3x3 conv to `features` channels. Fusion blocks merge the levels coarse to fine,
//! upsampling bilinearly (corners aligned; each block's 1×1 out_conv runs before its upsampling,
//! which it commutes with); the output convolutions run at full resolution
//! after a last bilinear resize and positional embedding. Maps are HWC throughout.
//!
//! Upstream's residual units apply an in-place ReLU to their input before the convolutions, so
//! the residual they add back is `relu(x)`, not `x`; we reproduce that.

use super::workspace::{max, total, Bump};
use crate::config::ModelConfig;
use crate::error::Result;
use crate::kernels::conv::{conv1x1, conv1x1_relu_in, conv2d_staged, conv2d_tap_outputs, conv_stage_len, conv_transpose, conv_transpose_scratch_len, packed_as_tap_outputs, tap_outputs_stage_len, ConvShape};
use crate::kernels::gemm::gemm_scratch_len;
use crate::kernels::resize;
use crate::parallel::{for_row_chunks, Parallel};
use crate::weights::{Linear, Loader, Norm};

/// Channels between the two output convolutions (upstream's `head_features_2`).
pub(crate) const HEAD_FEATURES_2: usize = 32;

/// How the head's main channels are activated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    /// `exp(x)` (depth).
    Exp,
    /// `sign(x)·(exp(|x|) − 1)` (world points).
    InvLog,
}

struct Rcu<'a> {
    conv1: Linear<'a>,
    conv2: Linear<'a>,
}

struct Fusion<'a> {
    rcu1: Option<Rcu<'a>>,
    rcu2: Rcu<'a>,
    out_conv: Linear<'a>,
}

pub struct DptHead<'a> {
    norm: Norm<'a>,
    projects: [Linear<'a>; 4],
    up4: Linear<'a>,
    up2: Linear<'a>,
    down2: Linear<'a>,
    rn: [Linear<'a>; 4],
    fusion: [Fusion<'a>; 4],
    out_conv1: Linear<'a>,
    out_conv2a: Linear<'a>,
    out_conv2b: Linear<'a>,
    out_ch: [usize; 4],
    features: usize,
    main: usize,
    activation: Activation,
}

/// Level sizes of an `h x w` frame: `[4x, 2x, 1x, 1/2x]` of the patch grid.
const fn level_hw(cfg: &ModelConfig, h: usize, w: usize) -> [(usize, usize); 4] {
    let (gh, gw) = cfg.patch_grid(h, w);
    [(4 * gh, 4 * gw), (2 * gh, 2 * gw), (gh, gw), (gh.div_ceil(2), gw.div_ceil(2))]
}

const fn scratch_lens(cfg: &ModelConfig, h: usize, w: usize, threads: usize) -> [usize; 12] {
    let (gh, gw) = cfg.patch_grid(h, w);
    let l = level_hw(cfg, h, w);
    let f = cfg.dpt_features;
    let oc = cfg.dpt_out_channels;
    let g = gh * gw;
    let mut level = 0;
    let mut i = 0;
    while i < 4 {
        level = max(level, l[i].0 * l[i].1 * oc[i]);
        i += 1;
    }
    let fine = l[0].0 * l[0].1 * f;
    let top = 4 * l[0].0 * l[0].1; // 2x the finest level
    // Stages of the packed 3x3 convolutions' input maps (`conv2d_staged`): big map A holds
    // those of the levels and the fusion blocks, the fusion temporaries those of the output
    // convolutions.
    let mut level_stage = max(conv_stage_len(gh, gw, oc[3]), conv_stage_len(l[0].0, l[0].1, f));
    let mut j = 0;
    while j < 4 {
        level_stage = max(level_stage, conv_stage_len(l[j].0, l[j].1, oc[j]));
        j += 1;
    }
    let out_stage = max(conv_stage_len(2 * l[0].0, 2 * l[0].1, f), conv_stage_len(h, w, f / 2));
    // output_conv2's 3x3 with its taps as outputs (`conv2d_tap_outputs`).
    let out_stage = max(out_stage, tap_outputs_stage_len(threads, ConvShape { h, w, cin: f / 2, k: 3, stride: 1, pad: 1 }, HEAD_FEATURES_2));
    [
        g * cfg.head_in_dim(),               // normalised tokens
        g * max(max(oc[0], oc[1]), max(oc[2], oc[3])), // projected tokens
        level,                               // resized level map
        conv_transpose_scratch_len(threads, gh, gw, max(oc[0], oc[1]), 4),
        fine,                                // rn levels 1..4
        l[1].0 * l[1].1 * f,
        l[2].0 * l[2].1 * f,
        l[3].0 * l[3].1 * f,
        max(3 * fine, out_stage),            // fusion temporaries
        max(max(top * f, h * w * HEAD_FEATURES_2), level_stage), // big map A
        max(max(top * f, h * w * (f / 2)), h * w * 4), // big map B (also the 1 + 3 raw outputs)
        gemm_scratch_len(threads),
    ]
}

/// Scratch for one [`DptHead::forward`].
pub const fn scratch_len(cfg: &ModelConfig, h: usize, w: usize, threads: usize) -> usize {
    total(&scratch_lens(cfg, h, w, threads))
}

impl<'a> DptHead<'a> {
    /// The ×4 transposed convolution (what `StreamVggt::conv_transpose_kernel` names).
    pub(crate) fn up4(&self) -> &Linear<'a> {
        &self.up4
    }

    /// Every convolution with its kernel size (1 for the transposed ones, whose K is not
    /// permuted) and whether it is packed with its taps as outputs (the full-resolution
    /// output_conv2 3x3, run by `conv2d_tap_outputs`), for packing (`model::packing`).
    pub(crate) fn convs_mut(&mut self) -> impl Iterator<Item = (&mut Linear<'a>, usize, bool)> {
        let fusion = self.fusion.iter_mut().flat_map(|f| {
            let rcu = f.rcu1.iter_mut().chain([&mut f.rcu2]).flat_map(|r| [(&mut r.conv1, 3, false), (&mut r.conv2, 3, false)]);
            rcu.chain([(&mut f.out_conv, 1, false)])
        });
        self.projects.iter_mut().map(|l| (l, 1, false))
            .chain([(&mut self.up4, 1, false), (&mut self.up2, 1, false), (&mut self.down2, 3, false)])
            .chain(self.rn.iter_mut().map(|l| (l, 3, false)))
            .chain(fusion)
            .chain([(&mut self.out_conv1, 3, false), (&mut self.out_conv2a, 3, true), (&mut self.out_conv2b, 1, false)])
    }

    pub fn load(l: &Loader<'_, 'a>, cfg: &ModelConfig, main: usize, activation: Activation) -> Result<Self> {
        let c2 = cfg.head_in_dim();
        let oc = cfg.dpt_out_channels;
        let f = cfg.dpt_features;
        let pr = l.pp("projects");
        let projects = [
            pr.conv("0", c2, oc[0], 1, true)?,
            pr.conv("1", c2, oc[1], 1, true)?,
            pr.conv("2", c2, oc[2], 1, true)?,
            pr.conv("3", c2, oc[3], 1, true)?,
        ];
        let rs = l.pp("resize_layers");
        let sc = l.pp("scratch");
        let rn = [
            sc.conv("layer1_rn", oc[0], f, 3, false)?,
            sc.conv("layer2_rn", oc[1], f, 3, false)?,
            sc.conv("layer3_rn", oc[2], f, 3, false)?,
            sc.conv("layer4_rn", oc[3], f, 3, false)?,
        ];
        let rcu = |l: &Loader<'_, 'a>| -> Result<Rcu<'a>> {
            Ok(Rcu { conv1: l.conv("conv1", f, f, 3, true)?, conv2: l.conv("conv2", f, f, 3, true)? })
        };
        let fusion = |name: &str, residual: bool| -> Result<Fusion<'a>> {
            let fl = sc.pp(name);
            Ok(Fusion {
                rcu1: if residual { Some(rcu(&fl.pp("resConfUnit1"))?) } else { None },
                rcu2: rcu(&fl.pp("resConfUnit2"))?,
                out_conv: fl.conv("out_conv", f, f, 1, true)?,
            })
        };
        Ok(DptHead {
            norm: l.norm("norm", c2, 1e-5)?,
            projects,
            up4: rs.conv_transpose("0", oc[0], oc[0], 4)?,
            up2: rs.conv_transpose("1", oc[1], oc[1], 2)?,
            down2: rs.conv("3", oc[3], oc[3], 3, true)?,
            rn,
            fusion: [fusion("refinenet1", true)?, fusion("refinenet2", true)?, fusion("refinenet3", true)?, fusion("refinenet4", false)?],
            out_conv1: sc.conv("output_conv1", f, f / 2, 3, true)?,
            out_conv2a: sc.pp("output_conv2").conv("0", f / 2, HEAD_FEATURES_2, 3, true)?,
            out_conv2b: sc.pp("output_conv2").conv("2", HEAD_FEATURES_2, main + 1, 1, true)?,
            out_ch: oc,
            features: f,
            main,
            activation,
        })
    }

    /// Predicts the map (`h x w x main`) and its confidence (`h x w`) from the four kept layer
    /// outputs (`P x 2C` each, patch tokens from row `special`).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        par: &dyn Parallel,
        cfg: &ModelConfig,
        layers: [&[f32]; 4],
        h: usize,
        w: usize,
        out: &mut [f32],
        conf: &mut [f32],
        ws: &mut Bump<'_>,
        threads: usize,
    ) -> Result<()> {
        let lens = scratch_lens(cfg, h, w, threads);
        let (gh, gw) = cfg.patch_grid(h, w);
        let lv = level_hw(cfg, h, w);
        let c2 = cfg.head_in_dim();
        let f = self.features;
        let g = gh * gw;
        let start = cfg.special_tokens() * c2;
        let toks = ws.take(lens[0])?;
        let proj = ws.take(lens[1])?;
        let level = ws.take(lens[2])?;
        let ct = ws.take(lens[3])?;
        let rn: [&mut [f32]; 4] = [ws.take(lens[4])?, ws.take(lens[5])?, ws.take(lens[6])?, ws.take(lens[7])?];
        let tmp = ws.take(lens[8])?;
        let big_a = ws.take(lens[9])?;
        let big_b = ws.take(lens[10])?;
        let gemm = ws.take(lens[11])?;

        for i in 0..4 {
            let oc = self.out_ch[i];
            super::block::layer_norm_rows(par, &layers[i][start..start + g * c2], toks, &self.norm)?;
            let proj = &mut proj[..g * oc];
            conv1x1(par, toks, g, &self.projects[i], proj, gemm)?;
            add_uv_pos_embed(par, proj, gh, gw, oc, w as f64 / h as f64);
            let (lh, lw) = lv[i];
            let src: &[f32] = match i {
                0 => {
                    conv_transpose(par, proj, gh, gw, &self.up4, 4, level, ct)?;
                    &level[..lh * lw * oc]
                }
                1 => {
                    conv_transpose(par, proj, gh, gw, &self.up2, 2, level, ct)?;
                    &level[..lh * lw * oc]
                }
                2 => proj,
                _ => {
                    let s = ConvShape { h: gh, w: gw, cin: oc, k: 3, stride: 2, pad: 1 };
                    conv2d_staged(par, proj, s, &self.down2, level, gemm, big_a, false)?;
                    &level[..lh * lw * oc]
                }
            };
            let s = ConvShape { h: lh, w: lw, cin: oc, k: 3, stride: 1, pad: 1 };
            conv2d_staged(par, src, s, &self.rn[i], rn[i], gemm, big_a, false)?;
        }

        // Fusion, coarse to fine: refinenet4 on level 4 alone, then each finer level joins.
        let (t_sum, rest) = tmp.split_at_mut(lv[0].0 * lv[0].1 * f);
        let (t_a, t_b) = rest.split_at_mut(lv[0].0 * lv[0].1 * f);
        let mut cur_hw = lv[3];
        {
            let n = cur_hw.0 * cur_hw.1 * f;
            t_sum[..n].copy_from_slice(&rn[3][..n]);
        }
        for step in 0..4 {
            let level_idx = 3 - step; // rn level joining (none for the first step)
            let fu = &self.fusion[3 - step];
            let (hh, ww) = cur_hw;
            let n = hh * ww * f;
            if let Some(r1) = &fu.rcu1 {
                // `cur` (the coarser result, already at this size) + rcu1(rn level)
                let lvl = &*rn[level_idx];
                rcu(par, r1, lvl, hh, ww, f, &mut t_a[..n], &mut t_b[..n], gemm, big_a)?;
                add_into(par, &mut t_sum[..n], &t_b[..n], f);
            }
            rcu(par, &fu.rcu2, &t_sum[..n], hh, ww, f, &mut t_a[..n], &mut t_b[..n], gemm, big_a)?;
            let next = if step < 3 { lv[level_idx - 1] } else { (2 * hh, 2 * ww) };
            let m = next.0 * next.1 * f;
            // Upstream upsamples, then applies the 1×1 out_conv; both are linear maps acting on
            // different axes (pixels, channels) and the bilinear weights sum to 1 (so the bias
            // passes through), hence they commute: the conv runs at the coarse size, on a
            // quarter of the pixels.
            conv1x1(par, &t_b[..n], hh * ww, &fu.out_conv, &mut big_a[..n], gemm)?;
            let dst: &mut [f32] = if step < 3 { &mut t_sum[..m] } else { &mut big_b[..m] };
            resize::try_bilinear_align_corners_par(par, &big_a[..n], hh, ww, f, dst, next.0, next.1)?;
            cur_hw = next;
        }

        // Output convolutions at full resolution.
        let (fh, fw) = cur_hw;
        let half = f / 2;
        let s = ConvShape { h: fh, w: fw, cin: f, k: 3, stride: 1, pad: 1 };
        conv2d_staged(par, &big_b[..fh * fw * f], s, &self.out_conv1, &mut big_a[..fh * fw * half], gemm, tmp, false)?;
        resize::try_bilinear_align_corners_par(par, &big_a[..fh * fw * half], fh, fw, half, &mut big_b[..h * w * half], h, w)?;
        add_uv_pos_embed(par, &mut big_b[..h * w * half], h, w, half, w as f64 / h as f64);
        let s = ConvShape { h, w, cin: half, k: 3, stride: 1, pad: 1 };
        let (x2, y2) = (&big_b[..h * w * half], &mut big_a[..h * w * HEAD_FEATURES_2]);
        if packed_as_tap_outputs(&self.out_conv2a, 3) {
            conv2d_tap_outputs(par, x2, s, &self.out_conv2a, y2, tmp, false)?;
        } else {
            conv2d_staged(par, x2, s, &self.out_conv2a, y2, gemm, tmp, false)?;
        }
        let oc = self.main + 1;
        let res = &mut big_b[..h * w * oc];
        conv1x1_relu_in(par, &big_a[..h * w * HEAD_FEATURES_2], h * w, &self.out_conv2b, res, gemm)?;
        let (main, activation) = (self.main, self.activation);
        let res: &[f32] = res;
        let conf = &mut conf[..h * w];
        // The confidence is split alongside the map: task rows of `out` are the same pixels.
        let conf_rows = crate::parallel::SharedMut::new(conf);
        for_row_chunks(par, &mut out[..h * w * main], main, &|pixels, out| {
            // SAFETY: the tasks' pixel ranges are disjoint.
            let conf = unsafe { conf_rows.slice(pixels.clone()) };
            for ((p, o), cf) in pixels.zip(out.chunks_exact_mut(main)).zip(conf.iter_mut()) {
                let px = &res[p * oc..(p + 1) * oc];
                for (o, v) in o.iter_mut().zip(px) {
                    *o = match activation {
                        Activation::Exp => libm::expf(*v),
                        Activation::InvLog => libm::copysignf(libm::expm1f(v.abs()), *v),
                    };
                }
                *cf = 1.0 + libm::expf(px[main]);
            }
        });
        Ok(())
    }
}

/// Residual conv unit on `x` (`h x w x f`): `out = conv2(relu(conv1(relu(x)))) + relu(x)`.
/// Upstream's ReLU is in place, but nothing reads `x` after the unit, so here both ReLUs are
/// applied as the convolutions gather their rows and in the residual add (`x` is left as it
/// was): bit-identical, two passes over the map fewer. `stage`: the convolutions' input stage.
#[allow(clippy::too_many_arguments)]
fn rcu(par: &dyn Parallel, u: &Rcu<'_>, x: &[f32], h: usize, w: usize, f: usize, mid: &mut [f32], out: &mut [f32], gemm: &mut [f32], stage: &mut [f32]) -> Result<()> {
    let s = ConvShape { h, w, cin: f, k: 3, stride: 1, pad: 1 };
    conv2d_staged(par, x, s, &u.conv1, mid, gemm, stage, true)?;
    conv2d_staged(par, mid, s, &u.conv2, out, gemm, stage, true)?;
    add_relu_into(par, out, x, f);
    Ok(())
}

/// `dst += relu(src)` on maps with `c` channels, pixels split over the executor.
fn add_relu_into(par: &dyn Parallel, dst: &mut [f32], src: &[f32], c: usize) {
    for_row_chunks(par, dst, c, &|px, d| {
        for (d, s) in d.iter_mut().zip(&src[px.start * c..]) {
            *d += s.max(0.0);
        }
    });
}

/// `dst += src` on maps with `c` channels, pixels split over the executor.
fn add_into(par: &dyn Parallel, dst: &mut [f32], src: &[f32], c: usize) {
    for_row_chunks(par, dst, c, &|px, d| {
        for (d, s) in d.iter_mut().zip(&src[px.start * c..]) {
            *d += *s;
        }
    });
}

/// Adds upstream's UV positional embedding (x 0.1) to an `h x w x c` map: pixel coordinates
/// spread over `[-span, span]` normalised by the image diagonal, each axis embedded as
/// `[sin, cos]` of `c/4` frequencies `100^(-j/(c/4))` (x first, then y). The x half depends on
/// the column only and the y half on the row only, so each sin/cos is computed once per column
/// or row, not per pixel.
fn add_uv_pos_embed(par: &dyn Parallel, map: &mut [f32], h: usize, w: usize, c: usize, aspect: f64) {
    let diag = libm::sqrt(aspect * aspect + 1.0);
    let (span_x, span_y) = (aspect / diag, 1.0 / diag);
    // torch.linspace(-span*(n-1)/n, span*(n-1)/n, n), in f32 as the grid's dtype.
    let lin = |i: usize, n: usize, span: f64| -> f64 {
        let lo = -span * (n as f64 - 1.0) / n as f64;
        let v = if n == 1 { lo } else { lo + (2.0 * -lo) * i as f64 / (n as f64 - 1.0) };
        v as f32 as f64
    };
    let q = c / 4;
    // omega_j = 100^(-j/q), as a running product.
    let ratio = if q > 0 { libm::pow(100.0, -1.0 / q as f64) } else { 1.0 };
    // Frequencies j0..j1 of one axis at `coord`: dst = [0.1 sin(coord omega_j) | 0.1 cos(..)].
    // omega_j is the same running product for every block, so every value is as upstream's.
    let embed = |coord: f64, j0: usize, j1: usize, dst: &mut [f32]| {
        let nj = j1 - j0;
        let mut omega = 1.0f64;
        for j in 0..j1 {
            if j >= j0 {
                let a = coord * omega;
                dst[j - j0] = (0.1 * libm::sin(a)) as f32;
                dst[nj + j - j0] = (0.1 * libm::cos(a)) as f32;
            }
            omega *= ratio;
        }
    };
    // `px[off + j0..off + j1] += sin`, `px[off + q + j0..] += cos` from a table entry.
    let add = |px: &mut [f32], off: usize, j0: usize, t: &[f32]| {
        let nj = t.len() / 2;
        for (m, v) in px[off + j0..off + j0 + nj].iter_mut().zip(&t[..nj]) {
            *m += *v;
        }
        for (m, v) in px[off + q + j0..off + q + j0 + nj].iter_mut().zip(&t[nj..]) {
            *m += *v;
        }
    };
    // Each task takes whole image rows: the y half is one table per row, the x half a table
    // per block of columns, both on the stack (recomputing the columns' table per task costs
    // w x q sines, nothing beside the map's h x w x q additions). Very wide maps go in blocks
    // of frequencies.
    const TABLE: usize = 4096;
    let jb = q.clamp(1, TABLE / 2);
    let cols_per_block = TABLE / (2 * jb);
    for_row_chunks(par, &mut map[..h * w * c], w * c, &|rows, chunk| {
        let mut table = [0f32; TABLE];
        for j0 in (0..q).step_by(jb) {
            let j1 = (j0 + jb).min(q);
            let e = 2 * (j1 - j0);
            for x0 in (0..w).step_by(cols_per_block) {
                let nb = cols_per_block.min(w - x0);
                for b in 0..nb {
                    embed(lin(x0 + b, w, span_x), j0, j1, &mut table[b * e..(b + 1) * e]);
                }
                for y in 0..rows.len() {
                    for b in 0..nb {
                        add(&mut chunk[(y * w + x0 + b) * c..][..c], 0, j0, &table[b * e..(b + 1) * e]);
                    }
                }
            }
            for (y, row) in rows.clone().zip(chunk.chunks_exact_mut(w * c)) {
                embed(lin(y, h, span_y), j0, j1, &mut table[..e]);
                for px in row.chunks_exact_mut(c) {
                    add(px, 2 * q, j0, &table[..e]);
                }
            }
        }
    });
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::add_uv_pos_embed;
    use std::vec::Vec;
    use crate::parallel::{Parallel, Sequential};

    /// Two tasks on the calling thread, in reverse order: any overlap or order dependence of
    /// the split shows.
    struct Reversed;
    impl Parallel for Reversed {
        fn threads(&self) -> usize {
            2
        }
        fn run(&self, tasks: usize, job: &(dyn Fn(usize) + Sync)) {
            (0..tasks).rev().for_each(job);
        }
    }

    /// The embedding as written first: per frequency, a strided pass over the map.
    fn reference(map: &mut [f32], h: usize, w: usize, c: usize, aspect: f64) {
        let diag = libm::sqrt(aspect * aspect + 1.0);
        let (span_x, span_y) = (aspect / diag, 1.0 / diag);
        let lin = |i: usize, n: usize, span: f64| -> f64 {
            let lo = -span * (n as f64 - 1.0) / n as f64;
            let v = if n == 1 { lo } else { lo + (2.0 * -lo) * i as f64 / (n as f64 - 1.0) };
            v as f32 as f64
        };
        let q = c / 4;
        let ratio = if q > 0 { libm::pow(100.0, -1.0 / q as f64) } else { 1.0 };
        for (axis, n) in [(0usize, w), (1, h)] {
            for i in 0..n {
                let coord = if axis == 0 { lin(i, w, span_x) } else { lin(i, h, span_y) };
                let mut omega = 1.0f64;
                for j in 0..q {
                    let a = coord * omega;
                    let (sin, cos) = ((0.1 * libm::sin(a)) as f32, (0.1 * libm::cos(a)) as f32);
                    let ch = axis * 2 * q + j;
                    for p in 0..h * w {
                        let (y, x) = (p / w, p % w);
                        if (axis == 0 && x == i) || (axis == 1 && y == i) {
                            map[p * c + ch] += sin;
                            map[p * c + ch + q] += cos;
                        }
                    }
                    omega *= ratio;
                }
            }
        }
    }

    #[test]
    fn uv_pos_embed_matches_the_strided_form_bit_for_bit() {
        // c = 8200: q = 2050 frequencies, more than one stack table holds (two blocks);
        // 18 x 130 x 16 is over the parallel threshold, so it is split.
        for (h, w, c) in [(3, 5, 16), (18, 130, 16), (7, 6, 30), (2, 3, 8200), (1, 1, 8)] {
            let base: Vec<f32> = (0..h * w * c).map(|i| (i % 97) as f32 * 0.01 - 0.3).collect();
            let mut want = base.clone();
            reference(&mut want, h, w, c, w as f64 / h as f64);
            for par in [&Sequential as &dyn Parallel, &Reversed] {
                let mut got = base.clone();
                add_uv_pos_embed(par, &mut got, h, w, c, w as f64 / h as f64);
                assert!(got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()), "{h}x{w}x{c}");
            }
        }
    }
}
