//! The thread pools the core's kernels fan out through: rayon (the default) or a pool of
//! spinning workers when the `parallel` feature is on, the core's sequential executor
//! otherwise.
//!
//! rayon is allocation-free in steady state: work is split with `rayon::join`, whose jobs live
//! on the stack, and the caller runs its whole frame loop inside [`Executor::install`], so no
//! job is ever injected into the pool from outside (each injection may allocate a queue block).
//!
//! The spinning pool ([`spinning_pool`]) is hand-rolled because rayon's idle workers sleep
//! within tens of µs (not tunable), and a frame makes ~2000 fan-outs tens of µs apart: each
//! may pay a wake-up of a halted vCPU. Its workers spin for [`SPIN`] after their last task
//! (pausing, then yielding the core, so an oversubscribed machine is not starved), the caller
//! runs tasks itself, and tasks are claimed from one counter. Also allocation-free per call.
//! Not the default: on this session's oversubscribed box (load 7-10) it could not be shown
//! faster (README "Measured speed").

use ivggt_core::{Parallel, Sequential};

/// A fixed-size worker pool implementing the core's [`Parallel`].
pub enum Executor {
    Sequential(Sequential),
    #[cfg(feature = "parallel")]
    Rayon(rayon::ThreadPool),
    #[cfg(feature = "parallel")]
    Spin(pool::SpinPool),
}

impl Executor {
    /// Runs `f` on one of the pool's threads (on this thread when sequential or spinning);
    /// kernels called from inside then split work without touching the heap.
    pub fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        match self {
            #[cfg(feature = "parallel")]
            Executor::Rayon(pool) => pool.install(f),
            _ => f(),
        }
    }
}

impl Parallel for Executor {
    fn threads(&self) -> usize {
        match self {
            Executor::Sequential(s) => s.threads(),
            #[cfg(feature = "parallel")]
            Executor::Rayon(pool) => pool.current_num_threads(),
            #[cfg(feature = "parallel")]
            Executor::Spin(p) => p.threads(),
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
            #[cfg(feature = "parallel")]
            Executor::Spin(p) => p.run(tasks, job),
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

/// How long an idle worker spins for the next call before it sleeps.
#[cfg(feature = "parallel")]
pub const SPIN: std::time::Duration = std::time::Duration::from_millis(2);

#[cfg(feature = "parallel")]
mod pool {
    use super::SPIN;
    use std::cell::UnsafeCell;
    use std::panic::{catch_unwind, AssertUnwindSafe};
    use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
    use std::sync::{Arc, Condvar, Mutex};
    use std::time::Instant;

    type Job = *const (dyn Fn(usize) + Sync);

    /// One call at a time: `claim` packs the call's number (high 32 bits) with the next task
    /// index (low 32), so a worker that saw an older call can never claim a task of a newer
    /// one; a successful claim also proves the call (and its job) is still alive, since the
    /// caller returns only when every task is done.
    struct Shared {
        claim: AtomicU64,
        tasks: AtomicUsize,
        done: AtomicUsize,
        /// Written by the caller before it publishes `claim`, read after a successful claim.
        job: UnsafeCell<Option<Job>>,
        /// The first panic of the call's tasks.
        panic: Mutex<Option<Box<dyn std::any::Any + Send>>>,
        sleepers: AtomicUsize,
        lock: Mutex<()>,
        wake: Condvar,
        stop: AtomicBool,
    }

    // SAFETY: `job` is written only by the caller while no task of any call is claimable (the
    // previous call has finished), and read only by a thread holding a claim of the current
    // call (see `Shared`); everything else is atomic or locked.
    unsafe impl Sync for Shared {}
    unsafe impl Send for Shared {}

    impl Shared {
        /// Claims and runs tasks of call `epoch` until none is left.
        fn work(&self, epoch: u64) {
            let mut v = self.claim.load(Ordering::Acquire);
            loop {
                let tasks = self.tasks.load(Ordering::Relaxed) as u64;
                if v >> 32 != epoch || (v & 0xffff_ffff) >= tasks {
                    return;
                }
                match self.claim.compare_exchange_weak(v, v + 1, Ordering::Acquire, Ordering::Acquire) {
                    Ok(_) => {
                        // SAFETY: the claim holds call `epoch` open, so its job is alive and
                        // is the one stored before the call was published.
                        let job = unsafe { (*self.job.get()).expect("a published call has a job") };
                        let t = (v & 0xffff_ffff) as usize;
                        // A panic is held for the caller, which must not return (and free the job)
                        // before every task has finished.
                        if let Err(p) = catch_unwind(AssertUnwindSafe(|| unsafe { (*job)(t) })) {
                            self.panic.lock().unwrap_or_else(|e| e.into_inner()).get_or_insert(p);
                        }
                        self.done.fetch_add(1, Ordering::Release);
                        v = self.claim.load(Ordering::Acquire);
                    }
                    Err(now) => v = now,
                }
            }
        }
    }

    /// `threads - 1` spinning workers; the calling thread is the last worker of each call.
    pub struct SpinPool {
        shared: Arc<Shared>,
        threads: usize,
        /// Set while a call is in flight: a call made meanwhile (nested, or from another thread)
        /// runs its tasks in order on its own thread.
        busy: AtomicBool,
        workers: Vec<std::thread::JoinHandle<()>>,
    }

    impl SpinPool {
        pub fn new(threads: usize) -> Result<SpinPool, String> {
            let shared = Arc::new(Shared {
                claim: AtomicU64::new(0),
                tasks: AtomicUsize::new(0),
                done: AtomicUsize::new(0),
                job: UnsafeCell::new(None),
                panic: Mutex::new(None),
                sleepers: AtomicUsize::new(0),
                lock: Mutex::new(()),
                wake: Condvar::new(),
                stop: AtomicBool::new(false),
            });
            let mut workers = Vec::with_capacity(threads.saturating_sub(1));
            for i in 1..threads {
                let s = Arc::clone(&shared);
                let w = std::thread::Builder::new()
                    .name(format!("ivggt-worker-{i}"))
                    .spawn(move || worker(&s))
                    .map_err(|e| format!("cannot start {threads} worker threads: {e}"))?;
                workers.push(w);
            }
            Ok(SpinPool { shared, threads, busy: AtomicBool::new(false), workers })
        }

        pub fn threads(&self) -> usize {
            self.threads
        }

        pub fn run(&self, tasks: usize, job: &(dyn Fn(usize) + Sync)) {
            if tasks <= 1 || self.threads == 1 || self.busy.swap(true, Ordering::Acquire) {
                (0..tasks).for_each(job);
                return;
            }
            let s = &*self.shared;
            let epoch = (s.claim.load(Ordering::Relaxed) >> 32) + 1;
            // SAFETY: no task is claimable (the last call finished; `busy` keeps others out),
            // so no thread reads `job` now. The lifetime is erased only for the length of this
            // call: it returns after every task is done, and no claim can succeed afterwards.
            unsafe { *s.job.get() = Some(std::mem::transmute::<&(dyn Fn(usize) + Sync), Job>(job)) };
            s.tasks.store(tasks, Ordering::Relaxed);
            s.done.store(0, Ordering::Relaxed);
            s.claim.store(epoch << 32, Ordering::SeqCst);
            if s.sleepers.load(Ordering::SeqCst) > 0 {
                let _g = s.lock.lock().unwrap_or_else(|e| e.into_inner());
                s.wake.notify_all();
            }
            s.work(epoch);
            let mut spins = 0u32;
            while s.done.load(Ordering::Acquire) < tasks {
                backoff(&mut spins);
            }
            let panic = s.panic.lock().unwrap_or_else(|e| e.into_inner()).take();
            self.busy.store(false, Ordering::Release);
            if let Some(p) = panic {
                std::panic::resume_unwind(p);
            }
        }
    }

    /// One round of waiting: a pause for the first rounds, then a `sched_yield`, which returns
    /// at once on an idle core but hands the core over when the machine is oversubscribed
    /// (pure spinning there starved the very thread being waited for: 1.5x the wall time).
    fn backoff(spins: &mut u32) {
        *spins = spins.wrapping_add(1);
        if *spins < 64 {
            std::hint::spin_loop();
        } else {
            std::thread::yield_now();
        }
    }

    fn worker(s: &Shared) {
        let mut seen = 0u64;
        loop {
            let mut idle_since = Instant::now();
            let mut spins = 0u32;
            loop {
                let epoch = s.claim.load(Ordering::Acquire) >> 32;
                if epoch != seen {
                    seen = epoch;
                    s.work(epoch);
                    idle_since = Instant::now();
                    spins = 0;
                    continue;
                }
                if s.stop.load(Ordering::Relaxed) {
                    return;
                }
                backoff(&mut spins);
                // The clock is read every 64 rounds only.
                if spins.is_multiple_of(64) && idle_since.elapsed() > SPIN {
                    break;
                }
            }
            let mut g = s.lock.lock().unwrap_or_else(|e| e.into_inner());
            s.sleepers.fetch_add(1, Ordering::SeqCst);
            while s.claim.load(Ordering::SeqCst) >> 32 == seen && !s.stop.load(Ordering::SeqCst) {
                g = s.wake.wait(g).unwrap_or_else(|e| e.into_inner());
            }
            s.sleepers.fetch_sub(1, Ordering::SeqCst);
            drop(g);
        }
    }

    impl Drop for SpinPool {
        fn drop(&mut self) {
            {
                let _g = self.shared.lock.lock().unwrap_or_else(|e| e.into_inner());
                self.shared.stop.store(true, Ordering::SeqCst);
                self.shared.wake.notify_all();
            }
            for w in self.workers.drain(..) {
                let _ = w.join();
            }
        }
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

/// Like [`pool`], with the spinning workers instead of rayon's.
pub fn spinning_pool(threads: usize) -> Result<Executor, String> {
    #[cfg(feature = "parallel")]
    if threads != 1 {
        let n = if threads == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { threads };
        if n > 1 {
            return Ok(Executor::Spin(pool::SpinPool::new(n)?));
        }
    }
    let _ = threads;
    Ok(Executor::Sequential(Sequential))
}
