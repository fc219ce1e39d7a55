//! The low-precision drivers' write-out of one finished row segment of at most [`super::NR`]
//! outputs: bf16 `dst = acc + b`, int8 `dst = acc · (s_r · s_w) + b`, then the [`Epilogue`].
//! A [`WriteOut`] is picked once per CPU and carried by the micro-kernel (as its converter
//! is): the core is built for baseline x86-64, where these loops compiled to SSE. Every
//! variant does the same operations in the same order per element (no fused multiply-add), so
//! all are bit-identical to the scalar one here.

use crate::kernels::cpu::Cpu;
use crate::kernels::epilogue::Epilogue;

#[cfg(target_arch = "x86_64")]
mod avx512;

/// `(bias, ep, row, col0, acc, dst)`: see [`WriteOut::bf16`].
pub(crate) type Bf16Finish = unsafe fn(Option<&[f32]>, &Epilogue<'_>, usize, usize, &[f32], &mut [f32]);
/// `(bias, s_w, s_r, ep, row, col0, acc, dst)`: see [`WriteOut::i8`].
pub(crate) type I8Finish = unsafe fn(Option<&[f32]>, &[f32], f32, &Epilogue<'_>, usize, usize, &[i32], &mut [f32]);

/// [`I8Finish`] that also returns the segment's largest `|dst|` (NaNs skipped): see
/// [`WriteOut::i8_max`].
pub(crate) type I8FinishMax = unsafe fn(Option<&[f32]>, &[f32], f32, &Epilogue<'_>, usize, usize, &[i32], &mut [f32]) -> f32;

/// The write-out functions for one CPU.
#[derive(Clone, Copy)]
pub struct WriteOut {
    name: &'static str,
    bf16: Bf16Finish,
    i8: I8Finish,
    i8_max: I8FinishMax,
}

impl core::fmt::Debug for WriteOut {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name)
    }
}

impl WriteOut {
    /// The widest write-out `cpu` runs.
    pub fn new(cpu: &Cpu) -> WriteOut {
        // The AVX-512 write-out runs `act`'s AVX-512 GELU itself: only where `act::gelu` would
        // (its test also wants AVX2, FMA and F16C), so both write-outs stay bit-identical.
        #[cfg(target_arch = "x86_64")]
        if cpu.avx512f && crate::kernels::attention::Isa::Avx512.is_available() {
            return avx512::WRITEOUT;
        }
        let _ = cpu;
        WriteOut::scalar()
    }

    /// Plain Rust, any target: the definition the others are tested against.
    pub const fn scalar() -> WriteOut {
        WriteOut { name: "scalar", bf16: bf16_scalar, i8: i8_scalar, i8_max: i8_max_scalar }
    }

    /// `"avx512f"` or `"scalar"`.
    pub fn name(&self) -> &'static str {
        self.name
    }

    /// Finishes the bf16 products `acc` of row `row`, columns `col0 ..`, into `dst`:
    /// `dst = acc + b[col0..]` (`+ 0.0` without a bias), then `ep` on `dst`.
    ///
    /// # Safety
    /// `acc.len() >= dst.len()`, `bias` (if any) holds `col0 + dst.len()` values, and as for
    /// [`Epilogue::apply_segment`]: `ep` validated for a shape containing the segment, no other
    /// thread finishing an overlapping one.
    #[inline(always)]
    pub(crate) unsafe fn bf16(&self, bias: Option<&[f32]>, ep: &Epilogue<'_>, row: usize, col0: usize, acc: &[f32], dst: &mut [f32]) {
        // SAFETY: the caller's contract; `new` checked the CPU.
        unsafe { (self.bf16)(bias, ep, row, col0, acc, dst) }
    }

    /// Finishes the int8 sums `acc` of row `row` (scale `s_r`), columns `col0 ..`, into
    /// `dst`: `dst = acc · (s_r · s_w[col0..]) + b[col0..]` (`+ 0.0` without a bias), then `ep`.
    ///
    /// # Safety
    /// As for [`Self::bf16`], and `s_w` holds `col0 + dst.len()` values.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    pub(crate) unsafe fn i8(&self, bias: Option<&[f32]>, s_w: &[f32], s_r: f32, ep: &Epilogue<'_>, row: usize, col0: usize, acc: &[i32], dst: &mut [f32]) {
        // SAFETY: the caller's contract; `new` checked the CPU.
        unsafe { (self.i8)(bias, s_w, s_r, ep, row, col0, acc, dst) }
    }

    /// [`Self::i8`], returning the largest `|dst[j]|` it wrote (NaNs skipped, as the int8
    /// quantiser's maximum: the next layer's row scale, gathered while the values are in
    /// registers).
    ///
    /// # Safety
    /// As for [`Self::i8`].
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    pub(crate) unsafe fn i8_max(&self, bias: Option<&[f32]>, s_w: &[f32], s_r: f32, ep: &Epilogue<'_>, row: usize, col0: usize, acc: &[i32], dst: &mut [f32]) -> f32 {
        // SAFETY: the caller's contract; `new` checked the CPU.
        unsafe { (self.i8_max)(bias, s_w, s_r, ep, row, col0, acc, dst) }
    }
}

/// [`WriteOut::i8`] in plain Rust, returning the segment's maximum magnitude.
#[allow(clippy::too_many_arguments)]
unsafe fn i8_max_scalar(bias: Option<&[f32]>, sw: &[f32], s: f32, ep: &Epilogue<'_>, r: usize, c0: usize, acc: &[i32], dst: &mut [f32]) -> f32 {
    // SAFETY: the caller's contract.
    unsafe { i8_scalar(bias, sw, s, ep, r, c0, acc, dst) };
    dst.iter().fold(0f32, |m, v| m.max(v.abs()))
}

/// [`WriteOut::bf16`] in plain Rust.
unsafe fn bf16_scalar(bias: Option<&[f32]>, ep: &Epilogue<'_>, r: usize, c0: usize, acc: &[f32], dst: &mut [f32]) {
    match bias {
        Some(b) => dst.iter_mut().zip(acc).zip(&b[c0..]).for_each(|((d, a), b)| *d = a + b),
        None => dst.iter_mut().zip(acc).for_each(|(d, a)| *d = a + 0.0),
    }
    // SAFETY: the caller's contract.
    unsafe { ep.apply_segment(r, c0, dst) };
}

/// [`WriteOut::i8`] in plain Rust.
#[allow(clippy::too_many_arguments)]
unsafe fn i8_scalar(bias: Option<&[f32]>, sw: &[f32], s: f32, ep: &Epilogue<'_>, r: usize, c0: usize, acc: &[i32], dst: &mut [f32]) {
    let sw = &sw[c0..];
    match bias {
        Some(b) => dst.iter_mut().zip(acc).zip(sw.iter().zip(&b[c0..])).for_each(|((d, a), (w, b))| *d = *a as f32 * (s * w) + b),
        None => dst.iter_mut().zip(acc).zip(sw).for_each(|((d, a), w)| *d = *a as f32 * (s * w) + 0.0),
    }
    // SAFETY: the caller's contract.
    unsafe { ep.apply_segment(r, c0, dst) };
}
