//! Convolutions on HWC feature maps, all lowered onto [`gemm::matmul`](super::gemm::matmul):
//! a `k x k` convolution reads its input through an im2col [`RowSource`] (gathered while the
//! GEMM packs, never materialised); a stride-`k` transposed convolution is one GEMM followed by
//! a scatter of each input pixel's `k x k` output patch.

use super::gemm::{gemm_scratch_len, matmul, RowSource};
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

/// The im2col view: row = output pixel, column = `(ci, ky, kx)` as torch lays out the weights.
struct Im2col<'a> {
    x: &'a [f32],
    s: ConvShape,
    ow: usize,
    rows: usize,
}

impl RowSource for Im2col<'_> {
    fn rows(&self) -> usize {
        self.rows
    }
    fn cols(&self) -> usize {
        self.s.cin * self.s.k * self.s.k
    }
    fn row_segment(&self, r: usize, k0: usize, dst: &mut [f32]) {
        let s = &self.s;
        let (oy, ox) = (r / self.ow, r % self.ow);
        let kk = s.k * s.k;
        for (i, d) in dst.iter_mut().enumerate() {
            let col = k0 + i;
            let (ci, rem) = (col / kk, col % kk);
            let (ky, kx) = (rem / s.k, rem % s.k);
            let iy = (oy * s.stride + ky) as isize - s.pad as isize;
            let ix = (ox * s.stride + kx) as isize - s.pad as isize;
            *d = if iy < 0 || ix < 0 || iy >= s.h as isize || ix >= s.w as isize {
                0.0
            } else {
                self.x[(iy as usize * s.w + ix as usize) * s.cin + ci]
            };
        }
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
    if x.len() < s.h * s.w * s.cin || conv.in_dim() != s.cin * s.k * s.k || s.stride == 0 || s.h + 2 * s.pad < s.k || s.w + 2 * s.pad < s.k {
        return Err(Error::BadInput { what: "conv2d: input does not match the convolution" });
    }
    let (oh, ow) = s.out_hw();
    let src = Im2col { x, s, ow, rows: oh * ow };
    matmul(par, &src, &conv.w, conv.b, out, conv.out_dim(), scratch)
}

/// Scratch for [`conv_transpose`]: the GEMM's plus the unscattered product.
pub const fn conv_transpose_scratch_len(threads: usize, h: usize, w: usize, cout: usize, k: usize) -> usize {
    gemm_scratch_len(threads) + h * w * cout * k * k
}

/// `ConvTranspose2d` with `stride == kernel == k`, no padding: `out` is `(h*k) x (w*k) x cout`.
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
    if k == 0 || n % (k * k) != 0 || x.len() < h * w * cin {
        return Err(Error::BadInput { what: "conv_transpose: input does not match the layer" });
    }
    let cout = n / (k * k);
    if out.len() < h * w * n {
        return Err(Error::BufferTooSmall { what: "conv_transpose output", needed: (h * w * n) as u64, got: out.len() as u64 });
    }
    if scratch.len() < h * w * n {
        return Err(Error::BufferTooSmall { what: "conv_transpose scratch", needed: (h * w * n) as u64, got: scratch.len() as u64 });
    }
    let (prod, gs) = scratch.split_at_mut(h * w * n);
    let src = super::gemm::Dense::new(&x[..h * w * cin], h * w, cin);
    matmul(par, &src, &ct.w, None, prod, n, gs)?;
    // Column n of the product is (co, a, b) = weight layout [cin][cout][kh][kw].
    let ow = w * k;
    for iy in 0..h {
        for ix in 0..w {
            let p = &prod[(iy * w + ix) * n..(iy * w + ix + 1) * n];
            for co in 0..cout {
                let bias = ct.b.map_or(0.0, |b| b[co]);
                for a in 0..k {
                    for b in 0..k {
                        let oy = iy * k + a;
                        let ox = ix * k + b;
                        out[(oy * ow + ox) * cout + co] = p[co * k * k + a * k + b] + bias;
                    }
                }
            }
        }
    }
    Ok(())
}
