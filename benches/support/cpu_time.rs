//! What the GEMM benches share: CPU time on a shared machine (the calling thread's for 1
//! thread, the process's divided by the thread count otherwise: an estimate of uncontended wall
//! time) and seeded operands.

use std::time::Duration;

#[cfg(target_os = "linux")]
pub fn cpu_time(threads: usize) -> Duration {
    #[repr(C)]
    struct Timespec {
        sec: i64,
        nsec: i64,
    }
    extern "C" {
        fn clock_gettime(clock: i32, t: *mut Timespec) -> i32;
    }
    // CLOCK_PROCESS_CPUTIME_ID = 2, CLOCK_THREAD_CPUTIME_ID = 3.
    let clock = if threads == 1 { 3 } else { 2 };
    let mut t = Timespec { sec: 0, nsec: 0 };
    // SAFETY: clock_gettime writes one timespec through a valid pointer.
    unsafe { clock_gettime(clock, &mut t) };
    Duration::new(t.sec as u64, t.nsec as u32) / threads as u32
}

#[cfg(not(target_os = "linux"))]
pub fn cpu_time(_threads: usize) -> Duration {
    unimplemented!("IVGGT_BENCH_CPU needs Linux")
}

/// Times `call` for criterion: by [`cpu_time`] over `threads` when `use_cpu` (`IVGGT_BENCH_CPU`,
/// for a shared machine), else by criterion's own wall clock.
pub fn timed(b: &mut criterion::Bencher<'_>, use_cpu: bool, threads: usize, call: &mut dyn FnMut()) {
    if use_cpu {
        b.iter_custom(|iters| {
            let t0 = cpu_time(threads);
            for _ in 0..iters {
                call();
            }
            cpu_time(threads) - t0
        })
    } else {
        b.iter(&mut *call)
    }
}

/// `n` values in [-0.5, 0.5) from a seeded xorshift, the same on every run.
pub fn rand_vec(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        })
        .collect()
}
