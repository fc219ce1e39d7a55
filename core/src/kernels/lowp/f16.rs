//! The f16 precision: `y = f16(x) · W_f16ᵀ + b` with each product of two f16 values (exact in
//! f32) added to an f32 sum, one rounding per addition, in K order — the definition of
//! aarch64's `fmlal` / `fmlal2` (FEAT_FHM), which the [`F16Isa::NeonFhm`] kernel uses, so f16
//! model files compute on their own weights, not rounded again to bf16. Nothing accumulates in
//! f16 (`vfmaq_f16`'s f16 sums would lose 13 bits to f32's 24: a relative error growing like
//! `K · 2⁻¹¹`, 0.5 at K = 1024 in the worst case, against `K · 2⁻²⁴` here).
//!
//! The activations are rounded to f16 (nearest even): unlike bf16, f16 overflows above 65504
//! and loses values below 6e-8, so this precision suits activations known to stay in range.
//! The packed weights keep one K value per output together (`[k][16]`: one 16-byte vector =
//! 8 outputs at one K), the driver and the blocking are the bf16 ones (`super::drive`).

use super::{check_io, check_len, drive, no_setup, pack_rows, round_up, MicroKernel, Tile, NR, PANEL};
use crate::error::{Error, Result};
use crate::kernels::cpu::Cpu;
use crate::kernels::epilogue::Epilogue;
use crate::parallel::Parallel;
use crate::weights::{Matrix, WeightData};
use half::f16;

/// K granularity of the f16 layout: 32 values = 64 bytes, as bf16.
pub const F16_KB: usize = 32;

/// f16 × f16 → f32 micro-kernel.
pub type F16Kernel = MicroKernel<f16, f32>;

/// The f16 micro-kernels, fastest last.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum F16Isa {
    /// Plain Rust, the reference.
    Scalar,
    /// aarch64 FEAT_FHM `fmlal` / `fmlal2` (by element).
    NeonFhm,
}

impl F16Isa {
    pub const ALL: [F16Isa; 2] = [F16Isa::Scalar, F16Isa::NeonFhm];

    pub fn name(self) -> &'static str {
        match self {
            F16Isa::Scalar => "scalar",
            F16Isa::NeonFhm => "neon-fhm",
        }
    }

    /// The kernel, if `cpu` can run it.
    pub fn kernel(self, cpu: &Cpu) -> Option<F16Kernel> {
        match self {
            F16Isa::Scalar => Some(SCALAR),
            #[cfg(target_arch = "aarch64")]
            F16Isa::NeonFhm if cpu.fhm => Some(super::neon_fhm::KERNEL),
            _ => {
                let _ = cpu;
                None
            }
        }
    }

    /// The fastest kernel `cpu` runs.
    pub fn best(cpu: &Cpu) -> F16Kernel {
        F16Isa::ALL.iter().rev().find_map(|isa| isa.kernel(cpu)).unwrap_or(SCALAR)
    }
}

/// Weights as f16 in the `[k][16]` layout.
#[derive(Debug, Clone, Copy)]
pub struct PackedF16<'a> {
    pub n: usize,
    pub k: usize,
    data: &'a [f16],
}

/// Elements of the packed f16 weights of an `n × k` matrix.
pub const fn packed_f16_len(n: usize, k: usize) -> usize {
    round_up(n, NR) * round_up(k, F16_KB)
}

/// Packs `w` (f16, exactly; or f32, rounded to nearest even) into `dst` ([`packed_f16_len`]).
pub fn pack_f16<'a>(w: &Matrix<'_>, dst: &'a mut [f16]) -> Result<PackedF16<'a>> {
    if matches!(w.data, WeightData::I8 { .. }) {
        return Err(Error::BadInput { what: "lowp::pack_f16: int8 weights run on the int8 path" });
    }
    let (n, k) = (w.rows, w.cols);
    let len = packed_f16_len(n, k);
    check_len("lowp::pack_f16: destination", len, dst.len())?;
    let kp = round_up(k, F16_KB);
    let dst = &mut dst[..len];
    for (p, panel) in dst.chunks_exact_mut((kp * PANEL).max(1)).enumerate() {
        for (j, v) in panel.iter_mut().enumerate() {
            let (col, kk) = (p * PANEL + j % PANEL, j / PANEL);
            *v = if col < n && kk < k { f16::from_f32(w.at(col, kk)) } else { f16::ZERO };
        }
    }
    Ok(PackedF16 { n, k, data: dst })
}

/// Scratch (f32 elements) for [`matmul_f16`]: the `m` rows converted to f16.
pub const fn f16_scratch_len(m: usize, k: usize) -> usize {
    (round_up(m, super::MR) * round_up(k, F16_KB)).div_ceil(2)
}

/// `y = f16(x) · Wᵀ + b` on `kernel` (see the module docs): `x` is `m` dense f32 rows of
/// `w.k`, `y` rows at stride `ldy`.
#[allow(clippy::too_many_arguments)]
pub fn matmul_f16(
    par: &dyn Parallel,
    kernel: &F16Kernel,
    x: &[f32],
    m: usize,
    w: &PackedF16<'_>,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    let (n, k) = (w.n, w.k);
    check_len("lowp: input rows", m * k, x.len())?;
    check_io(&crate::kernels::gemm::Dense::new(x, m, k), k, n, bias, y, ldy)?;
    check_len("lowp::matmul_f16: scratch", f16_scratch_len(m, k), scratch.len())?;
    if m == 0 || n == 0 {
        return Ok(());
    }
    let kp = round_up(k, F16_KB);
    let mp = round_up(m, super::MR);
    let a: &mut [f16] = &mut bytemuck::cast_slice_mut(scratch)[..mp * kp];
    pack_rows(par, a, mp, kp, &|r, dst| {
        let src = if r < m { &x[r * k..(r + 1) * k] } else { &[] };
        for (d, s) in dst.iter_mut().zip(src) {
            *d = f16::from_f32(*s);
        }
        dst[src.len()..].fill(f16::ZERO);
    });
    let epilogue = |_r: usize, c0: usize, acc: &[f32], dst: &mut [f32]| match bias {
        Some(b) => dst.iter_mut().zip(acc).zip(&b[c0..]).for_each(|((d, a), b)| *d = a + b),
        None => dst.iter_mut().zip(acc).for_each(|(d, a)| *d = a + 0.0),
    };
    drive(par, kernel, a, m, kp, w.data, &[], n, &Epilogue::None, epilogue, y, ldy);
    Ok(())
}

/// Rows per scalar call.
const SCALAR_MR: usize = 8;

const SCALAR: F16Kernel =
    F16Kernel { name: "scalar", mr: SCALAR_MR, kgroup: 1, tile: scalar_tile, begin: no_setup, end: no_setup, tiled: false, prefetches_out: false, kc_bytes: super::KC_BYTES, group_bytes: super::B_GROUP_BYTES, convert: super::convert::RowConverter::scalar(), writeout: super::writeout::WriteOut::scalar() };

/// # Safety
/// The [`Tile`] contract for `SCALAR_MR` rows.
unsafe fn scalar_tile(t: &Tile<f16, f32>) {
    // SAFETY: the Tile contract: `mr` rows of `kc`, two panel chunks of `kc × PANEL` at
    // `wpanel` apart, `mr × NR` out.
    let (a, w, c) = unsafe {
        (
            core::slice::from_raw_parts(t.a, (SCALAR_MR - 1) * t.lda + t.kc),
            core::slice::from_raw_parts(t.w, t.wpanel + t.kc * PANEL),
            core::slice::from_raw_parts_mut(t.c, SCALAR_MR * NR),
        )
    };
    for r in 0..SCALAR_MR {
        let row = &a[r * t.lda..r * t.lda + t.kc];
        for j in 0..NR {
            let panel = &w[(j / PANEL) * t.wpanel..][..t.kc * PANEL];
            let mut acc = if t.accumulate { c[r * NR + j] } else { 0.0 };
            for (kk, av) in row.iter().enumerate() {
                // The product of two f16 values is exact in f32: one rounding, in the addition.
                acc += av.to_f32() * panel[kk * PANEL + j % PANEL].to_f32();
            }
            c[r * NR + j] = acc;
        }
    }
}
