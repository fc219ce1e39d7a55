//! Every kind of bad input: a message naming the culprit, a non-zero exit, no panic, and the
//! outputs already written still valid.

mod common;
use common::{assert_fails_with, ivggt_p, scratch};
use ivggt_cli::output::{cameras, npy};
use std::path::{Path, PathBuf};

fn model() -> PathBuf {
    common::golden("tiny_model.safetensors")
}

/// A folder with the first `n` golden 56x84 frames.
fn frames(test: &str, n: usize) -> PathBuf {
    let d = scratch(test).join("frames");
    std::fs::create_dir_all(&d).unwrap();
    for i in 0..n {
        let f = format!("{i:06}.png");
        std::fs::copy(common::golden("tiny_frames_56x84").join(&f), d.join(&f)).unwrap();
    }
    d
}

fn run(input: &Path, output: &Path, extra: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_ivggt"))
        .arg("run")
        .arg("--model")
        .arg(model())
        .arg("--input")
        .arg(input)
        .arg("--output")
        .arg(output)
        .args(["--width", "84"])
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn missing_model() {
    let d = frames("missing_model", 1);
    let out = d.parent().unwrap().join("out");
    let o = ivggt_p(&[
        "run".as_ref(),
        "--model".as_ref(),
        "/nonexistent/m.safetensors".as_ref(),
        "--input".as_ref(),
        &d,
        "--output".as_ref(),
        &out,
    ]);
    assert_fails_with(&o, &["model /nonexistent/m.safetensors: no such file"]);
    assert!(
        !out.exists(),
        "nothing is written before the inputs are checked"
    );
}

#[test]
fn model_is_a_folder() {
    let d = scratch("model_folder");
    let o = ivggt_p(&["info".as_ref(), &d]);
    assert_fails_with(
        &o,
        &["is a folder, not a model file", &d.display().to_string()],
    );
}

#[test]
fn truncated_model() {
    let d = scratch("truncated_model");
    let m = d.join("trunc.safetensors");
    let b = std::fs::read(model()).unwrap();
    std::fs::write(&m, &b[..b.len() / 2]).unwrap();
    let o = ivggt_p(&["info".as_ref(), &m]);
    assert_fails_with(&o, &[&m.display().to_string(), "data section has"]);
    std::fs::write(&m, &b[..5]).unwrap();
    assert_fails_with(
        &ivggt_p(&["info".as_ref(), &m]),
        &[&m.display().to_string()],
    );
}

#[test]
fn lying_model() {
    // A header whose shape does not match the bytes its offsets span.
    let d = scratch("lying_model");
    let m = d.join("lying.safetensors");
    let b = std::fs::read(model()).unwrap();
    let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&b[8..8 + n]).unwrap();
    let key = "\"aggregator.camera_token\":{\"dtype\":\"F32\",\"shape\":[1,2,1,32]";
    assert!(header.contains(key), "golden header layout changed");
    let lied = header.replace(
        key,
        "\"aggregator.camera_token\":{\"dtype\":\"F32\",\"shape\":[1,2,1,64]",
    );
    let mut out = b[..8].to_vec();
    out.extend_from_slice(lied.as_bytes());
    out.extend_from_slice(&b[8 + n..]);
    std::fs::write(&m, out).unwrap();
    let o = ivggt_p(&["info".as_ref(), &m]);
    assert_fails_with(&o, &[&m.display().to_string(), "aggregator.camera_token"]);
}

#[test]
fn not_a_model() {
    let d = scratch("not_a_model");
    let m = d.join("m.safetensors");
    std::fs::write(&m, b"hello, I am not a model file at all").unwrap();
    assert_fails_with(
        &ivggt_p(&["info".as_ref(), &m]),
        &[&m.display().to_string()],
    );
}

#[test]
fn image_that_does_not_decode_stops_before_writing() {
    let d = frames("bad_image", 3);
    std::fs::write(d.join("000001.png"), b"not a png").unwrap();
    let out = d.parent().unwrap().join("out");
    let o = run(&d, &out, &[]);
    assert_fails_with(&o, &["000001.png", "--skip-bad-frames"]);
}

#[test]
fn image_that_does_not_decode_is_skipped_on_request() {
    let d = frames("bad_image_skip", 3);
    std::fs::write(d.join("000001.png"), b"not a png").unwrap();
    let out = d.parent().unwrap().join("out");
    let o = run(&d, &out, &["--skip-bad-frames"]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert!(
        common::stderr(&o).contains("skipping frame") && common::stderr(&o).contains("000001.png")
    );
    let cams = cameras::read(&out.join("cameras.jsonl")).unwrap();
    assert_eq!(
        cams.iter().map(|c| c.file.as_str()).collect::<Vec<_>>(),
        ["000000.png", "000002.png"]
    );
    assert!(out.join("depth/000001.npy").exists() && !out.join("depth/000002.npy").exists());
}

/// A file whose header reads but whose body is cut: found mid-stream. The frames before it
/// stay valid, the summary says what happened.
#[test]
fn truncated_image_mid_stream_keeps_earlier_outputs_valid() {
    let d = frames("trunc_image", 4);
    let b = std::fs::read(d.join("000002.png")).unwrap();
    std::fs::write(d.join("000002.png"), &b[..b.len() / 2]).unwrap();
    let out = d.parent().unwrap().join("out");
    let o = run(&d, &out, &[]);
    assert_fails_with(&o, &["000002.png", "does not decode"]);
    let cams = cameras::read(&out.join("cameras.jsonl")).unwrap();
    assert_eq!(cams.len(), 2);
    for i in 0..2 {
        let (s, v) = npy::read_f32(&out.join(format!("points/{i:06}.npy"))).unwrap();
        assert_eq!(s, [56, 84, 3]);
        assert!(v.iter().all(|x| x.is_finite()));
    }
    assert!(!out.join("depth/000002.npy").exists());
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s["status"], "failed");
    assert_eq!(s["frames"], 2);
    assert!(s["error"].as_str().unwrap().contains("000002.png"));
    ivggt_cli::output::ply::read(&out.join("cloud.ply")).unwrap();
    // No temporary file is left behind.
    for dir in ["", "depth", "depth_conf", "points", "points_conf"] {
        for e in std::fs::read_dir(out.join(dir)).unwrap() {
            let n = e.unwrap().file_name().to_string_lossy().into_owned();
            assert!(!n.ends_with(".tmp"), "{dir}/{n}");
        }
    }
}

#[test]
fn frames_of_different_sizes_are_padded_as_upstream() {
    let d = frames("mixed_sizes", 2);
    std::fs::copy(
        common::golden("tiny_frames_98x98/000000.png"),
        d.join("000002.png"),
    )
    .unwrap();
    let out = d.parent().unwrap().join("out");
    let o = run(&d, &out, &[]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert!(
        common::stderr(&o).contains("different sizes"),
        "{}",
        common::stderr(&o)
    );
    for i in 0..3 {
        let (s, _) = npy::read_f32(&out.join(format!("depth/{i:06}.npy"))).unwrap();
        assert_eq!(s, [84, 84]);
    }
}

#[test]
fn empty_folder() {
    let d = scratch("empty").join("frames");
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(d.join("notes.txt"), b"x").unwrap();
    let out = d.parent().unwrap().join("out");
    assert_fails_with(
        &run(&d, &out, &[]),
        &["has no png or jpg files", &d.display().to_string()],
    );
    let missing = d.join("nope");
    assert_fails_with(&run(&missing, &out, &[]), &["does not exist", "nope"]);
}

#[test]
fn budget_too_small_for_the_anchor_frame() {
    let d = frames("small_budget", 2);
    let out = d.parent().unwrap().join("out");
    // 24 layers x 29 tokens of a 56x84 frame = 696.
    assert_fails_with(
        &run(&d, &out, &["--budget", "695"]),
        &["--budget 695", "anchor frame", "696"],
    );
    assert_fails_with(
        &run(&d, &out, &["--kv-memory", "1000"]),
        &["--kv-memory 1000", "anchor frame"],
    );
    assert!(!out.exists());
}

#[test]
fn budget_where_upstream_fails_keeps_running() {
    let d = frames("upstream_fails", 10);
    let out = d.parent().unwrap().join("out");
    let o = run(&d, &out, &["--budget", "960", "--kv", "f32"]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert_eq!(cameras::read(&out.join("cameras.jsonl")).unwrap().len(), 10);
}

#[test]
fn kv_memory_picks_a_budget_that_fits() {
    let d = frames("kv_memory", 3);
    let out = d.parent().unwrap().join("out");
    let o = run(&d, &out, &["--kv-memory", "2M"]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert!(s["arena"]["kv_bytes_for_budget"].as_u64().unwrap() <= 2_000_000);
    assert!(s["total_budget"].as_u64().unwrap() >= 696);
    assert_eq!(s["kv_memory_limit"], 2_000_000);
}

#[test]
fn output_folder_not_empty() {
    let d = frames("out_not_empty", 2);
    let out = d.parent().unwrap().join("out");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("precious.txt"), b"keep me").unwrap();
    assert_fails_with(
        &run(&d, &out, &[]),
        &["is not empty", "--force", &out.display().to_string()],
    );
    assert_eq!(std::fs::read_dir(&out).unwrap().count(), 1);
    // With --force: our files are written, the foreign file is left alone.
    let o = run(&d, &out, &["--force"]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert_eq!(std::fs::read(out.join("precious.txt")).unwrap(), b"keep me");
    assert_eq!(cameras::read(&out.join("cameras.jsonl")).unwrap().len(), 2);
    // And again over our own outputs.
    let o = run(&d, &out, &["--force", "--max-frames", "1"]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert_eq!(cameras::read(&out.join("cameras.jsonl")).unwrap().len(), 1);
    assert_eq!(std::fs::read(out.join("precious.txt")).unwrap(), b"keep me");
}

#[test]
fn bad_flags() {
    let d = frames("bad_flags", 1);
    let out = d.parent().unwrap().join("out");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_ivggt"))
        .arg("run")
        .arg("--model")
        .arg(model())
        .arg("--input")
        .arg(&d)
        .arg("--output")
        .arg(&out)
        .args(["--width", "85"])
        .output()
        .unwrap();
    assert_fails_with(&o, &["--width 85", "multiple of 14"]);
    assert!(!out.exists());
    let o = run(&d, &out, &["--budget", "1000", "--kv-memory", "1G"]);
    assert!(!o.status.success());
    assert_ne!(o.status.code(), Some(101));
}
