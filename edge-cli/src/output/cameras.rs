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

/// One line of `cameras.jsonl`. JSON has no infinity: a non-finite value (a zero field of view
/// gives an infinite focal length) is written as `null`.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct CameraLine {
    pub frame: u64,
    pub file: String,
    /// The frame's source timestamp: seconds (a video's presentation time), or for sources
    /// without a clock (folders) the file's name.
    pub timestamp: Timestamp,
    /// Translation xyz, quaternion xyzw, fov_h, fov_w (upstream's `pose_enc`).
    pub pose_enc: [f32; 9],
    /// Camera from world, OpenCV axes, 3x4.
    pub extrinsic: [[f32; 4]; 3],
    /// Pixels, 3x3.
    pub intrinsic: [[f32; 3]; 3],
}

/// A frame's source timestamp in `cameras.jsonl`: a number (seconds) or a string (a name).
#[derive(Debug, Clone, Serialize, PartialEq)]
#[serde(untagged)]
pub enum Timestamp {
    Seconds(f64),
    Name(String),
}

impl Timestamp {
    /// The source's clock when it has one, else the frame's name.
    pub fn of(seconds: Option<f64>, name: &str) -> Self {
        match seconds {
            Some(s) => Timestamp::Seconds(s),
            None => Timestamp::Name(name.to_string()),
        }
    }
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
        Ok(CameraLog {
            path: path.to_path_buf(),
            file,
            line: Vec::with_capacity(1024),
        })
    }

    /// Appends one line and flushes it to disk.
    pub fn append(&mut self, c: &CameraLine) -> Result<()> {
        self.line.clear();
        serde_json::to_writer(&mut self.line, c)
            .map_err(|e| Error::new(format!("cannot encode camera line: {e}")))?;
        self.line.push(b'\n');
        self.file
            .write_all(&self.line)
            .and_then(|_| self.file.sync_data())
            .map_err(|e| Error::io("cannot append to", &self.path, e))
    }
}

/// Reads the complete lines of a `cameras.jsonl` (a cut-short last line is skipped; `null`
/// values read as NaN).
pub fn read(path: &Path) -> Result<Vec<CameraLine>> {
    let s = std::fs::read_to_string(path).map_err(|e| Error::io("cannot read", path, e))?;
    let complete = match s.rfind('\n') {
        Some(i) => &s[..i + 1],
        None => "",
    };
    let mut out = Vec::new();
    for (i, l) in complete.lines().enumerate() {
        let bad = |m: &str| Error::new(format!("{} line {}: {m}", path.display(), i + 1));
        let v: serde_json::Value = serde_json::from_str(l).map_err(|e| bad(&e.to_string()))?;
        let num = |x: &serde_json::Value| -> Result<f32> {
            match x {
                serde_json::Value::Null => Ok(f32::NAN),
                x => x
                    .as_f64()
                    .map(|f| f as f32)
                    .ok_or_else(|| bad("not a number")),
            }
        };
        let arr = |x: &serde_json::Value, n: usize| -> Result<Vec<f32>> {
            let a = x
                .as_array()
                .filter(|a| a.len() == n)
                .ok_or_else(|| bad("wrong array length"))?;
            a.iter().map(num).collect()
        };
        let pose = arr(&v["pose_enc"], 9)?;
        let mut extrinsic = [[0f32; 4]; 3];
        let mut intrinsic = [[0f32; 3]; 3];
        for r in 0..3 {
            extrinsic[r].copy_from_slice(&arr(&v["extrinsic"][r], 4)?);
            intrinsic[r].copy_from_slice(&arr(&v["intrinsic"][r], 3)?);
        }
        let file = v["file"]
            .as_str()
            .ok_or_else(|| bad("no file name"))?
            .to_string();
        let timestamp = match &v["timestamp"] {
            serde_json::Value::Number(n) => Timestamp::Seconds(n.as_f64().unwrap_or(f64::NAN)),
            serde_json::Value::String(s) => Timestamp::Name(s.clone()),
            // Files written before timestamps existed: the name, as for a folder.
            serde_json::Value::Null => Timestamp::Name(file.clone()),
            _ => return Err(bad("timestamp is neither a number nor a string")),
        };
        out.push(CameraLine {
            frame: v["frame"].as_u64().ok_or_else(|| bad("no frame index"))?,
            file,
            timestamp,
            pose_enc: pose.try_into().map_err(|_| bad("pose_enc"))?,
            extrinsic,
            intrinsic,
        });
    }
    Ok(out)
}
