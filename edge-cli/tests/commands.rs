//! `demo`, `info`, `convert`, `eval`: each runs and writes or prints what it says.

mod common;
use common::{ivggt, ivggt_p, scratch};
use ivggt_cli::output::{cameras, npy, ply};
use std::path::Path;

fn summary(out: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap()
}

#[test]
fn demo_writes_every_output_deterministically() {
    let d = scratch("demo");
    let (a, b) = (d.join("a"), d.join("b"));
    for out in [&a, &b] {
        let o = ivggt_p(&["demo".as_ref(), "--output".as_ref(), out.as_path()]);
        assert!(o.status.success(), "{}", common::stderr(&o));
        assert!(common::stderr(&o).contains("UNTRAINED"));
    }
    let cams = cameras::read(&a.join("cameras.jsonl")).unwrap();
    assert_eq!(cams.len(), 8);
    for (i, c) in cams.iter().enumerate() {
        assert_eq!(c.frame, i as u64);
        let all = c
            .pose_enc
            .iter()
            .chain(c.extrinsic.iter().flatten())
            .chain(c.intrinsic.iter().flatten());
        assert!(all.clone().all(|v| v.is_finite()), "frame {i}: {c:?}");
        let f = format!("{i:06}.npy");
        for (dir, shape) in [
            ("depth", vec![56, 84]),
            ("depth_conf", vec![56, 84]),
            ("points", vec![56, 84, 3]),
            ("points_conf", vec![56, 84]),
        ] {
            let (s, v) = npy::read_f32(&a.join(dir).join(&f)).unwrap();
            assert_eq!(s, shape);
            assert!(v.iter().all(|x| x.is_finite()), "{dir}/{f}");
            // Deterministic: the second run wrote the same bytes.
            assert_eq!(
                std::fs::read(a.join(dir).join(&f)).unwrap(),
                std::fs::read(b.join(dir).join(&f)).unwrap(),
                "{dir}/{f}"
            );
        }
    }
    let cloud = ply::read(&a.join("cloud.ply")).unwrap();
    assert!(!cloud.is_empty());
    let s = summary(&a);
    assert_eq!(s["status"], "complete");
    assert_eq!(s["frames"], 8);
    assert_eq!(s["arena"]["bound"], "stream_length");
    assert_eq!(s["final_layer_budgets"].as_array().unwrap().len(), 24);
    assert!(s["peak_rss_bytes"].as_u64().unwrap() > 0);
    assert!(
        s["latency"]["min_ms"].as_f64().unwrap() <= s["latency"]["median_ms"].as_f64().unwrap()
    );
}

/// Memory does not grow with the stream: with a budget smaller than the stream, the arena and
/// the cloud have the same size for 4 frames as for 24, and so (within allocator noise) does
/// the peak resident set.
#[test]
fn memory_does_not_grow_with_the_stream() {
    let d = scratch("bounded");
    let mut rss = Vec::new();
    for n in [4, 24] {
        let out = d.join(format!("n{n}"));
        let o = ivggt_p(&[
            "demo".as_ref(),
            "--output".as_ref(),
            out.as_path(),
            "--frames".as_ref(),
            n.to_string().as_ref(),
            "--budget".as_ref(),
            "1200".as_ref(),
            "--cloud-points".as_ref(),
            "3000".as_ref(),
        ]);
        assert!(o.status.success(), "{}", common::stderr(&o));
        let s = summary(&out);
        assert_eq!(s["frames"], n);
        assert_eq!(s["arena"]["bound"], "budget");
        assert!(s["cloud_points"].as_u64().unwrap() <= 3000);
        rss.push((
            s["arena"]["kv_bytes"].as_u64().unwrap(),
            s["peak_rss_bytes"].as_u64().unwrap(),
        ));
        assert!(ply::read(&out.join("cloud.ply")).unwrap().len() <= 3000);
    }
    assert_eq!(
        rss[0].0, rss[1].0,
        "KV arena size depends on the stream length"
    );
    assert!(
        rss[1].1 < rss[0].1 + (8 << 20),
        "peak RSS grew from {} to {} bytes",
        rss[0].1,
        rss[1].1
    );
}

#[test]
fn info_reports_config_parameters_and_arena() {
    let m = common::golden("tiny_model.safetensors");
    let o = ivggt_p(&[
        "info".as_ref(),
        m.as_path(),
        "--height".as_ref(),
        "56".as_ref(),
        "--width".as_ref(),
        "84".as_ref(),
        "--budget".as_ref(),
        "1680".as_ref(),
        "--kv".as_ref(),
        "f32".as_ref(),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let t = String::from_utf8_lossy(&o.stdout);
    let cfg = ivggt_core::ModelConfig::TINY;
    let opts = ivggt_core::model::StreamOptions {
        total_budget: 1680,
        kv_dtype: ivggt_core::kv::KvDtype::F32,
        ..ivggt_core::model::StreamOptions::DEFAULT
    };
    let threads = ivggt_cli::exec::executor(0).unwrap().threads();
    let z = ivggt_core::model::stream_sizes(&cfg, 56, 84, threads, &opts);
    for needle in [
        "\"embed_dim\": 32",
        "parameters: ",
        "F32",
        "KV arena:",
        &z.kv_arena_bytes.to_string(),
    ] {
        assert!(t.contains(needle), "info lacks `{needle}`:\n{t}");
    }
}

#[test]
fn info_without_a_model_file() {
    let o = ivggt(&["info", "--published", "--height", "392", "--width", "518"]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let t = String::from_utf8_lossy(&o.stdout);
    let z = ivggt_core::model::stream_sizes(
        &ivggt_core::ModelConfig::PUBLISHED,
        392,
        518,
        ivggt_cli::exec::executor(0).unwrap().threads(),
        &ivggt_core::model::StreamOptions::DEFAULT,
    );
    assert!(t.contains("\"embed_dim\": 1024") && t.contains(&z.kv_arena_bytes.to_string()), "{t}");
    let o = ivggt_p(&["info".as_ref(), "--config".as_ref(), common::golden("tiny_config.json").as_path()]);
    assert!(o.status.success() && String::from_utf8_lossy(&o.stdout).contains("\"embed_dim\": 32"));
    // Usage errors are clap's: exit status 2.
    assert_eq!(ivggt(&["info"]).status.code(), Some(2));
}

#[test]
fn convert_then_info() {
    let d = scratch("convert");
    // The int8 file, through the exact interface, then the f16 one used below.
    let int8 = d.join("tiny_int8.safetensors");
    let o = ivggt_p(&[
        "convert".as_ref(),
        "--input".as_ref(),
        common::golden("tiny_model.safetensors").as_path(),
        "--output".as_ref(),
        int8.as_path(),
        "--dtype".as_ref(),
        "int8".as_ref(),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert!(int8.is_file());
    let out = d.join("tiny_f16.safetensors");
    let o = ivggt_p(&[
        "convert".as_ref(),
        "--input".as_ref(),
        common::golden("tiny_model.pth").as_path(),
        "--output".as_ref(),
        out.as_path(),
        "--dtype".as_ref(),
        "f16".as_ref(),
        "--config".as_ref(),
        common::golden("tiny_config.json").as_path(),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let o = ivggt_p(&[
        "info".as_ref(),
        out.as_path(),
        "--height".as_ref(),
        "56".as_ref(),
        "--width".as_ref(),
        "84".as_ref(),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("F16"));
}

#[test]
fn help_lists_every_command() {
    let o = ivggt(&["--help"]);
    assert!(o.status.success());
    let t = String::from_utf8_lossy(&o.stdout);
    for c in ["run", "demo", "info", "convert", "eval"] {
        assert!(t.contains(c), "{t}");
    }
    assert!(ivggt(&["eval", "--help"]).status.success());
}

/// SIGINT stops after the frame in hand: exit 130, and cloud.ply, summary.json and the frames
/// done are all complete.
#[cfg(unix)]
#[test]
fn interrupt_finishes_cleanly() {
    let out = scratch("interrupt").join("out");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_ivggt"))
        .args(["demo", "--frames", "100000", "--output"])
        .arg(&out)
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Wait (by polling the output, not the clock) until two frames are done.
    let cams = out.join("cameras.jsonl");
    loop {
        let n = std::fs::read_to_string(&cams)
            .map(|s| s.lines().count())
            .unwrap_or(0);
        if n >= 2 {
            break;
        }
        assert!(child.try_wait().unwrap().is_none(), "demo ended early");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    // SAFETY: plain kill(2) on our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(130));
    let s = summary(&out);
    assert_eq!(s["status"], "interrupted");
    let n = cameras::read(&cams).unwrap().len();
    assert_eq!(s["frames"], n as u64);
    for i in 0..n {
        npy::read_f32(&out.join(format!("points/{i:06}.npy"))).unwrap();
    }
    ply::read(&out.join("cloud.ply")).unwrap();
}
