//! `cameras.jsonl`: one JSON line per finished frame.
//!
//! Crash safety: the file is only ever appended to, one complete line per `write` call, and
//! flushed to disk (`fdatasync`) before the next frame starts. A frame's line is appended after
//! its four `.npy` files are in place, so every line names a frame whose maps are complete; after
//! a crash at most the last line is cut short, and it has no final newline (readers skip it).
//! Rewriting the file per frame would make an endless stream quadratic.

use crate::error::{Error, Result};
use serde::Serialize;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

/// One line of `cameras.jsonl`.
#[derive(Debug, Clone, Serialize, serde::Deserialize, PartialEq)]
pub struct CameraLine {
    pub frame: u64,
    pub file: String,
    /// Translation xyz, quaternion xyzw, fov_h, fov_w (upstream's `pose_enc`).
    pub pose_enc: [f32; 9],
    /// Camera from world, OpenCV axes, 3x4.
    pub extrinsic: [[f32; 4]; 3],
    /// Pixels, 3x3.
    pub intrinsic: [[f32; 3]; 3],
}

pub struct CameraLog {
    path: PathBuf,
    file: File,
    line: Vec<u8>,
}

impl CameraLog {
    /// Creates (or truncates) the log.
    pub fn create(path: &Path) -> Result<Self> {
        let file = OpenOptions::new()
            .create(true)
            .write(true)
            .truncate(true)
            .open(path)
            .map_err(|e| Error::io("cannot create", path, e))?;
        Ok(CameraLog { path: path.to_path_buf(), file, line: Vec::with_capacity(1024) })
    }

    /// Appends one line and flushes it to disk.
    pub fn append(&mut self, c: &CameraLine) -> Result<()> {
        self.line.clear();
        serde_json::to_writer(&mut self.line, c).map_err(|e| Error::new(format!("cannot encode camera line: {e}")))?;
        self.line.push(b'\n');
        self.file
            .write_all(&self.line)
            .and_then(|_| self.file.sync_data())
            .map_err(|e| Error::io("cannot append to", &self.path, e))
    }
}

/// Reads the complete lines of a `cameras.jsonl` (a cut-short last line is skipped).
pub fn read(path: &Path) -> Result<Vec<CameraLine>> {
    let s = std::fs::read_to_string(path).map_err(|e| Error::io("cannot read", path, e))?;
    let mut out = Vec::new();
    let complete = match s.rfind('\n') {
        Some(i) => &s[..i + 1],
        None => "",
    };
    for (i, l) in complete.lines().enumerate() {
        out.push(serde_json::from_str(l).map_err(|e| Error::new(format!("{} line {}: {e}", path.display(), i + 1)))?);
    }
    Ok(out)
}
