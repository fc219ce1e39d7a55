//! Matrix multiply `y = x · Wᵀ + b`, the kernel that carries almost all of the model's FLOPs.
//!
//! The left operand comes from a [`RowSource`] (a dense matrix, or an im2col gather for the
//! convolutions, so no im2col buffer is ever materialised); the right operand is a weight
//! [`Matrix`] in f32, f16 or int8, dequantised into f32 panels while it is packed.
//!
//! Why hand-written: the crates that reach BLAS speed (gemm, matrixmultiply) allocate their
//! packing buffers and need std or alloc; the core takes all scratch from its caller.
//!
//! # Design (GotoBLAS/BLIS loop nest, all buffers from the caller's scratch)
//!
//! The output is split into at most `par.threads()` rectangular tiles (by output columns when
//! there are enough, else by rows; see `plan`). Each task then runs, on its tile:
//!
//! ```text
//! for each block of MC rows:                      A block  (MC x KC, L3/L2)
//!   for each block of KC inputs:   pack A rows     row-major, stride ASTRIDE
//!     for each block of NC outputs: pack W panels  KC x NR panels, dequantised (L2)
//!       for each MR rows:                          A micro-panel (L1/L2)
//!         for each NR outputs:     micro-kernel    MR x NR accumulators in registers
//! ```
//!
//! When the tiles are column ranges over all rows (the transformer's products), the tasks
//! share each A block: all pack a range of its rows into one copy, then each computes its
//! columns from it (two fan-outs per block; before, every task packed the whole block).
//!
//! The first K block stores `acc + bias`, later ones add into `y`, so `y` needs no init pass.
//! After the last K block an [`Epilogue`] (GELU, a LayerScaled residual add) finishes each
//! MR x NC piece of `y` while it is still in L1 ([`matmul_fused`]), so the block code needs no
//! separate pass over its 1041 x 4096 activations.
//! A tap-major convolution (`matmul_tap_major`, used by `conv`) packs its weight panels with K
//! permuted from torch's `(ci, tap)` to `(tap, ci)`, the order its im2col rows are gathered in.
//! f16/int8 weights cost the same as f32 in the micro-kernel: they are converted once per
//! packed panel and that panel is reused by all MC rows of the block.
//!
//! Products of at most four rows with f32 row-major weights (the camera head's single token)
//! skip packing: `gemv` reads each weight row once, in place.
//!
//! Paths ([`GemmPath`]): a portable scalar kernel (always compiled, always available), AVX2+FMA
//! and AVX-512F kernels on x86_64 chosen at run time by `cpuid` (no std needed), and a NEON
//! kernel on aarch64. [`matmul`] uses [`GemmPath::best`]; [`matmul_with`] forces one, so tests
//! compare every path against a reference.
//!
//! Measured (Zen 4 EPYC, one core, 1041 x 1024 x 3072, CPU time on a shared VM): ~97-101
//! GFLOP/s for f32, f16 and int8 weights alike, ~85% of the core's 117 GFLOP/s FMA peak; the
//! micro-kernel alone reaches ~112. The rest goes to weight packing (~3%), streaming `y` and
//! A panels from L3 (~8%, partly hidden by the prefetches in `drive`).
//!
//! int8 x int8 and bf16 arithmetic are in [`super::lowp`] (one driver, a micro-kernel per ISA).

use super::epilogue::Epilogue;
use crate::error::{Error, Result};
use crate::parallel::{Parallel, SharedMut};
use crate::weights::{Matrix, WeightData};
use core::ops::Range;

mod gemv;
#[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
mod neon;
mod scalar;
#[cfg(target_arch = "x86_64")]
mod x86;


/// Rows of the left operand, produced on demand.
pub trait RowSource: Sync {
    fn rows(&self) -> usize;
    fn cols(&self) -> usize;
    /// Writes elements `k0 .. k0 + dst.len()` of row `r` into `dst`.
    fn row_segment(&self, r: usize, k0: usize, dst: &mut [f32]);
    /// Writes elements `k0 .. k0 + kc` of rows `r0 .. r0 + rows` into `dst`, row `i` at
    /// `dst[i * ld ..]`. The GEMM packs its A blocks through this; sources that can gather
    /// several rows faster than one `row_segment` each (im2col) may override it.
    fn pack_rows(&self, r0: usize, rows: usize, k0: usize, kc: usize, dst: &mut [f32], ld: usize) {
        for i in 0..rows {
            self.row_segment(r0 + i, k0, &mut dst[i * ld..i * ld + kc]);
        }
    }
    /// Checks that every row segment the GEMM may ask for can be produced without panicking
    /// (e.g. the backing slice is long enough). Called once per [`matmul`].
    fn validate(&self) -> Result<()> {
        Ok(())
    }
}

/// A dense row-major matrix with a row stride.
#[derive(Clone, Copy)]
pub struct Dense<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    pub stride: usize,
}

impl<'a> Dense<'a> {
    pub fn new(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Dense {
            data,
            rows,
            cols,
            stride: cols,
        }
    }
}

impl RowSource for Dense<'_> {
    fn rows(&self) -> usize {
        self.rows
    }
    fn cols(&self) -> usize {
        self.cols
    }
    fn row_segment(&self, r: usize, k0: usize, dst: &mut [f32]) {
        let s = r * self.stride + k0;
        dst.copy_from_slice(&self.data[s..s + dst.len()]);
    }
    fn validate(&self) -> Result<()> {
        if self.rows == 0 || self.cols == 0 {
            return Ok(());
        }
        let bad = Error::BadInput {
            what: "matmul: dense input shorter than rows x stride",
        };
        if self.rows > 1 && self.stride < self.cols {
            return Err(Error::BadInput {
                what: "matmul: dense input stride smaller than its width",
            });
        }
        let need = (self.rows - 1)
            .checked_mul(self.stride)
            .and_then(|v| v.checked_add(self.cols))
            .ok_or(bad.clone())?;
        if self.data.len() < need {
            return Err(bad);
        }
        Ok(())
    }
}

/// Depth (K) of a packed block.
pub(crate) const KC: usize = 512;
/// Row stride of the packed A block: KC plus one cache line, so the MR rows a micro-kernel
/// reads at once fall into different L1 sets.
pub(crate) const ASTRIDE: usize = KC + 16;
/// Rows of a packed A block (a multiple of every path's MR: 12, 6, 4, 8). Large enough that
/// a whole frame's tokens (~1041) form one block, so each weight panel is packed only once.
pub(crate) const MC: usize = 1056;
/// Outputs of a packed weight block (a multiple of every path's NR: 32, 16, 8 except NEON's
/// 12, which uses 252): NC x KC f32 is 512 KiB, which stays in a 1 MiB L2 while all MC rows
/// stream past it. (KC = 512 halves the passes over `y` for K = 1024 against KC = 384, worth
/// ~4% on the 1041 x 1024 x 3072 shape; larger KC measured no better.)
pub(crate) const NC: usize = 256;
/// Scratch per task: the A block, the W block, and slack to align both to 64 bytes.
const TASK_SCRATCH: usize = MC * ASTRIDE + NC * KC + 32;

/// Scratch (in f32 elements) that [`matmul`] needs for `threads` parallel tasks
/// (about 2.75 MB per thread).
pub const fn gemm_scratch_len(threads: usize) -> usize {
    threads * TASK_SCRATCH
}

/// An implementation of the inner kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum GemmPath {
    /// Portable Rust, any target (auto-vectorised at the target's baseline).
    Scalar,
    /// x86_64 AVX2 + FMA + F16C, 6 x 16 micro-kernel.
    Avx2,
    /// x86_64 AVX-512F, 12 x 32 micro-kernel.
    Avx512,
    /// aarch64 NEON, 8 x 12 micro-kernel.
    Neon,
}

impl GemmPath {
    pub const ALL: [GemmPath; 4] = [
        GemmPath::Scalar,
        GemmPath::Avx2,
        GemmPath::Avx512,
        GemmPath::Neon,
    ];

    /// True when this CPU (and OS) can run the path.
    pub fn is_available(self) -> bool {
        match self {
            GemmPath::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            GemmPath::Avx2 => x86::has_avx2(),
            #[cfg(target_arch = "x86_64")]
            GemmPath::Avx512 => x86::has_avx512(),
            // NEON is part of the aarch64 baseline (absent only on soft-float targets).
            GemmPath::Neon => cfg!(all(target_arch = "aarch64", target_feature = "neon")),
            #[allow(unreachable_patterns)]
            _ => false,
        }
    }

    /// The fastest available path.
    pub fn best() -> GemmPath {
        [GemmPath::Avx512, GemmPath::Avx2, GemmPath::Neon]
            .into_iter()
            .find(|p| p.is_available())
            .unwrap_or(GemmPath::Scalar)
    }

    pub const fn name(self) -> &'static str {
        match self {
            GemmPath::Scalar => "scalar",
            GemmPath::Avx2 => "avx2",
            GemmPath::Avx512 => "avx512",
            GemmPath::Neon => "neon",
        }
    }

    /// Micro-tile (MR rows, NR outputs).
    pub(crate) const fn tile(self) -> (usize, usize) {
        match self {
            GemmPath::Scalar => (scalar::MR, scalar::NR),
            GemmPath::Avx2 => (6, 16),
            #[cfg(target_arch = "x86_64")]
            GemmPath::Avx512 => (x86::MR512, x86::NR512),
            #[cfg(not(target_arch = "x86_64"))]
            GemmPath::Avx512 => (0, 0),
            GemmPath::Neon => (8, 12),
        }
    }
}

/// `y[r * ldy + n] = sum_k a[r][k] * w[n][k] + bias[n]` for all rows `r` of `a`.
///
/// `y` must hold `(a.rows() - 1) * ldy + w.rows` elements (only those `w.rows` columns of each
/// row are written); `scratch` at least [`gemm_scratch_len`]`(par.threads())`.
pub fn matmul(
    par: &dyn Parallel,
    a: &dyn RowSource,
    w: &Matrix<'_>,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    matmul_with(GemmPath::best(), par, a, w, bias, y, ldy, scratch)
}

/// [`matmul`] on a chosen path (`Err` if this CPU cannot run it).
#[allow(clippy::too_many_arguments)]
pub fn matmul_with(
    path: GemmPath,
    par: &dyn Parallel,
    a: &dyn RowSource,
    w: &Matrix<'_>,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    matmul_impl(path, par, a, w, 1, bias, &Epilogue::None, y, ldy, scratch)
}

/// [`matmul`], then `ep` applied to every output element, fused: each piece of `y` is finished
/// right after its last K block, while it is in L1.
#[allow(clippy::too_many_arguments)]
pub fn matmul_fused(
    par: &dyn Parallel,
    a: &dyn RowSource,
    w: &Matrix<'_>,
    bias: Option<&[f32]>,
    ep: &Epilogue<'_>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    matmul_fused_with(GemmPath::best(), par, a, w, bias, ep, y, ldy, scratch)
}

/// [`matmul_fused`] on a chosen path (`Err` if this CPU cannot run it).
#[allow(clippy::too_many_arguments)]
pub fn matmul_fused_with(
    path: GemmPath,
    par: &dyn Parallel,
    a: &dyn RowSource,
    w: &Matrix<'_>,
    bias: Option<&[f32]>,
    ep: &Epilogue<'_>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    matmul_impl(path, par, a, w, 1, bias, ep, y, ldy, scratch)
}

/// [`matmul`] for a convolution whose left operand's columns are in `(tap, ci)` order while
/// the weights stay as torch stores them, `(ci, tap)` with `taps` kernel taps: the weight
/// packing permutes K instead (see [`pack_w_taps`]).
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul_tap_major(
    par: &dyn Parallel,
    a: &dyn RowSource,
    w: &Matrix<'_>,
    taps: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    if taps == 0 || w.k_major || !w.cols.is_multiple_of(taps) {
        return Err(Error::BadInput {
            what: "matmul: tap-major weights must be row-major with K a multiple of the taps",
        });
    }
    matmul_impl(GemmPath::best(), par, a, w, taps, bias, &Epilogue::None, y, ldy, scratch)
}

#[allow(clippy::too_many_arguments)]
fn matmul_impl(
    path: GemmPath,
    par: &dyn Parallel,
    a: &dyn RowSource,
    w: &Matrix<'_>,
    taps: usize,
    bias: Option<&[f32]>,
    ep: &Epilogue<'_>,
    y: &mut [f32],
    ldy: usize,
    scratch: &mut [f32],
) -> Result<()> {
    if !path.is_available() {
        return Err(Error::Config {
            what: "matmul: this GEMM path is not available on this CPU",
        });
    }
    let (m, k, n) = (a.rows(), a.cols(), w.rows);
    check(a, w, bias, y.len(), ldy)?;
    ep.validate(m, n)?;
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        for r in 0..m {
            let yr = &mut y[r * ldy..r * ldy + n];
            match bias {
                Some(b) => yr.copy_from_slice(&b[..n]),
                None => yr.fill(0.0),
            }
            // SAFETY: validated above; one thread.
            unsafe { ep.apply_segment(r, 0, yr) };
        }
        return Ok(());
    }
    let (mr, nr) = path.tile();
    let p = plan(m, n, k, mr, nr, par.threads().max(1));
    let tasks = p.tm * p.tn;
    let need = gemm_scratch_len(tasks);
    if scratch.len() < need {
        return Err(Error::BufferTooSmall {
            what: "matmul scratch",
            needed: need as u64,
            got: scratch.len() as u64,
        });
    }
    if gemv::applies(m, w, taps) && m * k <= need {
        let arows = &mut scratch[..m * k];
        for (r, row) in arows.chunks_exact_mut(k).enumerate() {
            a.row_segment(r, 0, row);
        }
        gemv::gemv(path, par, arows, m, w, bias, ep, y, ldy);
        return Ok(());
    }
    let out = OutPtr(y.as_mut_ptr());
    let job = Job {
        a,
        w,
        bias,
        ep,
        out,
        ldy,
        path,
        taps,
    };
    let scratch = &mut scratch[..need];
    if p.tm == 1 && p.tn > 1 && m.saturating_mul(k) >= SHARED_PACK_MIN {
        shared_a(par, &job, m, n, k, tasks, scratch);
        return Ok(());
    }
    let scr = SharedMut::new(scratch);
    par.run(tasks, &|t| {
        // SAFETY: task t alone uses [t * TASK_SCRATCH, (t + 1) * TASK_SCRATCH) of the scratch,
        // which holds `tasks` such parts (checked above).
        let s = unsafe { scr.slice(t * TASK_SCRATCH..(t + 1) * TASK_SCRATCH) };
        let (ti, tj) = (t / p.tn, t % p.tn);
        let rows = chunk(m, mr, p.tm, ti);
        let cols = chunk(n, nr, p.tn, tj);
        if !rows.is_empty() && !cols.is_empty() {
            job.run(Step::Tile { rows, cols, s });
        }
    });
    Ok(())
}

/// Elements of A (`m x k`) from which column tasks share one packed copy of each A block
/// instead of each packing its own: below it, the second fan-out per block costs more than
/// the copy it saves.
const SHARED_PACK_MIN: usize = 1 << 16;

/// The column-split plan (`tasks` column tiles over all `m` rows) with each A block packed
/// once, its rows split over the tasks, into task 0's A area, then read by every column task;
/// without this every task packed the whole block (3.5% of a frame's samples). Each task
/// computes exactly what [`drive`] would, so results are bit-identical to it.
fn shared_a(
    par: &dyn Parallel,
    job: &Job<'_, '_, '_>,
    m: usize,
    n: usize,
    k: usize,
    tasks: usize,
    scratch: &mut [f32],
) {
    let (mr, nr) = job.path.tile();
    let (a_off, _) = scratch_offsets(scratch.as_ptr());
    let scr = SharedMut::new(scratch);
    let mc = row_block(m, mr);
    let mut m0 = 0;
    while m0 < m {
        let mb = mc.min(m - m0);
        let mut k0 = 0;
        while k0 < k {
            let kc = KC.min(k - k0);
            par.run(tasks, &|t| {
                let r = crate::parallel::split_range(mb, tasks, t);
                if r.is_empty() {
                    return;
                }
                // SAFETY: the tasks' row ranges are disjoint, inside task 0's A area
                // (mb <= MC rows of ASTRIDE), and nothing reads the area during this run.
                let dst = unsafe { scr.slice(a_off + r.start * ASTRIDE..a_off + r.end * ASTRIDE) };
                job.a.pack_rows(m0 + r.start, r.len(), k0, kc, dst, ASTRIDE);
            });
            par.run(tasks, &|t| {
                let cols = chunk(n, nr, tasks, t);
                if cols.is_empty() {
                    return;
                }
                // SAFETY: during this run the A area is only read; task t's W area lies in
                // its own part [t * TASK_SCRATCH, (t + 1) * TASK_SCRATCH), after task 0's A
                // area for t = 0, and no other task touches it.
                let (ap, wp) = unsafe {
                    let base = t * TASK_SCRATCH;
                    let (_, w_off) = scratch_offsets(scr.ptr().wrapping_add(base));
                    (
                        scr.slice_ref(a_off..a_off + MC * ASTRIDE),
                        scr.slice(base + w_off..base + w_off + NC * KC),
                    )
                };
                job.run(Step::Block { m0, mb, k0, kc, cols, ap, wp });
            });
            k0 += kc;
        }
        m0 += mb;
    }
}

/// Rejects every shape the kernels could not handle without indexing out of bounds.
fn check(
    a: &dyn RowSource,
    w: &Matrix<'_>,
    bias: Option<&[f32]>,
    ylen: usize,
    ldy: usize,
) -> Result<()> {
    let (m, k, n) = (a.rows(), a.cols(), w.rows);
    if w.cols != k {
        return Err(Error::BadInput {
            what: "matmul: inner dimensions differ",
        });
    }
    a.validate()?;
    let too_large = Error::TooLarge {
        what: "matmul operand size",
    };
    let wlen = n.checked_mul(k).ok_or(too_large.clone())?;
    let short = match w.data {
        WeightData::F32(d) => d.len() < wlen,
        WeightData::F16(d) => d.len() < wlen,
        WeightData::I8 { q, scale } => q.len() < wlen || scale.len() < n,
    };
    if short {
        return Err(Error::BadInput {
            what: "matmul: weight data shorter than rows x cols",
        });
    }
    if bias.is_some_and(|b| b.len() < n) {
        return Err(Error::BadInput {
            what: "matmul: bias shorter than output width",
        });
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    let ylen_need = (m - 1)
        .checked_mul(ldy)
        .and_then(|v| v.checked_add(n))
        .ok_or(too_large)?;
    if ldy < n || ylen < ylen_need {
        return Err(Error::BufferTooSmall {
            what: "matmul output",
            needed: ylen_need as u64,
            got: ylen as u64,
        });
    }
    Ok(())
}

/// How the output is cut into `tm x tn` task tiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Plan {
    pub tm: usize,
    pub tn: usize,
}

/// Picks the task grid with the smallest estimated per-task time (in multiply-adds).
///
/// Splitting by columns keeps each weight panel packed by one task only; splitting by rows
/// duplicates weight packing but is the only option when `n` is narrow (convolutions).
/// Tasks are not created for tiny products, where waking a thread costs more than it saves.
pub(crate) fn plan(m: usize, n: usize, k: usize, mr: usize, nr: usize, threads: usize) -> Plan {
    // A pool wake-up costs a few microseconds, ~2^16 multiply-adds on one core.
    const MIN_TASK: usize = 1 << 16;
    // Packing one element costs about as much as this many micro-kernel multiply-adds.
    const PACK: usize = 16;
    let mut best = (usize::MAX, Plan { tm: 1, tn: 1 });
    let (mblocks, nblocks) = (m.div_ceil(mr), n.div_ceil(nr));
    for tn in 1..=threads.min(nblocks) {
        for tm in 1..=(threads / tn).min(mblocks) {
            let mt = mblocks.div_ceil(tm) * mr;
            let nt = nblocks.div_ceil(tn) * nr;
            // Saturating: an estimate must not overflow (and panic in debug) on huge shapes.
            let macs = mt
                .min(m)
                .saturating_mul(nt.min(n.next_multiple_of(nr)))
                .saturating_mul(k);
            if tm * tn > 1 && macs < MIN_TASK {
                continue;
            }
            let packs = mt.min(m).saturating_add(nt.saturating_mul(mt.div_ceil(MC)));
            let cost = macs.saturating_add(PACK.saturating_mul(k).saturating_mul(packs));
            if cost < best.0 {
                best = (cost, Plan { tm, tn });
            }
        }
    }
    best.1
}

/// The `t`-th of `parts` ranges of `0..n`, cut on multiples of `unit` so that only the last
/// range has a partial micro-tile.
fn chunk(n: usize, unit: usize, parts: usize, t: usize) -> Range<usize> {
    let r = crate::parallel::split_range(n.div_ceil(unit), parts, t);
    (r.start * unit).min(n)..(r.end * unit).min(n)
}

/// The output base pointer, shared by tasks that write disjoint tiles.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: every task writes only the rows x cols tile it was given, and the tiles of one
// matmul call are disjoint; the pointer outlives `run` because `y` is borrowed for the call.
unsafe impl Sync for OutPtr {}
unsafe impl Send for OutPtr {}

struct Job<'j, 'w, 'e> {
    a: &'j dyn RowSource,
    w: &'j Matrix<'w>,
    bias: Option<&'j [f32]>,
    ep: &'j Epilogue<'e>,
    out: OutPtr,
    ldy: usize,
    path: GemmPath,
    /// 1 for a plain product; else the kernel taps of a tap-major convolution.
    taps: usize,
}

/// One step of a task's work, for [`Job::run`]'s dispatch on the path.
enum Step<'s> {
    /// A whole `rows x cols` tile, packing its own A blocks into the task's scratch.
    Tile { rows: Range<usize>, cols: Range<usize>, s: &'s mut [f32] },
    /// Columns `cols` of one already packed A block (rows `m0 .. m0 + mb`, inputs
    /// `k0 .. k0 + kc`), shared read-only with the other column tasks; `wp` is this task's
    /// weight block.
    Block { m0: usize, mb: usize, k0: usize, kc: usize, cols: Range<usize>, ap: &'s [f32], wp: &'s mut [f32] },
}

impl Job<'_, '_, '_> {
    fn run(&self, step: Step<'_>) {
        macro_rules! go {
            ($k:ty) => {
                match step {
                    // SAFETY: `matmul_impl` checked that the CPU has the path's features and
                    // gives every task a disjoint output tile.
                    Step::Tile { rows, cols, s } => unsafe { drive::<$k>(self, rows, cols, s) },
                    // SAFETY: as above; `ap` holds the packed rows `matmul_impl` describes.
                    Step::Block { m0, mb, k0, kc, cols, ap, wp } => unsafe {
                        block::<$k>(self, m0, mb, k0, kc, cols, ap, wp)
                    },
                }
            };
        }
        match self.path {
            #[cfg(target_arch = "x86_64")]
            GemmPath::Avx2 => go!(x86::Avx2),
            #[cfg(target_arch = "x86_64")]
            GemmPath::Avx512 => go!(x86::Avx512),
            #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
            GemmPath::Neon => go!(neon::Neon),
            _ => go!(scalar::Scalar),
        }
    }
}

/// What a micro-kernel does with its accumulators at the end.
#[derive(Clone, Copy)]
pub(crate) enum Store {
    /// `c = acc + bias` (bias pointer to NR values) — first K block.
    Bias(*const f32),
    /// `c = acc` — first K block, no bias.
    Set,
    /// `c += acc` — later K blocks.
    Add,
}

/// The per-path kernels the driver is generic over.
pub(crate) trait Kernels {
    const MR: usize;
    const NR: usize;
    /// `c[i * ldc + j] (op)= sum_k a[i * ASTRIDE + k] * w[k * NR + j]` for `i < m`, `j < NR`.
    ///
    /// # Safety
    /// `1 <= m <= MR`; `a` readable for `m` rows of `kc`, `w` for `kc * NR`, `c` writable for
    /// `m` rows of `NR` with stride `ldc`; the CPU has the path's features.
    unsafe fn tile(
        m: usize,
        kc: usize,
        a: *const f32,
        w: *const f32,
        c: *mut f32,
        ldc: usize,
        st: Store,
    );
    /// Packs outputs `n0 .. n0 + nr` (`nr <= NR`), inputs `k0 .. k0 + kc` of `w` into
    /// `dst[k * NR + j]` as f32, zero for `j >= nr`.
    ///
    /// # Safety
    /// The ranges are inside `w` (checked by `matmul`); the CPU has the path's features.
    unsafe fn pack_w(w: &Matrix<'_>, n0: usize, nr: usize, k0: usize, kc: usize, dst: &mut [f32]);
    /// Hints that the line holding `p` will be needed soon (into L2). Never faults.
    fn prefetch_l2(_p: *const f32) {}
    /// [`Kernels::tile`], also fetching the `lines` cache lines from `pf` on into L2. Paths
    /// whose kernel can spread them over its K loop override this: issued in one burst they
    /// fill the line-fill buffers that the kernel's own weight loads need.
    ///
    /// # Safety
    /// As [`Kernels::tile`]; `pf` may point anywhere (prefetches never fault).
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile_prefetch(
        m: usize,
        kc: usize,
        a: *const f32,
        w: *const f32,
        c: *mut f32,
        ldc: usize,
        st: Store,
        pf: *const f32,
        lines: usize,
    ) {
        for l in 0..lines {
            Self::prefetch_l2(pf.wrapping_add(16 * l));
        }
        // SAFETY: forwarded contract.
        unsafe { Self::tile(m, kc, a, w, c, ldc, st) }
    }
}

/// Offsets (in elements, from the start of a task's scratch part at `base`) of its A block
/// and W block, each 64-byte aligned.
fn scratch_offsets(base: *const f32) -> (usize, usize) {
    let a = base.align_offset(64).min(16);
    let w_end_of_a = a + MC * ASTRIDE;
    let w = w_end_of_a + base.wrapping_add(w_end_of_a).align_offset(64).min(16);
    (a, w)
}

/// Splits a task's scratch into its A block and W block, each 64-byte aligned.
fn split_scratch(s: &mut [f32]) -> (&mut [f32], &mut [f32]) {
    let (a, w) = scratch_offsets(s.as_ptr());
    let (ap, rest) = s.split_at_mut(w);
    (&mut ap[a..a + MC * ASTRIDE], &mut rest[..NC * KC])
}

/// Rows per A block for a tile of `rows` rows: equal blocks (rounded to MR) so that a
/// 1100-row tile is not cut 1056 + 44.
fn row_block(rows: usize, mr: usize) -> usize {
    let mc_max = MC / mr * mr;
    let blocks = rows.div_ceil(mc_max).max(1);
    rows.div_ceil(blocks).next_multiple_of(mr).min(mc_max)
}

/// One task's tile: the loop nest of the module docs.
///
/// # Safety
/// The CPU supports `K`'s features; `rows x cols` is inside the checked output and no other
/// task writes it.
unsafe fn drive<K: Kernels>(
    job: &Job<'_, '_, '_>,
    rows: Range<usize>,
    cols: Range<usize>,
    s: &mut [f32],
) {
    let (ap, wp) = split_scratch(s);
    let k = job.a.cols();
    let mc = row_block(rows.len(), K::MR);
    let mut m0 = rows.start;
    while m0 < rows.end {
        let mb = mc.min(rows.end - m0);
        let mut k0 = 0;
        while k0 < k {
            let kc = KC.min(k - k0);
            job.a.pack_rows(m0, mb, k0, kc, ap, ASTRIDE);
            // SAFETY: forwarded contract; `ap` now holds the block's rows.
            unsafe { block::<K>(job, m0, mb, k0, kc, cols.clone(), ap, wp) };
            k0 += kc;
        }
        m0 += mb;
    }
}

/// Columns `cols` of the product of one packed A block (rows `m0 .. m0 + mb`, inputs
/// `k0 .. k0 + kc`, row `i` at `ap[i * ASTRIDE ..]`) and the weights: packs the W blocks into
/// `wp` and runs the micro-kernels, then the epilogue after the last K block.
///
/// # Safety
/// As [`drive`], for the `mb x cols` piece of the output; `ap` holds the packed block.
#[allow(clippy::too_many_arguments)]
unsafe fn block<K: Kernels>(
    job: &Job<'_, '_, '_>,
    m0: usize,
    mb: usize,
    k0: usize,
    kc: usize,
    cols: Range<usize>,
    ap: &[f32],
    wp: &mut [f32],
) {
    let k = job.a.cols();
    let (mr, nr) = (K::MR, K::NR);
    let nc = NC / nr * nr;
    let mut n0 = cols.start;
    while n0 < cols.end {
        let nb = nc.min(cols.end - n0);
        let panels = nb.div_ceil(nr);
        for p in 0..panels {
            let pn = nr.min(nb - p * nr);
            let panel = &mut wp[p * kc * nr..(p + 1) * kc * nr];
            if job.taps > 1 {
                pack_w_taps(job.w, job.taps, nr, n0 + p * nr, pn, k0, kc, panel);
            } else {
                // SAFETY: n0 + p*nr + pn <= n and k0 + kc <= k, checked in `matmul`.
                unsafe { K::pack_w(job.w, n0 + p * nr, pn, k0, kc, panel) };
            }
        }
        let mut i0 = 0;
        while i0 < mb {
            let im = mr.min(mb - i0);
            let a_ptr = ap[i0 * ASTRIDE..].as_ptr();
            // The next row panel's A (from L3: the A block exceeds L2) and output rows
            // (L3 or DRAM) are fetched to L2 while this panel computes; without this
            // the kernel stalls ~10% on them. The A rows are one contiguous range (stride
            // ASTRIDE), split over this panel's tiles; each tile fetches the next panel's
            // output rows of its own columns. (All in one burst before the panel, they stalled
            // on the fill buffers: 5% of a frame's samples sat on these prefetches.)
            // Addresses past the end are harmless.
            let next = i0 + im;
            let next_rows = if next < mb { mr.min(mb - next) } else { 0 };
            let a_next = ap.as_ptr().wrapping_add(next * ASTRIDE);
            let a_lines = (next_rows * ASTRIDE).div_ceil(16);
            for p in 0..panels {
                let col = n0 + p * nr;
                let pn = nr.min(nb - p * nr);
                for r in next..next + next_rows {
                    let yrow = (m0 + r) * job.ldy + col;
                    for q in (0..pn).step_by(16) {
                        K::prefetch_l2(job.out.0.wrapping_add(yrow + q));
                    }
                }
                let (l0, l1) = (a_lines * p / panels, a_lines * (p + 1) / panels);
                let pf = a_next.wrapping_add(16 * l0);
                let w_ptr = wp[p * kc * nr..].as_ptr();
                let st = match (k0, job.bias) {
                    (0, Some(b)) => Store::Bias(b[col..].as_ptr()),
                    (0, None) => Store::Set,
                    _ => Store::Add,
                };
                // SAFETY: row m0+i0+im-1 < m and column col+pn <= n lie in the
                // output `matmul` checked; this task alone owns them.
                let c = unsafe { job.out.0.add((m0 + i0) * job.ldy + col) };
                if pn == nr {
                    // SAFETY: see the `Kernels::tile` contract, established above.
                    unsafe { K::tile_prefetch(im, kc, a_ptr, w_ptr, c, job.ldy, st, pf, l1 - l0) };
                } else {
                    for l in l0..l1 {
                        K::prefetch_l2(a_next.wrapping_add(16 * l));
                    }
                    // SAFETY: as above, for the partial tile.
                    unsafe { tail_tile::<K>(im, pn, kc, a_ptr, w_ptr, c, job.ldy, st) };
                }
            }
            if k0 + kc == k && !job.ep.is_none() {
                for r in m0 + i0..m0 + i0 + im {
                    // SAFETY: row r, columns n0 .. n0 + nb are this task's, complete
                    // (last K block) and inside the checked output; `matmul_impl`
                    // validated the epilogue for the whole output.
                    unsafe {
                        let seg = core::slice::from_raw_parts_mut(job.out.0.add(r * job.ldy + n0), nb);
                        job.ep.apply_segment(r, n0, seg);
                    }
                }
            }
            i0 += im;
        }
        n0 += nb;
    }
}

/// Largest MR x NR over the paths, for the stack tile of partial panels.
const TILE_MAX: usize = 12 * 32;

/// A micro-tile with only `pn < NR` valid outputs: run the kernel on a stack tile and copy
/// the valid columns, so the full-width kernels never touch memory past column `n`.
///
/// # Safety
/// As [`Kernels::tile`], with `c` valid for `m` rows of `pn`.
#[allow(clippy::too_many_arguments)]
unsafe fn tail_tile<K: Kernels>(
    m: usize,
    pn: usize,
    kc: usize,
    a: *const f32,
    w: *const f32,
    c: *mut f32,
    ldc: usize,
    st: Store,
) {
    let nr = K::NR;
    let mut tile = [0.0f32; TILE_MAX];
    let mut bias = [0.0f32; 64];
    let st = match st {
        Store::Bias(b) => {
            // SAFETY: the caller's bias has `pn` values left at `b`.
            bias[..pn].copy_from_slice(unsafe { core::slice::from_raw_parts(b, pn) });
            Store::Bias(bias.as_ptr())
        }
        Store::Add => {
            for i in 0..m {
                // SAFETY: row i of the caller's tile has `pn` valid outputs.
                let src = unsafe { core::slice::from_raw_parts(c.add(i * ldc), pn) };
                tile[i * nr..i * nr + pn].copy_from_slice(src);
            }
            Store::Add
        }
        Store::Set => Store::Set,
    };
    // SAFETY: the stack tile holds m x NR with stride NR.
    unsafe { K::tile(m, kc, a, w, tile.as_mut_ptr(), nr, st) };
    for i in 0..m {
        // SAFETY: as above.
        let dst = unsafe { core::slice::from_raw_parts_mut(c.add(i * ldc), pn) };
        dst.copy_from_slice(&tile[i * nr..i * nr + pn]);
    }
}

/// Portable weight packing (the scalar and NEON paths; x86 has converting versions).
#[inline(always)]
pub(crate) fn pack_w_generic<const NR: usize>(
    w: &Matrix<'_>,
    n0: usize,
    nr: usize,
    k0: usize,
    kc: usize,
    dst: &mut [f32],
) {
    let dst = &mut dst[..kc * NR];
    if nr < NR {
        dst.fill(0.0);
    }
    let (rs, ks) = if w.k_major { (1, w.rows) } else { (w.cols, 1) };
    macro_rules! pack {
        ($v:expr, $conv:expr) => {
            for j in 0..nr {
                let base = (n0 + j) * rs + k0 * ks;
                let conv = $conv(n0 + j);
                for (kk, d) in dst.chunks_exact_mut(NR).enumerate() {
                    d[j] = conv($v[base + kk * ks]);
                }
            }
        };
    }
    match w.data {
        WeightData::F32(v) => pack!(v, |_| |x: f32| x),
        WeightData::F16(v) => pack!(v, |_| |x: half::f16| x.to_f32()),
        WeightData::I8 { q, scale } => pack!(q, |n: usize| {
            let s = scale[n];
            move |x: i8| x as f32 * s
        }),
    }
}

/// Packs a convolution's weight panel with K permuted from torch's `(ci, tap)` to `(tap, ci)`,
/// the order in which a tap-major im2col reads contiguous channel runs of an HWC map.
///
/// Why permute here and not in a reordered copy of the weights: the core never allocates and
/// borrows weights where they lie; a panel is packed once per block of up to `MC` rows, so the
/// strided read costs ~1/MC of the block's multiply-adds, where the channel-major im2col paid a
/// strided gather per element of every A row.
#[allow(clippy::too_many_arguments)]
pub(crate) fn pack_w_taps(
    w: &Matrix<'_>,
    taps: usize,
    full: usize,
    n0: usize,
    nr: usize,
    k0: usize,
    kc: usize,
    dst: &mut [f32],
) {
    let dst = &mut dst[..kc * full];
    if nr < full {
        dst.fill(0.0);
    }
    let cin = w.cols / taps;
    let nr = nr.min(full);
    // k outer, outputs inner: each packed row of `full` values is written once, in order,
    // reading the `nr` weight rows at one offset. (Output by output, every value went to a
    // different line of a panel larger than L1: 2.2% of a frame's samples.)
    macro_rules! pack {
        ($v:expr, |$x:ident, $j:ident| $conv:expr) => {
            let (mut tap, mut ci) = (k0 / cin, k0 % cin);
            for d in dst.chunks_exact_mut(full) {
                let at = ci * taps + tap;
                for ($j, d) in d[..nr].iter_mut().enumerate() {
                    let $x = $v[(n0 + $j) * w.cols + at];
                    *d = $conv;
                }
                ci += 1;
                if ci == cin {
                    ci = 0;
                    tap += 1;
                }
            }
        };
    }
    match w.data {
        WeightData::F32(v) => {
            pack!(v, |x, _j| x);
        }
        WeightData::F16(v) => {
            pack!(v, |x, _j| x.to_f32());
        }
        WeightData::I8 { q, scale } => {
            let scale = &scale[n0..n0 + nr];
            pack!(q, |x, j| x as f32 * scale[j]);
        }
    }
}
