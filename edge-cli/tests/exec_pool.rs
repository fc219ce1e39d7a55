//! The spinning worker pool (`exec::spinning_pool`): every task index runs exactly once per call, on
//! more than one thread, across many back-to-back calls, calls after its workers fell asleep,
//! task counts above and below the thread count, nested calls, and a panicking task, which
//! reaches the caller only after every other task of the call has finished.

use ivggt_cli::exec::{spinning_pool as pool, SPIN};
use ivggt_core::Parallel;
use std::collections::HashSet;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

fn check_call(par: &dyn Parallel, tasks: usize) -> HashSet<std::thread::ThreadId> {
    let counts: Vec<AtomicUsize> = (0..tasks).map(|_| AtomicUsize::new(0)).collect();
    let ids = Mutex::new(HashSet::new());
    par.run(tasks, &|t| {
        counts[t].fetch_add(1, Ordering::Relaxed);
        ids.lock().unwrap().insert(std::thread::current().id());
        // Long enough that the other threads claim tasks too.
        std::thread::sleep(std::time::Duration::from_micros(200));
    });
    for (t, c) in counts.iter().enumerate() {
        assert_eq!(c.load(Ordering::Relaxed), 1, "{tasks} tasks: task {t} ran {} times", c.load(Ordering::Relaxed));
    }
    ids.into_inner().unwrap()
}

#[test]
fn every_task_runs_once_on_several_threads() {
    for threads in [2, 3] {
        let par = pool(threads).unwrap();
        assert_eq!(par.threads(), threads);
        let mut seen = HashSet::new();
        for round in 0..200 {
            let tasks = [threads, 1, 0, threads + 3, 2 * threads][round % 5];
            seen.extend(check_call(&par, tasks));
        }
        assert!(seen.len() > 1, "{threads} threads: every task ran on one thread");
        // After the workers have gone to sleep.
        std::thread::sleep(SPIN * 3);
        seen.clear();
        for _ in 0..5 {
            seen.extend(check_call(&par, threads));
        }
        assert!(seen.len() > 1, "{threads} threads: no worker woke for the calls after sleeping");
    }
}

#[test]
fn nested_calls_run_every_task() {
    let par = pool(2).unwrap();
    let total = AtomicUsize::new(0);
    par.run(4, &|_| {
        par.run(3, &|_| {
            total.fetch_add(1, Ordering::Relaxed);
        });
    });
    assert_eq!(total.load(Ordering::Relaxed), 12);
}

#[test]
fn a_panicking_task_reaches_the_caller_after_the_others_finish() {
    let par = pool(2).unwrap();
    let finished = AtomicUsize::new(0);
    for bad in [0, 3] {
        finished.store(0, Ordering::Relaxed);
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            par.run(4, &|t| {
                std::thread::sleep(std::time::Duration::from_millis(2));
                if t == bad {
                    panic!("task {t} fails");
                }
                finished.fetch_add(1, Ordering::Relaxed);
            })
        }));
        assert!(r.is_err(), "the panic of task {bad} was lost");
        assert_eq!(finished.load(Ordering::Relaxed), 3, "task {bad}: the call returned before the other tasks finished");
    }
    // The pool still works afterwards.
    check_call(&par, 5);
}
