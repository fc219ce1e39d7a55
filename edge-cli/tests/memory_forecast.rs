//! The memory forecast against the measured peak: `ivggt run --arena full --prefault` on the
//! tiny model must peak (VmHWM) within 5% of the forecast it records in summary.json, which
//! must be the forecast `ivggt info` prints for the same stream; without `--prefault` the
//! arena's untouched pages stay out of the peak (so the test sees what prefaulting does). Also
//! the clear errors of `--prefault` on a box too small and of `--lock-memory`.

mod common;
use common::*;
use std::path::Path;

fn summary(out: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap()
}

/// The `bytes` figure of an `info` forecast line such as `  KV arena   123 bytes (..)`.
fn info_figure(info: &str, name: &str) -> u64 {
    let l = info.lines().find(|l| l.trim_start().starts_with(name)).unwrap_or_else(|| panic!("no `{name}` line in:\n{info}"));
    l[l.find(name).unwrap() + name.len()..].split_whitespace().next().unwrap().parse().unwrap()
}

fn run(out: &Path, kv: &str, prefault: bool) -> serde_json::Value {
    let (model, frames) = (golden("tiny_model.safetensors"), golden("tiny_frames_56x84"));
    let mut args: Vec<&str> = vec!["run", "--model", model.to_str().unwrap(), "--input", frames.to_str().unwrap(), "--output", out.to_str().unwrap()];
    args.extend(["--width", "84", "--budget", "1200000", "--kv", kv, "--arena", "full", "--threads", "2", "--no-progress-bar"]);
    if prefault {
        args.push("--prefault");
    }
    let o = ivggt(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    summary(out)
}

#[test]
fn forecast_matches_the_peak_rss_with_prefault() {
    let dir = scratch("forecast");
    for kv in ["int8", "f16"] {
        let s = run(&dir.join(kv), kv, true);
        let f = &s["memory_forecast"];
        let total = f["total"].as_u64().unwrap();
        let peak = s["peak_rss_bytes"].as_u64().expect("peak RSS (needs /proc)");
        let ratio = peak as f64 / total as f64;
        eprintln!("--kv {kv}: forecast {total} bytes, peak RSS {peak} bytes ({:+.2}%)", 100.0 * (ratio - 1.0));
        assert!((ratio - 1.0).abs() <= 0.05, "--kv {kv}: peak RSS {peak} is not within 5% of the forecast {total}");
        assert_eq!(s["prefaulted"], true);
        // The arena dominates neither too much nor too little for this to mean something: it is
        // the full budget's, not the 10 frames'.
        assert_eq!(s["arena"]["bound"], "budget");

        // `info` prints the same parts for the same stream.
        let model = golden("tiny_model.safetensors");
        let o = ivggt(&["info", model.to_str().unwrap(), "--height", "56", "--width", "84", "--budget", "1200000", "--kv", kv, "--threads", "2"]);
        assert!(o.status.success(), "{}", stderr(&o));
        let info = String::from_utf8_lossy(&o.stdout).into_owned();
        for (line, key) in [("weights (mapped)", "weights"), ("packed weights", "packed_weights"), ("KV arena ", "kv_arena"), ("camera arena ", "camera_arena"), ("workspace ", "workspace"), ("output buffers", "outputs")] {
            let got = info_figure(&info[info.find("memory forecast").unwrap()..], line);
            assert_eq!(got, f[key].as_u64().unwrap(), "--kv {kv}: info's `{line}` differs from run's forecast");
        }
    }
}

#[test]
fn without_prefault_the_untouched_arena_stays_out_of_the_peak() {
    let dir = scratch("no-prefault");
    let s = run(&dir.join("out"), "int8", false);
    let f = &s["memory_forecast"];
    let (total, arena) = (f["total"].as_u64().unwrap(), f["kv_arena"].as_u64().unwrap());
    let peak = s["peak_rss_bytes"].as_u64().unwrap();
    eprintln!("without --prefault: forecast {total}, of it KV arena {arena}, peak RSS {peak}");
    // 10 frames fill about 10 x 24 x 70 tokens of a 1.2 M-token arena.
    assert!(peak < total - arena / 2, "peak {peak}: the arena was touched without --prefault");
    assert_eq!(s["prefaulted"], false);
}

#[test]
fn prefault_refuses_a_stream_larger_than_the_box() {
    let dir = scratch("too-big");
    let (model, frames) = (golden("tiny_model.safetensors"), golden("tiny_frames_56x84"));
    let out = dir.join("out");
    // 5e10 tokens of the tiny model: a KV arena of about 4.8 TB.
    let o = ivggt(&[
        "run", "--model", model.to_str().unwrap(), "--input", frames.to_str().unwrap(), "--output", out.to_str().unwrap(),
        "--width", "84", "--budget", "50000000000", "--kv", "int8", "--arena", "full", "--prefault",
    ]);
    assert_fails_with(&o, &["--prefault: this stream needs", "lower --budget"]);
    assert!(!out.exists(), "the output folder was created before the memory was checked");
}

#[test]
fn lock_memory_needs_prefault_and_locks_or_says_why() {
    let dir = scratch("lock");
    let (model, frames) = (golden("tiny_model.safetensors"), golden("tiny_frames_56x84"));
    let out = dir.join("out");
    let base = ["run", "--model", model.to_str().unwrap(), "--input", frames.to_str().unwrap(), "--output", out.to_str().unwrap(), "--width", "84", "--max-frames", "2"];
    let o = ivggt(&[&base[..], &["--lock-memory"]].concat());
    assert!(!o.status.success() && stderr(&o).contains("--prefault"), "{}", stderr(&o));
    let o = ivggt(&[&base[..], &["--prefault", "--lock-memory"]].concat());
    if o.status.success() {
        assert_eq!(summary(&out)["prefaulted"], true);
    } else {
        // Without CAP_IPC_LOCK and with a small `ulimit -l`, mlock is refused: said clearly.
        assert_fails_with(&o, &["--lock-memory: cannot lock the", "ulimit -l"]);
    }
}

/// The headline plan: the published model with int8 weights and int8 KV at upstream's default
/// budget, 518x392, forecasts under 4 GiB (measured 3.95 GiB peak with f32 compute, 3.99 GiB with int8 compute: README), and its KV arena
/// is at most 0.55x the f16 one; with int8 compute (the default for an int8 file on a CPU with
/// int8 kernels) too: the packed weights replace the repacked layers' mapped pages.
#[test]
fn published_int8_weights_and_int8_kv_plan_under_4_gib() {
    let info = |kv: &str, compute: &str| {
        let o = ivggt(&["info", "--published", "--weights", "int8", "--kv", kv, "--budget", "1200000", "--height", "392", "--width", "518", "--threads", "2", "--compute", compute]);
        assert!(o.status.success(), "{}", stderr(&o));
        let t = String::from_utf8_lossy(&o.stdout).into_owned();
        t[t.find("memory forecast").expect("a forecast")..].to_string()
    };
    let forecast = |kv: &str| {
        let f = info(kv, "f32");
        (info_figure(&f, "KV arena "), info_figure(&f, "total"), info_figure(&f, "program (now)"))
    };
    let (arena8, total8, program) = forecast("int8");
    let int8_compute = info("int8", "int8");
    assert_eq!(info_figure(&int8_compute, "packed weights"), ivggt_core::model::packing::packed_weights_bytes(&ivggt_core::ModelConfig::PUBLISHED, ivggt_core::kernels::dispatch::Compute::Int8) as u64);
    let released = ivggt_core::model::packing::packed_source_bytes(&ivggt_core::ModelConfig::PUBLISHED, ivggt_core::kernels::dispatch::Compute::Int8, 1) as u64;
    assert_eq!(info_figure(&int8_compute, "weights (mapped)"), info_figure(&info("int8", "f32"), "weights (mapped)") - released);
    assert!(info_figure(&int8_compute, "total") < 4 << 30, "int8 compute: {int8_compute}");
    let (arena16, total16, _) = forecast("f16");
    assert_eq!(arena8, 2_618_788_988);
    assert!(arena8 * 100 <= arena16 * 55, "int8 arena {arena8} vs f16 {arena16}");
    assert!(total8 < 4 << 30, "forecast {total8} bytes (program {program})");
    assert!(total16 > 6 << 30, "f16 KV at this budget should not fit: {total16}");
}
