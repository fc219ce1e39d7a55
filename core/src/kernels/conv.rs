//! Convolutions on HWC feature maps, all lowered onto [`gemm::matmul`](super::gemm::matmul):
//! a `k x k` convolution reads its input through an im2col [`RowSource`] (gathered while the
//! GEMM packs, never materialised); a stride-`k` transposed convolution is one GEMM followed by
//! a scatter of each input pixel's `k x k` output patch.
//!
//! The im2col columns run tap-major, `(ky, kx, ci)`, whenever a pixel's channels are at least
//! as many as a kernel row's taps (every DPT convolution): each run is then one contiguous
//! slice of the HWC map, and the GEMM permutes the weights' K while it packs them. With fewer
//! channels (the RGB patch embedding) the columns keep torch's `(ci, ky, kx)` order, whose runs
//! are a kernel row of one channel.
//!
//! The `*_relu_in` forms convolve `relu(x)`, applying the ReLU as rows are gathered, so the DPT
//! residual units need no pass over their maps to activate them.
//!
//! A layer whose weights were packed for bf16 or int8 compute (`Linear::packed`, in the order
//! [`conv_taps`] names) runs on the low-precision driver instead, reading the same im2col rows.

use super::gemm::{gemm_scratch_len, matmul, matmul_tap_major, Dense, RowSource};
use crate::error::{Error, Result};
use crate::parallel::Parallel;
use crate::weights::Linear;

/// Geometry of a square-kernel convolution on an `h x w x cin` HWC map.
#[derive(Clone, Copy, Debug)]
pub struct ConvShape {
    pub h: usize,
    pub w: usize,
    pub cin: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
}

impl ConvShape {
    pub const fn out_hw(&self) -> (usize, usize) {
        (
            (self.h + 2 * self.pad - self.k) / self.stride + 1,
            (self.w + 2 * self.pad - self.k) / self.stride + 1,
        )
    }
}

/// The im2col view with columns `(ci, ky, kx)`, as torch lays out the weights.
struct Im2col<'a> {
    x: &'a [f32],
    s: ConvShape,
    ow: usize,
    rows: usize,
}

/// The im2col view with columns `(ky, kx, ci)`: runs are contiguous channel slices.
struct Im2colTapMajor<'a>(Im2col<'a>);

/// Another source's rows with ReLU applied as they are gathered: a convolution of `relu(x)`
/// without a pass over the map to write it (the DPT residual units' activations).
struct Relu<S>(S);

impl<S: RowSource> RowSource for Relu<S> {
    fn rows(&self) -> usize {
        self.0.rows()
    }
    fn cols(&self) -> usize {
        self.0.cols()
    }
    fn row_segment(&self, r: usize, k0: usize, dst: &mut [f32]) {
        self.0.row_segment(r, k0, dst);
        super::act::relu(dst);
    }
    fn pack_rows(&self, r0: usize, rows: usize, k0: usize, kc: usize, dst: &mut [f32], ld: usize) {
        self.0.pack_rows(r0, rows, k0, kc, dst, ld);
        for i in 0..rows {
            super::act::relu(&mut dst[i * ld..i * ld + kc]);
        }
    }
    fn validate(&self) -> Result<()> {
        self.0.validate()
    }
}

impl RowSource for Im2colTapMajor<'_> {
    fn rows(&self) -> usize {
        self.0.rows
    }
    fn cols(&self) -> usize {
        self.0.cols()
    }
    /// One run per kernel tap: the tap's input pixel is found once, and the run is either a
    /// plain copy of its channels or zeros (padding).
    fn row_segment(&self, r: usize, k0: usize, dst: &mut [f32]) {
        let Im2col { x, s, ow, .. } = self.0;
        let (k, cin) = (s.k, s.cin);
        let (oy, ox) = (r / ow, r % ow);
        let (mut tap, mut ci) = (k0 / cin, k0 % cin);
        let mut i = 0;
        while i < dst.len() {
            let run = (cin - ci).min(dst.len() - i);
            let out = &mut dst[i..i + run];
            // Padded coordinates: the image pixel is (iy - pad, ix - pad).
            let (iy, ix) = (oy * s.stride + tap / k, ox * s.stride + tap % k);
            if iy < s.pad || iy - s.pad >= s.h || ix < s.pad || ix - s.pad >= s.w {
                out.fill(0.0);
            } else {
                let at = ((iy - s.pad) * s.w + ix - s.pad) * cin + ci;
                out.copy_from_slice(&x[at..at + run]);
            }
            i += run;
            ci = 0;
            tap += 1;
        }
    }
    fn validate(&self) -> Result<()> {
        self.0.validate()
    }
}

impl RowSource for Im2col<'_> {
    fn rows(&self) -> usize {
        self.rows
    }
    fn cols(&self) -> usize {
        self.s.cin * self.s.k * self.s.k
    }
    /// Walks the columns as runs of consecutive `kx` (one kernel row of one channel): the run's
    /// input row is found once, and only its ends can fall into the padding, so the inner loop
    /// is a plain strided copy with no division or bounds test per element.
    fn row_segment(&self, r: usize, k0: usize, dst: &mut [f32]) {
        let s = &self.s;
        let (k, cin, w) = (s.k, s.cin, s.w);
        let (oy, ox) = (r / self.ow, r % self.ow);
        let (mut ci, rem) = (k0 / (k * k), k0 % (k * k));
        let (mut ky, mut kx) = (rem / k, rem % k);
        // Input coordinates of kernel tap (0, 0), shifted by the padding so they stay unsigned.
        let y0 = oy * s.stride;
        let x0 = ox * s.stride;
        let mut i = 0;
        while i < dst.len() {
            let run = (k - kx).min(dst.len() - i);
            let out = &mut dst[i..i + run];
            let iy = y0 + ky; // padded coordinate: the image row is iy - pad
            if iy < s.pad || iy - s.pad >= s.h {
                out.fill(0.0);
            } else {
                let row = &self.x[(iy - s.pad) * w * cin..(iy - s.pad + 1) * w * cin];
                // Taps j of the run read padded column x0 + kx + j; in-image ones are lo..hi.
                let first = x0 + kx;
                let lo = s.pad.saturating_sub(first).min(run);
                let hi = (s.pad + w).saturating_sub(first).clamp(lo, run);
                out[..lo].fill(0.0);
                out[hi..].fill(0.0);
                if hi > lo {
                    let start = (first + lo - s.pad) * cin + ci;
                    let src = row[start..].iter().step_by(cin);
                    for (d, v) in out[lo..hi].iter_mut().zip(src) {
                        *d = *v;
                    }
                }
            }
            i += run;
            kx = 0;
            ky += 1;
            if ky == k {
                ky = 0;
                ci += 1;
            }
        }
    }
    fn validate(&self) -> Result<()> {
        if self.x.len() < self.s.h * self.s.w * self.s.cin {
            return Err(Error::BadInput {
                what: "conv2d: input shorter than h*w*cin",
            });
        }
        Ok(())
    }
}

/// `out[oy, ox, co] = conv(x)`, `out` HWC with `conv.out_dim()` channels.
pub fn conv2d(
    par: &dyn Parallel,
    x: &[f32],
    s: ConvShape,
    conv: &Linear<'_>,
    out: &mut [f32],
    scratch: &mut [f32],
) -> Result<()> {
    conv2d_impl(par, x, s, conv, out, scratch, false)
}

/// [`conv2d`] of `relu(x)`, the ReLU applied while the rows are gathered (`x` is not written):
/// bit-identical to a ReLU pass followed by [`conv2d`].
pub fn conv2d_relu_in(par: &dyn Parallel, x: &[f32], s: ConvShape, conv: &Linear<'_>, out: &mut [f32], scratch: &mut [f32]) -> Result<()> {
    conv2d_impl(par, x, s, conv, out, scratch, true)
}

/// Sends `src` (ReLU'd as gathered if `relu`) to the packed driver or the f32 GEMM; `taps` is
/// the f32 GEMM's K permutation (0: none, torch's order).
#[allow(clippy::too_many_arguments)] // the convolution's operands plus its two gather choices
fn run_rows<S: RowSource>(par: &dyn Parallel, src: S, conv: &Linear<'_>, taps: usize, out: &mut [f32], scratch: &mut [f32], relu: bool) -> Result<()> {
    if relu {
        run_src(par, &Relu(src), conv, taps, out, scratch)
    } else {
        run_src(par, &src, conv, taps, out, scratch)
    }
}

fn run_src(par: &dyn Parallel, src: &dyn RowSource, conv: &Linear<'_>, taps: usize, out: &mut [f32], scratch: &mut [f32]) -> Result<()> {
    match (&conv.packed, taps) {
        // Packed weights (bf16 / int8 compute) were packed in the order `conv_taps` names.
        (Some(p), _) => p.matmul_rows(par, src, conv.b, out, conv.out_dim(), scratch),
        (None, 0) => matmul(par, src, &conv.w, conv.b, out, conv.out_dim(), scratch),
        (None, t) => matmul_tap_major(par, src, &conv.w, t, conv.b, out, conv.out_dim(), scratch),
    }
}

fn conv2d_impl(par: &dyn Parallel, x: &[f32], s: ConvShape, conv: &Linear<'_>, out: &mut [f32], scratch: &mut [f32], relu: bool) -> Result<()> {
    if x.len() < s.h * s.w * s.cin
        || s.k == 0
        || s.cin == 0
        || conv.in_dim() != s.cin * s.k * s.k
        || s.stride == 0
        || s.h + 2 * s.pad < s.k
        || s.w + 2 * s.pad < s.k
    {
        return Err(Error::BadInput {
            what: "conv2d: input does not match the convolution",
        });
    }
    let (oh, ow) = s.out_hw();
    let src = Im2col {
        x,
        s,
        ow,
        rows: oh * ow,
    };
    if gathers_tap_major(s.cin, s.k) && !conv.w.k_major {
        run_rows(par, Im2colTapMajor(src), conv, s.k * s.k, out, scratch, relu)
    } else {
        run_rows(par, src, conv, 0, out, scratch, relu)
    }
}

/// A 1×1 convolution on `pixels` HWC pixels (`conv.in_dim()` channels each): a plain product
/// of the map's rows, on the packed weights when the layer has them (bf16 / int8 compute), in
/// row blocks of `scratch`'s size, so the full-resolution maps need no larger scratch.
pub fn conv1x1(par: &dyn Parallel, x: &[f32], pixels: usize, conv: &Linear<'_>, out: &mut [f32], scratch: &mut [f32]) -> Result<()> {
    conv1x1_impl(par, x, pixels, conv, out, scratch, false)
}

/// [`conv1x1`] of `relu(x)`, the ReLU applied while the rows are read (`x` is not written).
pub fn conv1x1_relu_in(par: &dyn Parallel, x: &[f32], pixels: usize, conv: &Linear<'_>, out: &mut [f32], scratch: &mut [f32]) -> Result<()> {
    conv1x1_impl(par, x, pixels, conv, out, scratch, true)
}

fn conv1x1_impl(par: &dyn Parallel, x: &[f32], pixels: usize, conv: &Linear<'_>, out: &mut [f32], scratch: &mut [f32], relu: bool) -> Result<()> {
    if x.len() < pixels * conv.in_dim() {
        return Err(Error::BadInput { what: "conv1x1: input shorter than pixels*cin" });
    }
    let src = Dense::new(&x[..pixels * conv.in_dim()], pixels, conv.in_dim());
    run_rows(par, src, conv, 0, out, scratch, relu)
}

/// Whether [`conv2d`] gathers a `k × k` convolution over `cin` channels tap-major, `(ky, kx,
/// ci)`: then each run is a contiguous slice of the HWC map (for few channels, as the RGB patch
/// embedding, torch's `(ci, ky, kx)` order gathers longer runs).
pub const fn gathers_tap_major(cin: usize, k: usize) -> bool {
    cin >= k && k > 1
}

/// The K permutation a `k × k` convolution's weights are packed with for [`conv2d`]: its taps
/// when it gathers tap-major, else 1 (torch's order).
pub const fn conv_taps(cin: usize, k: usize) -> usize {
    if gathers_tap_major(cin, k) {
        k * k
    } else {
        1
    }
}

/// Scratch for [`conv_transpose`]: the GEMM's plus the unscattered product.
pub const fn conv_transpose_scratch_len(
    threads: usize,
    h: usize,
    w: usize,
    cout: usize,
    k: usize,
) -> usize {
    gemm_scratch_len(threads) + h * w * cout * k * k
}

/// `ConvTranspose2d` with `stride == kernel == k`, no padding: `out` is `(h*k) x (w*k) x cout`.
#[allow(clippy::too_many_arguments)] // the operation's own parameters, as torch names them
pub fn conv_transpose(
    par: &dyn Parallel,
    x: &[f32],
    h: usize,
    w: usize,
    ct: &Linear<'_>,
    k: usize,
    out: &mut [f32],
    scratch: &mut [f32],
) -> Result<()> {
    let cin = ct.in_dim();
    let n = ct.out_dim();
    if k == 0 || !n.is_multiple_of(k * k) || x.len() < h * w * cin {
        return Err(Error::BadInput {
            what: "conv_transpose: input does not match the layer",
        });
    }
    let cout = n / (k * k);
    if ct.b.is_some_and(|b| b.len() < cout) {
        return Err(Error::BadInput {
            what: "conv_transpose: bias shorter than cout",
        });
    }
    if out.len() < h * w * n {
        return Err(Error::BufferTooSmall {
            what: "conv_transpose output",
            needed: (h * w * n) as u64,
            got: out.len() as u64,
        });
    }
    if scratch.len() < h * w * n {
        return Err(Error::BufferTooSmall {
            what: "conv_transpose scratch",
            needed: (h * w * n) as u64,
            got: scratch.len() as u64,
        });
    }
    let (prod, gs) = scratch.split_at_mut(h * w * n);
    let src = Dense::new(&x[..h * w * cin], h * w, cin);
    match &ct.packed {
        Some(p) => p.matmul_rows(par, &src, None, prod, n, gs)?,
        None => matmul(par, &src, &ct.w, None, prod, n, gs)?,
    }
    // Column n of the product is (co, a, b) = weight layout [cin][cout][kh][kw]. Output row
    // (iy*k + a) is written left to right, so the stores are sequential.
    let ow = w * k;
    let kk = k * k;
    for iy in 0..h {
        for a in 0..k {
            let orow = &mut out[(iy * k + a) * ow * cout..(iy * k + a + 1) * ow * cout];
            for ix in 0..w {
                let p = &prod[(iy * w + ix) * n..(iy * w + ix + 1) * n];
                for b in 0..k {
                    let o = &mut orow[(ix * k + b) * cout..(ix * k + b + 1) * cout];
                    let taps = p[a * k + b..].iter().step_by(kk);
                    match ct.b {
                        Some(bias) => {
                            for ((o, t), bv) in o.iter_mut().zip(taps).zip(bias) {
                                *o = t + bv;
                            }
                        }
                        None => {
                            for (o, t) in o.iter_mut().zip(taps) {
                                *o = *t;
                            }
                        }
                    }
                }
            }
        }
    }
    Ok(())
}
