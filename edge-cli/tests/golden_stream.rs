//! End to end: `ivggt run` with the tiny model on the golden frames, every written file
//! compared with upstream's reference stream (|ours - ref| <= 1e-3 (1 + |ref|)).

mod common;
use ivggt_cli::output::{cameras, npy};
use std::path::Path;

fn close_tol(what: &str, ours: &[f32], theirs: &[f32], rel: f32) {
    assert_eq!(ours.len(), theirs.len(), "{what}: length");
    let mut worst = (0.0f32, 0usize);
    for (i, (a, b)) in ours.iter().zip(theirs).enumerate() {
        let tol = rel * (1.0 + b.abs());
        let d = (a - b).abs();
        assert!(
            d.is_finite() || (a == b),
            "{what}[{i}]: ours {a}, reference {b}"
        );
        if d / tol > worst.0 {
            worst = (d / tol, i);
        }
    }
    let i = worst.1;
    assert!(
        worst.0 <= 1.0,
        "{what}[{i}]: ours {}, reference {} (|d| = {:.3} x tolerance)",
        ours[i],
        theirs[i],
        worst.0
    );
}

fn check_stream(frames_dir: &str, reference: &str, width: usize, budget: u64) {
    check_stream_with(
        "tiny_model.safetensors",
        frames_dir,
        reference,
        width,
        budget,
    )
}

fn check_stream_with(model: &str, frames_dir: &str, reference: &str, width: usize, budget: u64) {
    check_stream_kv(model, frames_dir, reference, width, budget, "f32", 1e-3)
}

fn check_stream_kv(
    model: &str,
    frames_dir: &str,
    reference: &str,
    width: usize,
    budget: u64,
    kv: &str,
    rel: f32,
) {
    let gold = common::golden(reference);
    let out = common::scratch(&format!("{reference}-{budget}-{model}-{kv}"));
    let o = common::ivggt_p(&[
        "run".as_ref(),
        "--model".as_ref(),
        common::golden(model).as_path(),
        "--input".as_ref(),
        common::golden(frames_dir).as_path(),
        "--output".as_ref(),
        out.as_path(),
        "--width".as_ref(),
        width.to_string().as_ref(),
        "--kv".as_ref(),
        kv.as_ref(),
        // The f32 model is what upstream's reference is compared with at this tolerance.
        "--compute".as_ref(),
        "f32".as_ref(),
        "--budget".as_ref(),
        budget.to_string().as_ref(),
        "--config".as_ref(),
        common::golden("tiny_config.json").as_path(),
    ]);
    assert!(
        o.status.success(),
        "ivggt run failed:\n{}",
        common::stderr(&o)
    );

    let (shape, depth) = common::tensor_f32(&gold, "depth");
    let (s, h, w) = (shape[0], shape[1], shape[2]);
    let (_, depth_conf) = common::tensor_f32(&gold, "depth_conf");
    let (_, points) = common::tensor_f32(&gold, "world_points");
    let (_, points_conf) = common::tensor_f32(&gold, "world_points_conf");
    let (_, pose) = common::tensor_f32(&gold, "pose_enc");
    let (_, extr) = common::tensor_f32(&gold, "extrinsic");
    let (_, intr) = common::tensor_f32(&gold, "intrinsic");
    for i in 0..s {
        let f = format!("{i:06}.npy");
        for (dir, want, shape) in [
            ("depth", &depth, vec![h, w]),
            ("depth_conf", &depth_conf, vec![h, w]),
            ("points", &points, vec![h, w, 3]),
            ("points_conf", &points_conf, vec![h, w]),
        ] {
            let (sh, v) = npy::read_f32(&out.join(dir).join(&f)).unwrap();
            assert_eq!(sh, shape, "{dir}/{f}");
            let k: usize = shape.iter().product();
            close_tol(
                &format!("{reference}-{budget} {dir}/{f}"),
                &v,
                &want[i * k..(i + 1) * k],
                rel,
            );
        }
    }
    let cams = cameras::read(&out.join("cameras.jsonl")).unwrap();
    assert_eq!(cams.len(), s);
    for (i, c) in cams.iter().enumerate() {
        assert_eq!(c.frame, i as u64);
        assert_eq!(c.file, format!("{i:06}.png"));
        close_tol(
            &format!("{reference} pose_enc {i}"),
            &c.pose_enc,
            &pose[i * 9..(i + 1) * 9],
            rel,
        );
        let e: Vec<f32> = c.extrinsic.iter().flatten().copied().collect();
        close_tol(
            &format!("{reference} extrinsic {i}"),
            &e,
            &extr[i * 12..(i + 1) * 12],
            rel,
        );
        let k: Vec<f32> = c.intrinsic.iter().flatten().copied().collect();
        close_tol(
            &format!("{reference} intrinsic {i}"),
            &k,
            &intr[i * 9..(i + 1) * 9],
            rel,
        );
    }
    // The memory the reference ended with: per-layer budgets and cache lengths of the last frame.
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["status"], "complete");
    assert_eq!(summary["frames"], s as u64);
    let (bshape, budgets) = common::tensor_f32(&gold, "budgets");
    let (_, cache_len) = common::tensor_f32(&gold, "cache_len");
    let layers = bshape[1];
    let last = |v: &[f32]| -> Vec<u64> {
        v[(s - 1) * layers..s * layers]
            .iter()
            .map(|&x| x as u64)
            .collect()
    };
    let ours_b: Vec<u64> = summary["final_layer_budgets"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    let ours_c: Vec<u64> = summary["final_cache_len"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_eq!(ours_b, last(&budgets), "final layer budgets");
    assert_eq!(ours_c, last(&cache_len), "final cache lengths");
    // A short stream with a huge budget allocates for the stream, not for the budget.
    if budget >= 1_000_000_000 {
        assert_eq!(summary["arena"]["bound"], "stream_length");
        assert!(summary["arena"]["kv_bytes"].as_u64().unwrap() < 50_000_000);
    }
    check_cloud(&out);
    std::fs::remove_dir_all(&out).unwrap();
}

fn check_cloud(out: &Path) {
    let pts = ivggt_cli::output::ply::read(&out.join("cloud.ply")).unwrap();
    assert!(!pts.is_empty());
    assert!(pts.iter().all(|(p, _)| p.iter().all(|v| v.is_finite())));
}

#[test]
fn tiny_stream_full() {
    check_stream(
        "tiny_frames_56x84",
        "tiny_stream_full.safetensors",
        84,
        1_000_000_000,
    );
}

/// The same stream from the upstream-style `.pth` checkpoint (torch zip pickle).
#[test]
fn tiny_stream_full_from_pth() {
    check_stream_with(
        "tiny_model.pth",
        "tiny_frames_56x84",
        "tiny_stream_full.safetensors",
        84,
        1_000_000_000,
    );
}

/// The default f16 KV cache on the no-eviction stream, at a 1e-2 relative tolerance (f16 keeps
/// 11 significant bits).
#[test]
fn tiny_stream_full_f16_kv() {
    check_stream_kv(
        "tiny_model.safetensors",
        "tiny_frames_56x84",
        "tiny_stream_full.safetensors",
        84,
        1_000_000_000,
        "f16",
        1e-2,
    );
}

#[test]
fn tiny_stream_evict() {
    check_stream(
        "tiny_frames_56x84",
        "tiny_stream_evict.safetensors",
        84,
        1680,
    );
}

#[test]
fn tiny_stream_evict_tight() {
    check_stream(
        "tiny_frames_56x84",
        "tiny_stream_evict_tight.safetensors",
        84,
        1440,
    );
}

#[test]
fn tiny_stream_98x98() {
    check_stream(
        "tiny_frames_98x98",
        "tiny_stream_98x98.safetensors",
        98,
        1_000_000_000,
    );
}

#[test]
fn tiny_stream_126x154() {
    check_stream(
        "tiny_frames_126x154",
        "tiny_stream_126x154.safetensors",
        154,
        1_000_000_000,
    );
}

#[test]
fn budgets_in_metadata_are_the_ones_tested() {
    for (f, b) in [
        ("tiny_stream_full.safetensors", 1e9),
        ("tiny_stream_evict.safetensors", 1680.0),
        ("tiny_stream_evict_tight.safetensors", 1440.0),
    ] {
        let m = common::metadata(&common::golden(f));
        let v: f64 = m
            .get("total_budget")
            .unwrap_or_else(|| panic!("{f}: {m:?}"))
            .parse()
            .unwrap();
        assert_eq!(v, b, "{f}");
    }
}

/// The real photos through the tiny model: shapes and finiteness of every output.
#[test]
fn building_photos_with_tiny_model() {
    let out = common::scratch("building");
    let o = common::ivggt_p(&[
        "run".as_ref(),
        "--model".as_ref(),
        common::golden("tiny_model.safetensors").as_path(),
        "--input".as_ref(),
        common::data("images/building").as_path(),
        "--output".as_ref(),
        out.as_path(),
        // 252 rather than the default 518 to keep the test short on a shared 2-core machine;
        // 384 * 252 / 512 / 14 = 13.5 exactly, which Python's round() takes to 14 (196 rows).
        "--width".as_ref(),
        "252".as_ref(),
        "--max-frames".as_ref(),
        "3".as_ref(),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    // SOURCE.md is not an image: it is noted and ignored.
    assert!(
        common::stderr(&o).contains("SOURCE.md"),
        "{}",
        common::stderr(&o)
    );
    let cams = cameras::read(&out.join("cameras.jsonl")).unwrap();
    assert_eq!(
        cams.iter().map(|c| c.file.as_str()).collect::<Vec<_>>(),
        ["0.jpg", "1.jpg", "2.jpg"]
    );
    for c in &cams {
        assert!(
            c.pose_enc
                .iter()
                .chain(c.extrinsic.iter().flatten())
                .all(|v| v.is_finite()),
            "{c:?}"
        );
        // The untrained-for-photos tiny model can predict a zero field of view (upstream's ReLU):
        // its focal length is then infinite, written as null. Otherwise finite.
        let (fy, fx) = (c.intrinsic[1][1], c.intrinsic[0][0]);
        assert!(fy.is_finite() || c.pose_enc[7] == 0.0, "{c:?}");
        assert!(fx.is_finite() || c.pose_enc[8] == 0.0, "{c:?}");
    }
    for i in 0..3 {
        let f = format!("{i:06}.npy");
        for (dir, shape) in [
            ("depth", vec![196, 252]),
            ("depth_conf", vec![196, 252]),
            ("points", vec![196, 252, 3]),
            ("points_conf", vec![196, 252]),
        ] {
            let (sh, v) = npy::read_f32(&out.join(dir).join(&f)).unwrap();
            assert_eq!(sh, shape, "{dir}/{f}");
            assert!(
                v.iter().all(|x| x.is_finite()),
                "{dir}/{f} has non-finite values"
            );
        }
    }
    assert!(!out.join("depth/000003.npy").exists());
    check_cloud(&out);
    std::fs::remove_dir_all(&out).unwrap();
}
