//! The memory bound, asserted: no allocation per frame, arena occupancy within its computed
//! bound on every frame of a 10,000-frame stream, and the process's peak memory after 10,000
//! frames the same as after 100 — with f16 and with int8 KV storage.
//!
//! A plain `main` (no libtest harness): the allocation counter is process-wide, and libtest's
//! own threads (progress notes, output capture) would allocate behind the model's back.

use ivggt_core::kv::KvDtype;
use ivggt_core::model::{stream_sizes, FrameOutputs, Stream, StreamOptions, StreamVggt};
use ivggt_core::{ModelConfig, Parallel};
use ivggt_suite::{golden, Tensors};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

/// Counts every allocation the process makes.
struct Counting;
static ALLOCS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// A field of a `/proc/self` file in kB. Reading it allocates, so those allocations are taken
/// back out of the count.
fn proc_kb(file: &str, field: &str) -> u64 {
    let before = ALLOCS.load(Ordering::SeqCst);
    let s = std::fs::read_to_string(format!("/proc/self/{file}")).unwrap();
    let line = s.lines().find(|l| l.starts_with(field)).unwrap();
    let kb = line.split_whitespace().nth(1).unwrap().parse().unwrap();
    drop(s);
    ALLOCS.store(before, Ordering::SeqCst);
    kb
}

/// A deterministic synthetic frame: smooth gradients plus a moving pattern.
fn synthetic_frame(i: usize, h: usize, w: usize, img: &mut [f32]) {
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                let v = ((x * 7 + y * 3 + i * 5 + c * 11) % 97) as f32 / 96.0;
                let wave = 0.5 + 0.5 * ((x as f32 * 0.3 + i as f32 * 0.1).sin() * (y as f32 * 0.2).cos());
                img[(c * h + y) * w + x] = 0.5 * v + 0.5 * wave;
            }
        }
    }
}

/// (peak RSS, anonymous, file-backed) in kB. The anonymous and file figures come from
/// `smaps_rollup`, which walks the page tables (exact); the peak only exists as `VmHWM`,
/// which the kernel derives from batched counters.
fn memory() -> (u64, u64, u64) {
    (proc_kb("status", "VmHWM:"), proc_kb("smaps_rollup", "Anonymous:"), proc_kb("smaps_rollup", "Rss:") - proc_kb("smaps_rollup", "Anonymous:"))
}

struct Harness<'w> {
    model: StreamVggt<'w>,
    stream: Stream<'w>,
    ws: &'w mut [f32],
    maps: [Vec<f32>; 4],
    img: Vec<f32>,
    h: usize,
    w: usize,
}

impl Harness<'_> {
    fn frame(&mut self, i: usize, par: &dyn Parallel) {
        synthetic_frame(i, self.h, self.w, &mut self.img);
        let [d, dc, p, pc] = &mut self.maps;
        let out = FrameOutputs { depth: d, depth_conf: dc, points: p, points_conf: pc };
        self.model.forward_frame(par, &mut self.stream, &self.img, self.ws, out).unwrap();
    }
}

fn leak<T>(v: Vec<T>) -> &'static mut [T] {
    Box::leak(v.into_boxed_slice())
}

fn harness(weights: &'static Tensors, h: usize, w: usize, opts: StreamOptions, threads: usize) -> Harness<'static> {
    let cfg = ModelConfig::TINY;
    let sizes = stream_sizes(&cfg, h, w, threads, &opts);
    // Filled with non-zero bytes so every page is resident from the start (zeroed allocations
    // are mapped lazily and would join the RSS only when first written), as `ivggt run`'s
    // allocation does; NaN in the workspace would also expose any read before a write.
    let kv = leak(vec![0xA5u8; sizes.kv_arena_bytes as usize]);
    let cam = leak(vec![0xA5u8; sizes.camera_arena_bytes as usize]);
    let n = h * w;
    Harness {
        model: StreamVggt::load(cfg, &weights).unwrap(),
        stream: Stream::new(&cfg, h, w, &opts, kv, cam).unwrap(),
        ws: leak(vec![f32::NAN; sizes.workspace_f32]),
        maps: [vec![0.0; n], vec![0.0; n], vec![0.0; 3 * n], vec![0.0; n]],
        img: vec![0.0; 3 * n],
        h,
        w,
    }
}

fn weights() -> &'static Tensors {
    Box::leak(Box::new(Tensors::load(&golden("tiny_model.safetensors"))))
}

const OPTS: StreamOptions = StreamOptions { total_budget: 1000, camera_budget: 64, kv_dtype: KvDtype::F16, max_frames: None };

fn main() {
    frames_after_the_first_allocate_nothing_and_memory_stays_flat_for_10000_frames(KvDtype::F16);
    frames_after_the_first_allocate_nothing_and_memory_stays_flat_for_10000_frames(KvDtype::I8);
    println!("memory_bound: 2 passed, 0 failed");
}

fn frames_after_the_first_allocate_nothing_and_memory_stays_flat_for_10000_frames(kv_dtype: KvDtype) {
    let weights = weights();
    // 28x42 frames: 2x3 patches, 11 tokens a frame, so 10,000 frames run in seconds.
    let (h, w) = (28, 42);
    let par = ivggt_cli::exec::pool(2).unwrap();
    // The frame loop runs on a pool thread, as `ivggt run` does, so kernels split work
    // without injecting jobs from outside the pool.
    par.install(|| stream_10000_frames(weights, h, w, &par, StreamOptions { kv_dtype, ..OPTS }));
}

fn stream_10000_frames(weights: &'static Tensors, h: usize, w: usize, par: &ivggt_cli::exec::Executor, opts: StreamOptions) {
    let mut hs = harness(weights, h, w, opts, par.threads());
    let sizes = stream_sizes(&ModelConfig::TINY, h, w, par.threads(), &opts);
    let cfg = ModelConfig::TINY;
    hs.frame(0, par);
    let before = ALLOCS.load(Ordering::SeqCst);
    let (mut at_100, mut max_pages) = ((0, 0, 0), 0);
    for i in 1..10_000 {
        hs.frame(i, par);
        let (used, total) = hs.stream.kv_pages();
        max_pages = max_pages.max(used);
        assert!(used <= total, "frame {i}: {used} pages in use of {total}");
        // Every layer within its budget (or its anchor), and the total within the arena's tokens.
        let tokens = hs.stream.kv_tokens() as u64;
        assert!(tokens <= sizes.kv_capacity_tokens, "frame {i}: {tokens} tokens cached, capacity {}", sizes.kv_capacity_tokens);
        for (l, b) in hs.stream.budgets().iter().enumerate() {
            let len = hs.stream.cache_len(l) as u64;
            assert!(len <= (*b).max(sizes.frame_tokens as u64), "frame {i} layer {l}: {len} tokens, budget {b}");
        }
        for b in 0..cfg.camera_trunk_depth {
            assert!(hs.stream.camera_cache_len(b) as u64 <= opts.camera_budget, "frame {i}: camera cache over budget");
        }
        if i == 1 {
            assert_eq!(ALLOCS.load(Ordering::SeqCst), before, "the second frame allocated");
        }
        if i == 99 {
            // Once before the measurement that counts, so the reads' own heap use is settled.
            let _ = memory();
        }
        if i == 100 {
            at_100 = memory();
        }
    }
    let allocs = ALLOCS.load(Ordering::SeqCst) - before;
    assert_eq!(allocs, 0, "{allocs} allocations in 9,999 frames");
    let at_end = memory();
    println!("memory_bound ({:?} KV): at frame 100 peak/anon/file {at_100:?} kB, at frame 10,000 {at_end:?} kB", opts.kv_dtype);
    // The process's own memory (anonymous pages: arenas, workspace, heap, stacks) is flat but
    // for at most one stack page per worker thread that a rarely deeper call (e.g. the
    // selection's fallback) first touches late (measured: one 4 kB page). A leak of even one
    // byte a frame would exceed that over these 9,900 frames (and no allocation is made at
    // all, asserted above). The peak may also rise by the binary's code pages that rare
    // branches first touch late; those are file-backed, and the peak may grow by no more
    // than they and the stack page do, give or take the kernel's batched RSS counters behind
    // VmHWM (per-CPU batches of 64 pages at most: 256 kB a CPU).
    let threads = par.threads() as u64;
    assert!(at_end.1 <= at_100.1 + 4 * threads, "anonymous memory grew between frame 100 and frame 10,000: {at_100:?} -> {at_end:?}");
    let slack = 256 * std::thread::available_parallelism().map_or(2, |n| n.get()) as u64;
    assert!(
        at_end.0.saturating_sub(at_100.0) <= at_end.2.saturating_sub(at_100.2) + 4 * threads + slack,
        "peak memory grew by more than the code pages mapped since frame 100: {at_100:?} -> {at_end:?}"
    );
    assert!(max_pages > 0);
    assert_eq!(hs.stream.tightened(), 0, "the default arena had to tighten a budget");
}
