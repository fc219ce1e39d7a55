//! Helpers shared by the process-level tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The test data: `tests/data` of the workspace (override with IVGGT_SHARED, same layout).
pub fn shared() -> PathBuf {
    match std::env::var_os("IVGGT_SHARED") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/data")),
    }
}

/// A test-data file or folder; a missing one fails the test by name (never a silent skip).
pub fn data(rel: &str) -> PathBuf {
    let p = shared().join(rel);
    assert!(p.exists(), "test data missing: {} (tests/data/README.md lists every file)", p.display());
    p
}

pub fn golden(name: &str) -> PathBuf {
    data(&format!("golden/{name}"))
}

/// A fresh scratch folder for one test.
pub fn scratch(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ivggt-cli-test-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

pub fn ivggt(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_ivggt"))
        .args(args)
        .output()
        .expect("cannot start ivggt")
}

pub fn ivggt_p(args: &[&Path]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_ivggt"))
        .args(args)
        .output()
        .expect("cannot start ivggt")
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Asserts a failed run with `ivggt: error:` and every one of `needles` in its stderr, and no panic.
pub fn assert_fails_with(o: &Output, needles: &[&str]) {
    let e = stderr(o);
    assert!(
        !o.status.success(),
        "expected failure, got success; stderr:\n{e}"
    );
    assert_ne!(o.status.code(), Some(101), "panicked:\n{e}");
    assert!(!e.contains("panicked"), "panicked:\n{e}");
    assert!(e.contains("ivggt: error:"), "no `ivggt: error:` line:\n{e}");
    for n in needles {
        assert!(e.contains(n), "stderr lacks `{n}`:\n{e}");
    }
}

/// A tensor of a safetensors file as f32 (F32 or U8 stored), with its shape.
pub fn tensor_f32(file: &Path, name: &str) -> (Vec<usize>, Vec<f32>) {
    let bytes = std::fs::read(file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let t = st
        .tensor(name)
        .unwrap_or_else(|e| panic!("{name} in {}: {e}", file.display()));
    let v = match t.dtype() {
        safetensors::Dtype::F32 => t
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        safetensors::Dtype::U8 => t.data().iter().map(|&b| b as f32).collect(),
        safetensors::Dtype::I64 => t
            .data()
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f32)
            .collect(),
        d => panic!("{name}: dtype {d:?}"),
    };
    (t.shape().to_vec(), v)
}

pub fn metadata(file: &Path) -> std::collections::HashMap<String, String> {
    let bytes = std::fs::read(file).unwrap();
    let (_, m) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    m.metadata().clone().unwrap_or_default()
}
