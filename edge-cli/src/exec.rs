//! The thread pool the core's kernels fan out through: rayon when the `parallel` feature is on,
//! the core's sequential executor otherwise.
//!
//! Allocation-free in steady state: work is split with `rayon::join`, whose jobs live on the
//! stack, and the caller runs its whole frame loop inside [`Executor::install`], so no job is
//! ever injected into the pool from outside (each injection may allocate a queue block).

use ivggt_core::{Parallel, Sequential};

/// A fixed-size worker pool implementing the core's [`Parallel`].
pub enum Executor {
    Sequential(Sequential),
    #[cfg(feature = "parallel")]
    Rayon(rayon::ThreadPool),
}

impl Executor {
    /// Runs `f` on one of the pool's threads (on this thread when sequential); kernels called
    /// from inside then split work without touching the heap.
    pub fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        match self {
            Executor::Sequential(_) => f(),
            #[cfg(feature = "parallel")]
            Executor::Rayon(pool) => pool.install(f),
        }
    }
}

impl Parallel for Executor {
    fn threads(&self) -> usize {
        match self {
            Executor::Sequential(s) => s.threads(),
            #[cfg(feature = "parallel")]
            Executor::Rayon(pool) => pool.current_num_threads(),
        }
    }
    fn run(&self, tasks: usize, job: &(dyn Fn(usize) + Sync)) {
        match self {
            Executor::Sequential(s) => s.run(tasks, job),
            #[cfg(feature = "parallel")]
            Executor::Rayon(pool) => {
                if tasks <= 1 {
                    (0..tasks).for_each(job);
                } else if pool.current_thread_index().is_some() {
                    split(0..tasks, job);
                } else {
                    pool.install(|| split(0..tasks, job));
                }
            }
        }
    }
}

#[cfg(feature = "parallel")]
fn split(range: std::ops::Range<usize>, job: &(dyn Fn(usize) + Sync)) {
    if range.len() == 1 {
        job(range.start);
    } else {
        let mid = range.start + range.len() / 2;
        rayon::join(|| split(range.start..mid, job), || split(mid..range.end, job));
    }
}

/// [`pool`] behind the core's trait object.
pub fn executor(threads: usize) -> Result<Box<dyn Parallel>, String> {
    Ok(Box::new(pool(threads)?))
}

/// The executor for `threads` workers (0 = one per core): a rayon pool, or the sequential one
/// for 1 thread or when built without the `parallel` feature.
pub fn pool(threads: usize) -> Result<Executor, String> {
    #[cfg(feature = "parallel")]
    if threads != 1 {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| format!("cannot start {threads} worker threads: {e}"))?;
        return Ok(Executor::Rayon(pool));
    }
    let _ = threads;
    Ok(Executor::Sequential(Sequential))
}
