//! The executor the kernels fan work out through. The core never spawns threads: a std caller
//! plugs in a thread pool (the CLI uses rayon), bare metal uses [`Sequential`].

/// Runs `tasks` independent jobs, each index exactly once, possibly concurrently.
///
/// Kernels create at most [`Parallel::threads`] tasks per call and give task `t` the `t`-th
/// slice of their scratch space, so an implementation must not run two jobs with the same
/// index at once (none would: each index is run once).
pub trait Parallel: Sync {
    /// How many tasks may run at once (>= 1).
    fn threads(&self) -> usize;
    /// Calls `job(t)` for every `t` in `0..tasks` and returns when all have finished.
    fn run(&self, tasks: usize, job: &(dyn Fn(usize) + Sync));
}

/// Runs every task on the calling thread, in order.
#[derive(Debug, Clone, Copy, Default)]
pub struct Sequential;

impl Parallel for Sequential {
    fn threads(&self) -> usize {
        1
    }
    fn run(&self, tasks: usize, job: &(dyn Fn(usize) + Sync)) {
        for t in 0..tasks {
            job(t);
        }
    }
}

/// The `t`-th of `parts` near-equal contiguous ranges of `0..n`.
pub const fn split_range(n: usize, parts: usize, t: usize) -> core::ops::Range<usize> {
    let base = n / parts;
    let extra = n % parts;
    let start = t * base + if t < extra { t } else { extra };
    let len = base + if t < extra { 1 } else { 0 };
    start..start + len
}

/// A mutable slice that parallel tasks write through at disjoint ranges.
///
/// Why unsafe: `Parallel::run` takes a shared `Fn`, so tasks cannot each hold a `&mut` piece of
/// one output without splitting it up front into a collection, which would need an allocation.
/// Every use hands each task a range no other task touches.
pub(crate) struct SharedMut<'a, T> {
    ptr: *mut T,
    len: usize,
    _life: core::marker::PhantomData<&'a mut [T]>,
}

unsafe impl<T: Send> Sync for SharedMut<'_, T> {}
unsafe impl<T: Send> Send for SharedMut<'_, T> {}

impl<'a, T> SharedMut<'a, T> {
    pub(crate) fn new(s: &'a mut [T]) -> Self {
        SharedMut { ptr: s.as_mut_ptr(), len: s.len(), _life: core::marker::PhantomData }
    }
    /// The start of the slice (for address arithmetic such as alignment; never dereferenced
    /// through this).
    pub(crate) fn ptr(&self) -> *const T {
        self.ptr
    }
    /// The address of element `i` (for prefetches; never dereferenced through this, so `i`
    /// may be past the end).
    pub(crate) fn ptr_at(&self, i: usize) -> *const T {
        self.ptr.wrapping_add(i)
    }
    /// A shared view of `range`.
    ///
    /// # Safety
    /// No mutable slice obtained from this value may overlap it while it lives.
    pub(crate) unsafe fn slice_ref(&self, range: core::ops::Range<usize>) -> &'a [T] {
        assert!(range.start <= range.end && range.end <= self.len);
        // SAFETY: in bounds (checked above); no overlapping writer is the caller's contract.
        unsafe { core::slice::from_raw_parts(self.ptr.add(range.start), range.end - range.start) }
    }
    /// # Safety
    /// No two live slices obtained from this value may overlap.
    #[allow(clippy::mut_from_ref)]
    pub(crate) unsafe fn slice(&self, range: core::ops::Range<usize>) -> &'a mut [T] {
        assert!(range.start <= range.end && range.end <= self.len);
        // SAFETY: in bounds (checked above); disjointness is the caller's contract.
        unsafe { core::slice::from_raw_parts_mut(self.ptr.add(range.start), range.end - range.start) }
    }
}

/// Elements below which [`for_row_chunks`] runs on the calling thread: waking a worker costs
/// a few microseconds, about what a core spends on this many elementwise operations.
const MIN_PARALLEL_ELEMENTS: usize = 1 << 15;

/// Calls `f(rows, chunk)` on near-equal contiguous ranges of the rows of `data` (`row_len`
/// elements each; a partial last row is not visited), one range per task, so that the
/// elementwise passes between GEMMs (norms, GELU, residual adds) keep every core busy.
pub fn for_row_chunks<T: Send>(
    par: &dyn Parallel,
    data: &mut [T],
    row_len: usize,
    f: &(dyn Fn(core::ops::Range<usize>, &mut [T]) + Sync),
) {
    if row_len == 0 {
        return;
    }
    let rows = data.len() / row_len;
    let tasks = if rows * row_len < MIN_PARALLEL_ELEMENTS { 1 } else { par.threads().clamp(1, rows.max(1)) };
    if tasks == 1 {
        f(0..rows, &mut data[..rows * row_len]);
        return;
    }
    let shared = SharedMut::new(data);
    par.run(tasks, &|t| {
        let r = split_range(rows, tasks, t);
        // SAFETY: the tasks' row ranges are disjoint, so their element ranges are too.
        let chunk = unsafe { shared.slice(r.start * row_len..r.end * row_len) };
        f(r, chunk);
    });
}
