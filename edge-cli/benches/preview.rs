//! Cost of `--preview` per frame: composing input | depth | confidence and writing the PNG
//! atomically (fsync included), at the published model's 518x392 and the demo's 84x56.
//! Reported as this thread's CPU time per frame (`iter_custom`), which a busy shared machine
//! does not inflate the way wall time is; run with `cargo bench -p ivggt-cli --bench preview`.

use criterion::{criterion_group, criterion_main, Criterion};
use ivggt_cli::output::preview::{PreviewArgs, Previewer};
use std::time::Duration;

fn thread_cpu() -> Duration {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec through a valid pointer.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
    Duration::new(t.tv_sec as u64, t.tv_nsec as u32)
}

fn bench(c: &mut Criterion) {
    let out = std::env::temp_dir().join(format!("ivggt-bench-preview-{}", std::process::id()));
    for (h, w) in [(392usize, 518usize), (56, 84)] {
        let args = PreviewArgs {
            preview: true,
            preview_range: None,
        };
        let mut p = Previewer::new(&args, &out, h, w).unwrap().unwrap();
        // A smooth depth ramp with texture, an input with detail: PNG sizes like real frames'.
        let rgb: Vec<u8> = (0..3 * h * w).map(|i| ((i * 37) ^ (i / 7)) as u8).collect();
        let depth: Vec<f32> = (0..h * w)
            .map(|i| 1.0 + (i / w) as f32 / h as f32 + 0.05 * ((i % 13) as f32))
            .collect();
        let conf: Vec<f32> = (0..h * w)
            .map(|i| 1.0 + ((i * 7) % 101) as f32 / 10.0)
            .collect();
        c.bench_function(&format!("preview_cpu/{w}x{h}"), |b| {
            b.iter_custom(|iters| {
                let t0 = thread_cpu();
                for i in 0..iters {
                    p.write(i % 4, &rgb, &depth, &conf).unwrap();
                }
                thread_cpu() - t0
            })
        });
    }
    let _ = std::fs::remove_dir_all(&out);
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).measurement_time(Duration::from_secs(4));
    targets = bench
}
criterion_main!(benches);
