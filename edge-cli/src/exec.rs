//! The thread pool the core's kernels fan out through: rayon when the `parallel` feature is on,
//! the core's sequential executor otherwise.

use ivggt_core::Parallel;

/// A rayon pool of a fixed size implementing the core's [`Parallel`].
#[cfg(feature = "parallel")]
pub struct RayonExecutor {
    pool: rayon::ThreadPool,
}

#[cfg(feature = "parallel")]
impl RayonExecutor {
    /// A pool of `threads` workers (0 = one per core).
    pub fn new(threads: usize) -> Result<Self, String> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| format!("cannot start {threads} worker threads: {e}"))?;
        Ok(RayonExecutor { pool })
    }
}

#[cfg(feature = "parallel")]
impl Parallel for RayonExecutor {
    fn threads(&self) -> usize {
        self.pool.current_num_threads()
    }
    fn run(&self, tasks: usize, job: &(dyn Fn(usize) + Sync)) {
        if tasks <= 1 {
            (0..tasks).for_each(job);
            return;
        }
        // `join` keeps its jobs on the stack (a `scope` spawn boxes each one), so a frame
        // allocates nothing after start-up, whatever the thread count.
        self.pool.install(|| split(0..tasks, job));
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

/// The executor for `threads` workers: a rayon pool, or the sequential one for 1 thread (or
/// when built without the `parallel` feature).
pub fn executor(threads: usize) -> Result<Box<dyn Parallel>, String> {
    #[cfg(feature = "parallel")]
    if threads != 1 {
        return Ok(Box::new(RayonExecutor::new(threads)?));
    }
    let _ = threads;
    Ok(Box::new(ivggt_core::Sequential))
}
