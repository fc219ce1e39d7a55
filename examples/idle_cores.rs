//! Where a core idles in a published-configuration frame, measured so that other load on the
//! machine does not matter: every task the kernels fan out is timed in its own thread's CPU
//! time, and so is the driver's serial work between fan-outs. A call whose tasks take
//! `t_1..t_k` costs `max t_i` of wall on an idle machine and keeps the other cores busy for
//! `sum t_i`; serial work costs its own length and idles every other core. Per stage this
//! prints that modelled wall against (work / threads) — their ratio is what wall / (CPU /
//! threads) would be on an otherwise idle box, without the pool's wake-up costs — and then the
//! fan-out call sites that idle cores the most (first frames of their stacks).
//!
//! `cargo run --release --example idle_cores -- [f32|bf16|int8 compute] [threads] [frames] [rayon|spin]`
//! (f32 weights for f32/bf16, int8 ones for int8, synthetic as in `published_frame`).

use ivggt_cli::demo::weights::SynthWeights;
use ivggt_cli::exec::{pool, spinning_pool};
use ivggt_core::kernels::dispatch::{Compute, ComputeContext};
use ivggt_core::kv::KvDtype;
use ivggt_core::model::packing::packed_weights_bytes;
use ivggt_core::model::{stream_sizes, FrameOutputs, Stream, StreamOptions, StreamVggt};
use ivggt_core::profile::{Clock, Profile, Stage};
use ivggt_core::weights::DType;
use ivggt_core::{ModelConfig, Parallel};
use ivggt_suite::Converted;
use std::cell::Cell;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

#[path = "../benches/support/cpu_time.rs"]
#[allow(dead_code)] // only `cpu_time` is used here
mod cpu_time;

/// This thread's CPU time in microseconds (the benches' clock: `cpu_time(1)` is the thread's).
fn thread_cpu_us() -> u64 {
    cpu_time::cpu_time(1).as_micros() as u64
}

thread_local! {
    static IN_TASK: Cell<bool> = const { Cell::new(false) };
}

#[derive(Default, Clone)]
struct Site {
    calls: u64,
    /// Sum over calls of the slowest task (µs).
    crit: u64,
    /// Sum over calls of all tasks (µs).
    work: u64,
    tasks: u64,
    stack: String,
}

/// A `Parallel` that times each task; also the `Clock` of the frame's profile, whose `now()`
/// packs modelled wall (high 32 bits) and work (low 32 bits), both in µs: the profile only
/// subtracts and adds marks, which keeps the two fields apart.
struct Audit<'p> {
    inner: &'p dyn Parallel,
    /// Main-thread CPU spent inside fan-outs (replaced by the tasks' own times).
    in_calls: AtomicU64,
    crit: AtomicU64,
    work: AtomicU64,
    sites: Mutex<HashMap<(usize, usize), Site>>,
    /// This thread's CPU time when the frame began.
    base: u64,
    /// Sum over calls of the latest task start after the call began (µs of monotonic time):
    /// the pool's wake-up cost, which the CPU times above do not see.
    late: AtomicU64,
    calls: AtomicU64,
    epoch: std::time::Instant,
}

impl Parallel for Audit<'_> {
    fn threads(&self) -> usize {
        self.inner.threads()
    }
    fn run(&self, tasks: usize, job: &(dyn Fn(usize) + Sync)) {
        if IN_TASK.with(|f| f.get()) {
            return self.inner.run(tasks, job);
        }
        let times: Vec<AtomicU64> = (0..tasks).map(|_| AtomicU64::new(0)).collect();
        let starts: Vec<AtomicU64> = (0..tasks).map(|_| AtomicU64::new(0)).collect();
        let start = thread_cpu_us();
        let t0 = self.epoch.elapsed().as_micros() as u64;
        self.inner.run(tasks, &|t| {
            starts[t].store(self.epoch.elapsed().as_micros() as u64, Ordering::Relaxed);
            let was = IN_TASK.with(|f| f.replace(true));
            let s = thread_cpu_us();
            job(t);
            times[t].store(thread_cpu_us() - s, Ordering::Relaxed);
            IN_TASK.with(|f| f.set(was));
        });
        let end = thread_cpu_us();
        let (crit, work) = times.iter().map(|t| t.load(Ordering::Relaxed)).fold((0, 0), |(m, s), t| (m.max(t), s + t));
        self.in_calls.fetch_add(end - start, Ordering::Relaxed);
        let late = starts.iter().map(|s| s.load(Ordering::Relaxed).saturating_sub(t0)).max().unwrap_or(0);
        self.late.fetch_add(late, Ordering::Relaxed);
        self.calls.fetch_add(1, Ordering::Relaxed);
        self.crit.fetch_add(crit, Ordering::Relaxed);
        self.work.fetch_add(work, Ordering::Relaxed);
        // The closure's vtable names its call site.
        let (_, vtable): (usize, usize) = unsafe { std::mem::transmute(job) };
        let mut sites = self.sites.lock().unwrap();
        let site = sites.entry((vtable, tasks)).or_default();
        if site.calls == 0 {
            let bt = std::backtrace::Backtrace::force_capture().to_string();
            site.stack = bt
                .lines()
                .filter(|l| l.trim_start().chars().next().is_some_and(|c| c.is_ascii_digit()))
                .filter(|l| !l.contains("idle_cores") && !l.contains("backtrace") && !l.contains("Parallel"))
                .take(3)
                .map(|l| l.split_once(": ").map_or(l, |x| x.1).trim().to_string())
                .collect::<Vec<_>>()
                .join(" < ");
        }
        site.calls += 1;
        site.crit += crit;
        site.work += work;
        site.tasks += tasks as u64;
    }
}

impl Audit<'_> {
    fn serial(&self) -> u64 {
        thread_cpu_us() - self.base - self.in_calls.load(Ordering::Relaxed)
    }
    fn wall(&self) -> u64 {
        self.serial() + self.crit.load(Ordering::Relaxed)
    }
    fn work_us(&self) -> u64 {
        self.serial() + self.work.load(Ordering::Relaxed)
    }
}

impl Clock for Audit<'_> {
    fn now(&self) -> u64 {
        (self.wall() << 32) | self.work_us()
    }
    fn ticks_per_second(&self) -> u64 {
        1_000_000
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let compute = match args.get(1).map(String::as_str).unwrap_or("bf16") {
        "f32" => Compute::F32,
        "int8" => Compute::Int8,
        _ => Compute::Bf16,
    };
    let threads: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(2);
    let frames: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(2);
    let cfg = ModelConfig::PUBLISHED;
    let (h, w) = (392, 518);
    let synth = SynthWeights::new(&cfg, 1);
    let conv;
    let model = if compute == Compute::Int8 {
        conv = Converted::new(&cfg, &&synth, DType::I8);
        StreamVggt::load(cfg, &&conv).unwrap()
    } else {
        StreamVggt::load(cfg, &&synth).unwrap()
    };
    let ctx = ComputeContext::new(ivggt_cli::cpu::detect());
    let mut region = vec![0u8; packed_weights_bytes(&cfg, compute)];
    let model = model.pack(compute, &ctx, &mut region).unwrap();
    let exec = if args.get(4).is_some_and(|s| s == "spin") { spinning_pool(threads) } else { pool(threads) }.unwrap();
    let opts = StreamOptions { max_frames: Some(frames as u64), kv_dtype: KvDtype::F16, ..StreamOptions::DEFAULT };
    let sizes = stream_sizes(&cfg, h, w, exec.threads(), &opts);
    let (mut ws, mut kv, mut cam) = (vec![0f32; sizes.workspace_f32], vec![0u8; sizes.kv_arena_bytes as usize], vec![0u8; sizes.camera_arena_bytes as usize]);
    let mut st = Stream::new(&cfg, h, w, &opts, &mut kv, &mut cam).unwrap();
    let n = h * w;
    let (mut d, mut dc, mut p, mut pc) = (vec![0f32; n], vec![0f32; n], vec![0f32; 3 * n], vec![0f32; n]);
    let img: Vec<f32> = (0..3 * n).map(|j| ((j * 31 % 255) as f32) / 255.0).collect();
    println!("published model, {} compute, {threads} threads, {frames} frames", compute.name());
    let t = threads as f64;
    exec.install(|| {
        for f in 0..frames {
            let audit = Audit { inner: &exec, in_calls: AtomicU64::new(0), crit: AtomicU64::new(0), work: AtomicU64::new(0), sites: Mutex::new(HashMap::new()), base: thread_cpu_us(), late: AtomicU64::new(0), calls: AtomicU64::new(0), epoch: std::time::Instant::now() };
            let mut prof = Profile::new(&audit);
            let out = FrameOutputs { depth: &mut d, depth_conf: &mut dc, points: &mut p, points_conf: &mut pc };
            model.forward_frame_profiled(&audit, &mut st, &img, &mut ws, out, &mut prof).unwrap();
            let (wall, work) = (audit.wall() as f64 / 1e3, audit.work_us() as f64 / 1e3);
            println!("frame {f}: modelled wall {wall:.0} ms, work {work:.0} ms, wall / (work / {threads}) = {:.3}", wall / (work / t));
            let mut line = Vec::new();
            for s in Stage::ALL {
                let v = prof.ticks(s);
                let (sw, sk) = ((v >> 32) as f64 / 1e3, (v & 0xffff_ffff) as f64 / 1e3);
                if sk > 0.0 {
                    line.push(format!("{} {sw:.0}/{sk:.0} ({:.2})", s.name(), sw / (sk / t)));
                }
            }
            println!("  {} fan-outs, latest task start {:.0} ms in all (wake-ups; load-dependent)", audit.calls.load(Ordering::Relaxed), audit.late.load(Ordering::Relaxed) as f64 / 1e3);
            println!("  stages (modelled wall / work ms, ratio): {}", line.join(", "));
            if f + 1 == frames {
                let sites = audit.sites.lock().unwrap();
                let mut v: Vec<&Site> = sites.values().collect();
                // Core-ms idled: the other cores wait for each call's slowest task.
                let idle = |s: &Site| t * s.crit as f64 - s.work as f64;
                v.sort_by(|a, b| idle(b).total_cmp(&idle(a)));
                let serial = audit.serial() as f64 / 1e3;
                println!("  serial (outside fan-outs) {serial:.0} ms: idles {:.0} core-ms", (t - 1.0) * serial);
                for s in v.iter().take(14) {
                    println!(
                        "  idles {:6.1} core-ms: {:5} calls, {:.2} tasks/call, crit {:.0} ms, work {:.0} ms: {}",
                        idle(s) / 1e3,
                        s.calls,
                        s.tasks as f64 / s.calls as f64,
                        s.crit as f64 / 1e3,
                        s.work as f64 / 1e3,
                        s.stack
                    );
                }
            }
        }
    });
}
