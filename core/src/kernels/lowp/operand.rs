//! Activation operands written straight into a low-precision GEMM's layout by what produces
//! them — a LayerNorm (a block's norm1 → qkv, norm2 → fc1) or the write-out of the GEMM before
//! (fc1's bias + GELU → fc2, bf16) — so that no f32 copy of the activations is written and read
//! back. Each operand is the same rounding of the same f32 values as the drivers' own
//! conversion of those rows, so a product on it is bit-identical to `matmul_*_then` on the f32
//! rows (`tests/lowp_operand.rs`).
//!
//! int8 has no GEMM-to-GEMM form: a row's scale needs its maximum over all of K, which the
//! write-out finishes 32 columns at a time across tasks, so no value can be quantised before
//! the whole product is done. Instead fc1's write-out records each row's maximum as it
//! finishes the segments ([`PackedGemm::matmul_operand_then_amax`]: each segment's maximum,
//! taken on the registers, into a slot of its own; the maximum of the partial maxima is the
//! row's, exactly), and fc2's operand is one
//! quantising pass over fc1's f32 rows ([`PackedGemm::pack_rows_with_max`]) instead of a pass
//! for the maximum and one for the values. (Writing fc1's output in bf16 or f16 to halve that
//! traffic is not exact: a value rounded first can quantise to its neighbour.)

use super::{
    bf16_product, bf16_scratch_len, check_len, check_out, drive, i8_operands, i8_product, i8_scratch_len, pack_segments, quantise_dense_rows, round_up,
    row_scales, PackedGemm, BF16_KB, I8_KB, MR, NR, SEGMENT,
};
use crate::error::{Error, Result};
use crate::kernels::epilogue::Epilogue;
use crate::parallel::{Parallel, SharedMut};
use core::sync::atomic::{AtomicBool, Ordering};

/// A producer of activation rows: `row(r, emit)` hands the `k` f32 values of row `r` by
/// `emit(k0, values)`, in consecutive segments from `k0 = 0`, each starting at a multiple of 64
/// values (any length; a row's values not handed are zeros). It may be called more than once
/// per row (int8 rows longer than 1024 are read twice: their maximum, then their values), and
/// from several threads for different rows.
pub type RowProducer<'a> = dyn Fn(usize, &mut dyn FnMut(usize, &[f32])) + Sync + 'a;

/// `m` rows of `k` activations converted for one kernel's layout (row-major, or the AMX tile
/// layout), padded to whole blocks of [`MR`] rows and 64 bytes of K.
#[derive(Debug, Clone, Copy)]
pub enum Operand<'s> {
    Bf16 { a: &'s [u16], m: usize, k: usize, tiled: bool },
    /// Quantised rows and their scales (`s_r = max|x_r| / 127`).
    I8 { a: &'s [i8], scales: &'s [f32], m: usize, k: usize, tiled: bool },
}

impl Operand<'_> {
    /// Rows and values per row.
    pub fn shape(&self) -> (usize, usize) {
        match *self {
            Operand::Bf16 { m, k, .. } | Operand::I8 { m, k, .. } => (m, k),
        }
    }
}

/// Whether a producer's segment `k0 .. k0 + len` keeps the contract (else `bad` is set and the
/// segment dropped: the packing places 64-byte groups from `k0`, so a misaligned one would land
/// in the wrong place).
fn aligned(k0: usize, len: usize, k: usize, bad: &AtomicBool) -> bool {
    let ok = k0.is_multiple_of(SEGMENT) && k0.checked_add(len).is_some_and(|end| end <= k);
    if !ok {
        bad.store(true, Ordering::Relaxed);
    }
    ok
}

/// Longest row [`PackedGemm::pack_operand`] quantises from one production (4 kB on the
/// stack: the model's width, 1024, the LayerNorm rows of every block).
const ROW_BUF: usize = 1024;

const OTHER_LAYOUT: &str = "lowp::operand: activations converted for another kernel's precision or layout";

/// Scratch (f32 values) of [`PackedGemm::matmul_operand_then_amax`]'s row maxima for an
/// `m × n` output: one per row and 32-column segment.
pub const fn row_max_scratch_len(m: usize, n: usize) -> usize {
    m * n.div_ceil(NR)
}

impl PackedGemm<'_> {
    /// Scratch (f32 elements) of [`Self::pack_operand`] for `m` rows.
    pub fn operand_scratch_len(&self, m: usize) -> usize {
        match self {
            PackedGemm::Bf16(w, _) => bf16_scratch_len(m, w.k),
            PackedGemm::I8(w, _) => i8_scratch_len(m, w.k),
        }
    }

    /// Converts the `m` rows of `row` (each `k` = the weights' K values) into `scratch`, as
    /// this layer's driver converts f32 rows: bf16 rounding, or int8 quantisation per row.
    pub fn pack_operand<'s>(&self, par: &dyn Parallel, m: usize, k: usize, row: &RowProducer<'_>, scratch: &'s mut [f32]) -> Result<Operand<'s>> {
        let (_, wk) = self.shape();
        if k != wk {
            return Err(Error::BadInput { what: "lowp::operand: row width differs from the weights' K" });
        }
        check_len("lowp::operand: scratch", self.operand_scratch_len(m), scratch.len())?;
        let mp = round_up(m, MR);
        let bad = AtomicBool::new(false);
        let a = match self {
            PackedGemm::Bf16(_, kernel) => {
                let kp = round_up(k, BF16_KB);
                let a: &mut [u16] = &mut bytemuck::cast_slice_mut(scratch)[..mp * kp];
                let conv = kernel.convert;
                // (With no rows there is nothing to convert, and no task to split it over.)
                if m > 0 {
                    pack_segments(par, a, mp, kp, kernel.tiled, &|r, emit| {
                        if r >= m {
                            return;
                        }
                        let mut out = [0u16; SEGMENT];
                        row(r, &mut |k0, vals| {
                            if aligned(k0, vals.len(), k, &bad) {
                                for (j, part) in vals.chunks(SEGMENT).enumerate() {
                                    conv.bf16_segment(part, &mut out);
                                    emit(k0 + j * SEGMENT, &out[..part.len()]);
                                }
                            }
                        });
                    });
                }
                Operand::Bf16 { a: &*a, m, k, tiled: kernel.tiled }
            }
            PackedGemm::I8(_, kernel) => {
                let (a, sa) = i8_operands(scratch, m, k);
                let conv = kernel.convert;
                if m > 0 {
                    let scales = SharedMut::new(&mut *sa);
                    pack_segments(par, a, mp, round_up(k, I8_KB), kernel.tiled, &|r, emit| {
                        if r >= m {
                            return;
                        }
                        // The maximum of the partial maxima (NaN-free) is the row's, exactly.
                        let mut amax = 0f32;
                        let mut out = [0i8; SEGMENT];
                        if k <= ROW_BUF {
                            // A row this short is produced once, into L1 (a LayerNorm's
                            // moments and values are not computed twice), and read back.
                            let mut buf = [0f32; ROW_BUF];
                            row(r, &mut |k0, vals| {
                                if aligned(k0, vals.len(), k, &bad) {
                                    amax = amax.max(conv.amax(vals));
                                    buf[k0..k0 + vals.len()].copy_from_slice(vals);
                                }
                            });
                            let inv = row_scales(amax).1;
                            for (j, part) in buf[..k].chunks(SEGMENT).enumerate() {
                                conv.quantise_segment(part, inv, &mut out);
                                emit(j * SEGMENT, &out[..part.len()]);
                            }
                        } else {
                            row(r, &mut |k0, vals| {
                                if aligned(k0, vals.len(), k, &bad) {
                                    amax = amax.max(conv.amax(vals));
                                }
                            });
                            let inv = row_scales(amax).1;
                            row(r, &mut |k0, vals| {
                                if aligned(k0, vals.len(), k, &bad) {
                                    for (j, part) in vals.chunks(SEGMENT).enumerate() {
                                        conv.quantise_segment(part, inv, &mut out);
                                        emit(k0 + j * SEGMENT, &out[..part.len()]);
                                    }
                                }
                            });
                        }
                        let s = row_scales(amax).0;
                        // SAFETY: `pack_segments` hands each row `r` to exactly one call.
                        unsafe { scales.slice(r..r + 1)[0] = s };
                    });
                }
                Operand::I8 { a: &*a, scales: &*sa, m, k, tiled: kernel.tiled }
            }
        };
        if bad.load(Ordering::Relaxed) {
            return Err(Error::BadInput { what: "lowp::operand: a row producer's segments must start at multiples of 64 values, within K" });
        }
        Ok(a)
    }

    /// `y = a · Wᵀ + b`, then `ep` on each finished row segment: [`Self::matmul_then`] with the
    /// activations already converted (by [`Self::pack_operand`] or
    /// [`Self::matmul_operand_into`]), for this layer's kernel.
    #[allow(clippy::too_many_arguments)]
    pub fn matmul_operand_then(&self, par: &dyn Parallel, a: &Operand<'_>, bias: Option<&[f32]>, ep: &Epilogue<'_>, y: &mut [f32], ldy: usize) -> Result<()> {
        let (m, n) = (a.shape().0, self.shape().0);
        self.check_operand(a)?;
        check_out(m, n, bias, y, ldy)?;
        ep.validate(m, n)?;
        if m == 0 || n == 0 {
            return Ok(());
        }
        match (self, a) {
            (PackedGemm::Bf16(w, kernel), Operand::Bf16 { a, .. }) => bf16_product(par, kernel, a, m, w, bias, ep, y, ldy),
            (PackedGemm::I8(w, kernel), Operand::I8 { a, scales, .. }) => i8_product(par, kernel, a, scales, m, w, bias, ep, y, ldy),
            _ => return Err(Error::BadInput { what: OTHER_LAYOUT }),
        }
        Ok(())
    }

    /// `bf16(ep(a · Wᵀ + b))` written as `next`'s operand into `dst` (at least
    /// `next.operand_scratch_len(m)`): each finished 32-column row segment is rounded to bf16
    /// into its 64 bytes of `next`'s layout, and the f32 output never exists as a matrix.
    /// `line` (at least this layer's N values) holds the segments between the epilogue and the
    /// rounding. bf16 only (see the module docs); the same values as [`Self::matmul_then`]
    /// into f32 rows that `next`'s driver then converts.
    #[allow(clippy::too_many_arguments)]
    pub fn matmul_operand_into<'d>(
        &self,
        par: &dyn Parallel,
        op: &Operand<'_>,
        bias: Option<&[f32]>,
        ep: &Epilogue<'_>,
        next: &PackedGemm<'_>,
        dst: &'d mut [f32],
        line: &mut [f32],
    ) -> Result<Operand<'d>> {
        let (PackedGemm::Bf16(w, kernel), PackedGemm::Bf16(w2, kernel2), Operand::Bf16 { a, .. }) = (self, next, op) else {
            return Err(Error::BadInput { what: "lowp::operand: a GEMM writes the next one's operand in bf16 only" });
        };
        self.check_operand(op)?;
        let (m, n) = (op.shape().0, w.n);
        if w2.k != n {
            return Err(Error::BadInput { what: "lowp::operand: the next layer's K differs from this layer's N" });
        }
        if let Some(b) = bias {
            check_len("lowp: bias", n, b.len())?;
        }
        check_len("lowp::operand: line", n, line.len())?;
        check_len("lowp::operand: next operand", next.operand_scratch_len(m), dst.len())?;
        ep.validate(m, n)?;
        let (kp2, mp, tiled) = (round_up(n, BF16_KB), round_up(m, MR), kernel2.tiled);
        let out: &mut [u16] = &mut bytemuck::cast_slice_mut(dst)[..mp * kp2];
        // Where row `r`'s 64 bytes (32 values) from K index `kk` (a multiple of 32) start.
        let at = move |r: usize, kk: usize| if tiled { (r / MR) * MR * kp2 + kk * MR + (r % MR) * BF16_KB } else { r * kp2 + kk };
        // The padding rows, which the write-out never reaches.
        for r in m..mp {
            for kk in (0..kp2).step_by(BF16_KB) {
                out[at(r, kk)..][..BF16_KB].fill(0);
            }
        }
        if m > 0 && n > 0 {
            let (conv, wo) = (kernel2.convert, kernel.writeout);
            let shared = SharedMut::new(&mut *out);
            // `line` with row stride 0: a segment's f32 values land in `line[c0 .. c0 + 32]`,
            // which only the task owning column block c0 / 32 touches (`drive` splits columns),
            // and stay in L1 until rounded.
            let epilogue = |r: usize, c0: usize, acc: &[f32], seg: &mut [f32]| {
                // SAFETY: `ep` validated above; `drive` hands each row segment to one task only.
                unsafe { wo.bf16(bias, ep, r, c0, acc, seg) };
                let mut q = [0u16; NR];
                conv.bf16_segment(seg, &mut q);
                // SAFETY: the 32 values at `at(r, c0)` lie within row block r / MR (c0 < kp2,
                // both multiples of 32) and belong to this segment only.
                unsafe { shared.slice(at(r, c0)..at(r, c0) + BF16_KB) }.copy_from_slice(&q);
            };
            drive(par, kernel, a, m, round_up(w.k, BF16_KB), w.data, &[], n, ep, epilogue, line, 0);
        }
        Ok(Operand::Bf16 { a: &*out, m, k: n, tiled })
    }

    /// [`Self::matmul_operand_then`] (int8 layers only) that also leaves in `amax[r]` the
    /// largest `|y[r][j]|` of each of the `m` output rows after `ep` (NaNs skipped, as the
    /// quantiser takes it): what [`Self::pack_rows_with_max`] needs to quantise `y` for the
    /// next int8 layer without a pass for the maxima. `amax` holds at least
    /// [`row_max_scratch_len`] values: first one maximum per finished segment (each written by
    /// the one task finishing it: no atomics), then reduced per row into `amax[..m]`.
    #[allow(clippy::too_many_arguments)]
    pub fn matmul_operand_then_amax(
        &self,
        par: &dyn Parallel,
        a: &Operand<'_>,
        bias: Option<&[f32]>,
        ep: &Epilogue<'_>,
        y: &mut [f32],
        ldy: usize,
        amax: &mut [f32],
    ) -> Result<()> {
        let (PackedGemm::I8(w, kernel), Operand::I8 { a: qa, scales, .. }) = (self, a) else {
            return Err(Error::BadInput { what: "lowp::operand: row maxima are recorded for int8 layers only" });
        };
        let (m, n) = (a.shape().0, w.n);
        self.check_operand(a)?;
        check_out(m, n, bias, y, ldy)?;
        check_len("lowp::operand: row maxima", row_max_scratch_len(m, n), amax.len())?;
        ep.validate(m, n)?;
        let blocks = n.div_ceil(NR);
        if m == 0 || n == 0 {
            amax[..m].fill(0.0);
            return Ok(());
        }
        {
            let slots = SharedMut::new(&mut amax[..m * blocks]);
            let (sw, wo) = (w.scale, kernel.writeout);
            let epilogue = |r: usize, c0: usize, acc: &[i32], dst: &mut [f32]| {
                // SAFETY: `ep` validated above; `drive` hands each row segment (`c0` a multiple of
                // NR, at most NR wide) to one task only, so its slot too.
                unsafe {
                    let mx = wo.i8_max(bias, sw, scales[r], ep, r, c0, acc, dst);
                    slots.slice(r * blocks + c0 / NR..r * blocks + c0 / NR + 1)[0] = mx;
                }
            };
            drive(par, kernel, qa, m, round_up(w.k, I8_KB), w.q, w.sums, n, ep, epilogue, y, ldy);
        }
        // In place, rows in order: row r's slots start at r · blocks >= r, past every maximum
        // written so far.
        for r in 0..m {
            amax[r] = amax[r * blocks..(r + 1) * blocks].iter().fold(0f32, |a, v| a.max(*v));
        }
        Ok(())
    }

    /// The int8 operand of the `m` dense f32 rows of `x` (each the weights' K values), whose
    /// largest magnitudes `amax` are already known (from [`Self::matmul_operand_then_amax`]):
    /// one quantising pass, the same values and scales as [`Self::pack_operand`] and the
    /// driver's own conversion give when `amax` is each row's true maximum.
    pub fn pack_rows_with_max<'s>(&self, par: &dyn Parallel, x: &[f32], m: usize, amax: &[f32], scratch: &'s mut [f32]) -> Result<Operand<'s>> {
        let PackedGemm::I8(w, kernel) = self else {
            return Err(Error::BadInput { what: "lowp::operand: rows with known maxima are quantised for int8 layers only" });
        };
        let k = w.k;
        check_len("lowp: input rows", m * k, x.len())?;
        check_len("lowp::operand: row maxima", m, amax.len())?;
        check_len("lowp::operand: scratch", self.operand_scratch_len(m), scratch.len())?;
        let (a, sa) = i8_operands(scratch, m, k);
        if m > 0 {
            quantise_dense_rows(par, kernel, x, m, k, a, sa, &|r, _| amax[r]);
        }
        Ok(Operand::I8 { a: &*a, scales: &*sa, m, k, tiled: kernel.tiled })
    }

    /// Refuses an operand of another precision, layout or width, or too short for its rows.
    fn check_operand(&self, a: &Operand<'_>) -> Result<()> {
        let (m, k) = a.shape();
        let ok = match (self, a) {
            (PackedGemm::Bf16(w, kernel), Operand::Bf16 { a, tiled, .. }) => {
                *tiled == kernel.tiled && k == w.k && a.len() >= round_up(m, MR) * round_up(k, BF16_KB)
            }
            (PackedGemm::I8(w, kernel), Operand::I8 { a, scales, tiled, .. }) => {
                *tiled == kernel.tiled && k == w.k && a.len() >= round_up(m, MR) * round_up(k, I8_KB) && scales.len() >= m
            }
            _ => false,
        };
        if ok {
            Ok(())
        } else {
            Err(Error::BadInput { what: OTHER_LAYOUT })
        }
    }
}
