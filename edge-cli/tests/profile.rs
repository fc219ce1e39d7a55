//! `--profile`: `summary.json` gets `"stages"` (every stage, in frame order, shares adding up
//! to one) and stdout a table; without the flag neither appears and the outputs are the same.
//! `--pool`: the worker pool changes no output byte.

mod common;
use common::{ivggt, scratch};
use std::path::Path;

fn summary(out: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap()
}

const STAGES: [&str; 11] = [
    "preprocessing",
    "dino",
    "frame_blocks",
    "global_blocks",
    "global_attention",
    "global_eviction",
    "camera_head",
    "depth_head",
    "point_head",
    "model_other",
    "writing_outputs",
];

#[test]
fn profile_adds_stages_to_the_summary_and_a_table() {
    let d = scratch("profile");
    let (on, off) = (d.join("on"), d.join("off"));
    let o = ivggt(&["demo", "--frames", "3", "--threads", "2", "--profile", "--output", on.to_str().unwrap()]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    for s in STAGES {
        assert!(stdout.lines().any(|l| l.starts_with(s)), "table lacks {s}:\n{stdout}");
    }
    let s = summary(&on);
    let st = &s["stages"];
    assert_eq!(st["frames"], 3);
    let rows = st["rows"].as_array().unwrap();
    let names: Vec<&str> = rows.iter().map(|r| r["stage"].as_str().unwrap()).collect();
    assert_eq!(names, STAGES);
    let share: f64 = rows.iter().map(|r| r["share"].as_f64().unwrap()).sum();
    assert!((share - 1.0).abs() < 1e-9, "shares add up to {share}");
    let total: f64 = rows.iter().map(|r| r["total_ms"].as_f64().unwrap()).sum();
    assert!((total - st["total_ms"].as_f64().unwrap()).abs() < 1e-6 * total.max(1.0));
    for r in rows {
        let (t, pf) = (r["total_ms"].as_f64().unwrap(), r["ms_per_frame"].as_f64().unwrap());
        assert!(t >= 0.0 && (pf * 3.0 - t).abs() <= 1e-9 * t.max(1.0), "{r}");
    }
    // The model's stages ran and were timed (each at least one clock tick of 1 ns).
    for r in &rows[1..9] {
        assert!(r["total_ms"].as_f64().unwrap() > 0.0, "{r}");
    }

    let o = ivggt(&["demo", "--frames", "3", "--threads", "2", "--output", off.to_str().unwrap()]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert!(summary(&off).get("stages").is_none());
    assert!(!String::from_utf8_lossy(&o.stdout).contains("global_attention"));
    for f in ["depth/000002.npy", "points/000002.npy", "cameras.jsonl"] {
        assert_eq!(std::fs::read(on.join(f)).unwrap(), std::fs::read(off.join(f)).unwrap(), "{f}");
    }
}

/// `--pool spin` runs the same arithmetic on other workers: the same bytes as rayon's; an unknown
/// pool is a usage error naming the choices.
#[test]
fn the_spinning_pool_writes_the_same_outputs_as_rayon() {
    let d = scratch("pool");
    let (spin, rayon) = (d.join("spin"), d.join("rayon"));
    for (pool, out) in [("spin", &spin), ("rayon", &rayon)] {
        let o = ivggt(&["demo", "--frames", "3", "--threads", "2", "--pool", pool, "--output", out.to_str().unwrap()]);
        assert!(o.status.success(), "{pool}: {}", common::stderr(&o));
    }
    for f in ["depth/000002.npy", "points/000002.npy", "cameras.jsonl"] {
        assert_eq!(std::fs::read(spin.join(f)).unwrap(), std::fs::read(rayon.join(f)).unwrap(), "{f}");
    }
    let o = ivggt(&["demo", "--frames", "1", "--pool", "fast", "--output", d.join("bad").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let e = common::stderr(&o);
    assert!(e.contains("invalid value 'fast' for '--pool <POOL>'") && e.contains("[possible values: rayon, spin]"), "{e}");
}
