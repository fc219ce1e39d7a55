//! A `Parallel` whose every task runs on an OS thread of its own, for kernel tests: per-thread
//! state (the AMX tile configuration) is then exercised as the real pool exercises it.

use ivggt_core::Parallel;

/// Runs `tasks` tasks, each on its own scoped OS thread; reports `.0` threads.
pub struct OsThreads(pub usize);

impl Parallel for OsThreads {
    fn threads(&self) -> usize {
        self.0
    }
    fn run(&self, tasks: usize, job: &(dyn Fn(usize) + Sync)) {
        std::thread::scope(|s| {
            for t in 0..tasks {
                s.spawn(move || job(t));
            }
        });
    }
}
