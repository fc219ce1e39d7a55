//! Experimental int8 x int8 -> i32 GEMM on AVX-512 VNNI (`vpdpbusd`), not used by the model.
//!
//! Activations are quantised per row on the fly (symmetric, `s_r = max|x_r| / 127`); weights
//! must be the int8 [`WeightData::I8`] kind (per-output-row scales). `vpdpbusd` multiplies
//! unsigned by signed bytes, so activations are stored offset by 128 and the offset is taken
//! back out with each output's weight sum:
//! `y[r][n] = s_r · sw[n] · (Σ_k (q_a + 128)·q_w − 128·Σ_k q_w) + b[n]`.
//! Each instruction does 64 multiply-adds (16 outputs x 4 inputs), 4x an f32 FMA.

use super::OutPtr;
use crate::error::{Error, Result};
use crate::parallel::{split_range, Parallel, SharedMut};
use crate::weights::{Matrix, WeightData};
use core::arch::x86_64::*;

const MR: usize = 12;
const NR: usize = 32;
/// Bytes of a task's packed weight block (kept in L2 across all rows).
const WBLOCK: usize = 512 * 1024;

const fn kpad(k: usize) -> usize {
    k.div_ceil(4) * 4
}

const fn wblock_bytes(k: usize) -> usize {
    let min = NR * kpad(k);
    if min > WBLOCK {
        min
    } else {
        WBLOCK
    }
}

/// Outputs per packed weight block.
const fn block_outputs(k: usize) -> usize {
    let panel = NR * if k == 0 { 4 } else { kpad(k) };
    wblock_bytes(k) / panel * NR
}

/// Bytes of one task's scratch: weight block, weight sums (i32) and combined scales, aligned.
const fn task_bytes(k: usize) -> usize {
    wblock_bytes(k) + 8 * block_outputs(k) + 128
}

/// Scratch (f32 elements) for [`matmul_i8_vnni`]: the quantised activations (`m` rows of `k`
/// bytes, padded to 4), their scales, and one weight block per task.
pub const fn vnni_scratch_len(m: usize, k: usize, threads: usize) -> usize {
    (m * kpad(k) + 4 * m + 64 + threads * task_bytes(k)).div_ceil(4)
}

/// True when this CPU can run [`matmul_i8_vnni`].
pub fn vnni_available() -> bool {
    super::x86::has_vnni()
}

/// `y = quant(a) · Wᵀ + b` with int8 arithmetic (see the module docs); `a` dense f32 rows.
#[allow(clippy::too_many_arguments)]
pub fn matmul_i8_vnni(
    par: &dyn Parallel,
    a: &[f32],
    m: usize,
    k: usize,
    w: &Matrix<'_>,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    if !vnni_available() {
        return Err(Error::Config {
            what: "matmul_i8_vnni: CPU lacks AVX-512 VNNI",
        });
    }
    let (q, sw) = match w.data {
        WeightData::I8 { q, scale } if !w.k_major => (q, scale),
        _ => {
            return Err(Error::BadInput {
                what: "matmul_i8_vnni: weights must be row-major int8",
            })
        }
    };
    let n = w.rows;
    if w.cols != k
        || a.len() < m * k
        || q.len() < n * k
        || sw.len() < n
        || bias.is_some_and(|b| b.len() < n)
    {
        return Err(Error::BadInput {
            what: "matmul_i8_vnni: operand shapes differ",
        });
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    if ldy < n || y.len() < (m - 1) * ldy + n {
        return Err(Error::BufferTooSmall {
            what: "matmul_i8_vnni output",
            needed: ((m - 1) * ldy + n) as u64,
            got: y.len() as u64,
        });
    }
    let tasks = par.threads().clamp(1, n.div_ceil(NR));
    let need = vnni_scratch_len(m, k, tasks);
    if scratch.len() < need || k == 0 {
        return Err(Error::BufferTooSmall {
            what: "matmul_i8_vnni scratch",
            needed: need as u64,
            got: scratch.len() as u64,
        });
    }
    let kp = kpad(k);
    let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut scratch[..need]);
    let (aq, rest) = bytes.split_at_mut(m * kp);
    let (sa, rest) = rest.split_at_mut(4 * m + 64);
    let skip = sa.as_ptr().align_offset(4);
    let sa: &mut [f32] = bytemuck::cast_slice_mut(&mut sa[skip..skip + 4 * m]);

    // Phase 1: quantise the rows (split over the tasks).
    {
        let aq = SharedMut::new(aq);
        let sa = SharedMut::new(sa);
        par.run(tasks, &|t| {
            let rows = split_range(m, tasks, t);
            // SAFETY: task t alone owns rows `rows` of both buffers.
            let (aq, sa) = unsafe {
                (
                    aq.slice(rows.start * kp..rows.end * kp),
                    sa.slice(rows.clone()),
                )
            };
            for (i, r) in rows.enumerate() {
                // SAFETY: VNNI (hence AVX-512F) checked above.
                sa[i] =
                    unsafe { quantise_row(&a[r * k..(r + 1) * k], &mut aq[i * kp..(i + 1) * kp]) };
            }
        });
    }

    // Phase 2: each task computes a range of output columns.
    let aq: &[u8] = aq;
    let sa: &[f32] = sa;
    let out = OutPtr(y.as_mut_ptr());
    let per = task_bytes(k);
    let shared = SharedMut::new(&mut rest[..tasks * per]);
    par.run(tasks, &|t| {
        let cols = super::chunk(n, NR, tasks, t);
        // SAFETY: task t alone uses its `per` bytes of scratch.
        let s = unsafe { shared.slice(t * per..(t + 1) * per) };
        if !cols.is_empty() {
            // SAFETY: VNNI checked; the tile (all rows, `cols`) is this task's alone and was
            // bounds-checked above.
            unsafe { task(aq, sa, m, k, q, sw, bias, out, ldy, cols, s) };
        }
    });
    Ok(())
}

/// Quantises one row to `q + 128` bytes (padding with the zero point 128); returns its scale.
///
/// # Safety
/// AVX-512F available; `dst.len() == kpad(src.len())`.
#[target_feature(enable = "avx512f")]
unsafe fn quantise_row(src: &[f32], dst: &mut [u8]) -> f32 {
    let amax = src.iter().fold(0.0f32, |m, x| m.max(x.abs()));
    let (scale, inv) = if amax > 0.0 {
        (amax / 127.0, 127.0 / amax)
    } else {
        (0.0, 0.0)
    };
    let inv_v = _mm512_set1_ps(inv);
    let mut chunks = src.chunks_exact(16);
    let mut o = 0;
    for c in &mut chunks {
        // SAFETY: c has 16 floats, dst has room for them (o + 16 <= src.len()).
        unsafe {
            let x = _mm512_mul_ps(_mm512_loadu_ps(c.as_ptr()), inv_v);
            // Round to nearest even; |x| <= 127 by construction, +128 fits a byte.
            let qi = _mm512_add_epi32(_mm512_cvtps_epi32(x), _mm512_set1_epi32(128));
            _mm_storeu_si128(
                dst[o..o + 16].as_mut_ptr() as *mut __m128i,
                _mm512_cvtepi32_epi8(qi),
            );
        }
        o += 16;
    }
    for (d, x) in dst[o..].iter_mut().zip(chunks.remainder()) {
        *d = (libm::rintf(x * inv) as i32 + 128) as u8;
    }
    dst[src.len()..].fill(128);
    scale
}

/// One task's columns.
///
/// # Safety
/// VNNI available; `cols` inside the checked output and owned by this task.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn task(
    aq: &[u8],
    sa: &[f32],
    m: usize,
    k: usize,
    q: &[i8],
    sw: &[f32],
    bias: Option<&[f32]>,
    out: OutPtr,
    ldy: usize,
    cols: core::ops::Range<usize>,
    s: &mut [u8],
) {
    let kp = kpad(k);
    let panel = NR * kp;
    let nc = block_outputs(k);
    let skip = s.as_ptr().align_offset(64);
    let s = &mut s[skip..];
    let (wp, rest) = s.split_at_mut(wblock_bytes(k));
    let skip = rest.as_ptr().align_offset(64);
    let rest: &mut [i32] = bytemuck::cast_slice_mut(&mut rest[skip..skip + 8 * nc]);
    let (wsum, wsc) = rest.split_at_mut(nc);
    let mut n0 = cols.start;
    while n0 < cols.end {
        let nb = nc.min(cols.end - n0);
        let panels = nb.div_ceil(NR);
        // Pack [k/4][32 outputs][4 inputs] per panel, with the per-output sums and scales.
        for p in 0..panels {
            let dst = &mut wp[p * panel..(p + 1) * panel];
            dst.fill(0);
            for j in 0..NR.min(nb - p * NR) {
                let nn = n0 + p * NR + j;
                let row = &q[nn * k..(nn + 1) * k];
                let mut sum = 0i32;
                for (kk, &v) in row.iter().enumerate() {
                    dst[((kk / 4) * NR + j) * 4 + kk % 4] = v as u8;
                    sum += v as i32;
                }
                wsum[p * NR + j] = 128 * sum;
                wsc[p * NR + j] = sw[nn].to_bits() as i32;
            }
            for j in NR.min(nb - p * NR)..NR {
                wsum[p * NR + j] = 0;
                wsc[p * NR + j] = 0;
            }
        }
        let mut i0 = 0;
        while i0 < m {
            let im = MR.min(m - i0);
            for p in 0..panels {
                let col = n0 + p * NR;
                let e = Epilogue {
                    wsum: wsum[p * NR..].as_ptr(),
                    wsc: wsc[p * NR..].as_ptr() as *const f32,
                    sa: sa[i0..].as_ptr(),
                    bias: bias.map_or(core::ptr::null(), |b| b[col..].as_ptr()),
                    nr: NR.min(nb - p * NR),
                };
                // SAFETY: rows i0..i0+im < m and columns col..col+nr <= n are this task's.
                let c = unsafe { out.0.add(i0 * ldy + col) };
                let a = aq[i0 * kp..].as_ptr();
                let w = wp[p * panel..].as_ptr() as *const i8;
                macro_rules! go {
                    ($($m:literal)*) => {
                        match im {
                            // SAFETY: a holds im rows of kp bytes, w one panel, c im rows.
                            $($m => unsafe { kernel::<$m>(kp / 4, a, kp, w, c, ldy, &e) },)*
                            _ => {}
                        }
                    };
                }
                go!(1 2 3 4 5 6 7 8 9 10 11 12);
            }
            i0 += im;
        }
        n0 += nb;
    }
}

struct Epilogue {
    wsum: *const i32,
    wsc: *const f32,
    sa: *const f32,
    bias: *const f32,
    nr: usize,
}

/// `M x 32` tile over all of K, then dequantise and store the first `e.nr` columns.
///
/// # Safety
/// VNNI available; `a` holds M rows of `4 * k4` bytes at stride `lda`, `w` `k4 * 128` bytes,
/// the epilogue pointers 32 values (`sa` M), `c` M rows of `e.nr` writable outputs.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn kernel<const M: usize>(
    k4: usize,
    a: *const u8,
    lda: usize,
    w: *const i8,
    c: *mut f32,
    ldc: usize,
    e: &Epilogue,
) {
    let mut acc = [[_mm512_setzero_si512(); 2]; M];
    for t in 0..k4 {
        // SAFETY: in bounds per the contract.
        unsafe {
            let w0 = _mm512_loadu_si512(w.add(t * 128) as *const _);
            let w1 = _mm512_loadu_si512(w.add(t * 128 + 64) as *const _);
            for (i, acc) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_epi32((a.add(i * lda + 4 * t) as *const i32).read_unaligned());
                acc[0] = _mm512_dpbusd_epi32(acc[0], av, w0);
                acc[1] = _mm512_dpbusd_epi32(acc[1], av, w1);
            }
        }
    }
    for (i, acc) in acc.iter().enumerate() {
        for (v, x) in acc.iter().enumerate() {
            let lanes = e.nr.saturating_sub(16 * v).min(16);
            if lanes == 0 {
                continue;
            }
            let mask = ((1u32 << lanes) - 1) as u16;
            // SAFETY: per the contract; the masked store writes only `lanes` outputs.
            unsafe {
                let ws = _mm512_loadu_si512(e.wsum.add(16 * v) as *const _);
                let sc = _mm512_mul_ps(
                    _mm512_loadu_ps(e.wsc.add(16 * v)),
                    _mm512_set1_ps(*e.sa.add(i)),
                );
                let mut r = _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_sub_epi32(*x, ws)), sc);
                if !e.bias.is_null() {
                    r = _mm512_add_ps(r, _mm512_maskz_loadu_ps(mask, e.bias.add(16 * v)));
                }
                _mm512_mask_storeu_ps(c.add(i * ldc + 16 * v), mask, r);
            }
        }
    }
}
