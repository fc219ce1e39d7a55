//! The files a run writes: the contract that evaluation and downstream tools read.
//!
//! ```text
//! OUT/depth/NNNNNN.npy        float32 [H, W]     depth along the optical axis
//! OUT/depth_conf/NNNNNN.npy   float32 [H, W]
//! OUT/points/NNNNNN.npy       float32 [H, W, 3]  world points (first camera's frame)
//! OUT/points_conf/NNNNNN.npy  float32 [H, W]
//! OUT/cameras.jsonl           one line per finished frame
//! OUT/cloud.ply               voxel-downsampled, confidence-filtered cloud (periodically, at the end)
//! OUT/summary.json            the run's figures (periodically, at the end)
//! ```

pub mod cameras;
pub mod cloud;
pub mod npy;
pub mod ply;
pub mod preview;
pub mod summary;

use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

/// The per-frame map folders, in writing order.
pub const MAP_DIRS: [&str; 4] = ["depth", "depth_conf", "points", "points_conf"];
/// Top-level files a run writes.
pub const TOP_FILES: [&str; 3] = ["cameras.jsonl", "cloud.ply", "summary.json"];

/// `NNNNNN.npy` of frame `i`.
pub fn frame_file(i: u64) -> String {
    format!("{i:06}.npy")
}

/// Prepares the output folder: creates it, or, when it exists and holds anything, refuses
/// unless `force` (then only our own file names are overwritten as the run goes; nothing is
/// deleted). Returns notes to print.
pub fn prepare(out: &Path, force: bool) -> Result<Vec<String>> {
    let mut notes = Vec::new();
    if out.exists() {
        if !out.is_dir() {
            return Err(Error::new(format!(
                "output {} exists and is not a folder",
                out.display()
            )));
        }
        let mut entries =
            std::fs::read_dir(out).map_err(|e| Error::io("cannot read output folder", out, e))?;
        if entries.next().is_some() {
            if !force {
                return Err(Error::new(format!(
                    "output folder {} exists and is not empty (use --force to write into it; only ivggt's own files are overwritten)",
                    out.display()
                )));
            }
            for d in MAP_DIRS {
                let p = out.join(d);
                if p.is_dir()
                    && std::fs::read_dir(&p)
                        .map(|mut r| r.next().is_some())
                        .unwrap_or(false)
                {
                    notes.push(format!(
                        "--force: {} is not empty; frames are overwritten one by one, files beyond this run's last frame are left as they are (cameras.jsonl lists this run's frames)",
                        p.display()
                    ));
                }
            }
        }
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io("cannot create output folder", out, e))?;
    for d in MAP_DIRS {
        let p = out.join(d);
        if p.exists() && !p.is_dir() {
            return Err(Error::new(format!(
                "{} exists and is not a folder",
                p.display()
            )));
        }
        std::fs::create_dir_all(&p).map_err(|e| Error::io("cannot create", &p, e))?;
    }
    for f in TOP_FILES {
        let p = out.join(f);
        if p.is_dir() {
            return Err(Error::new(format!(
                "{} is a folder, ivggt needs to write a file there",
                p.display()
            )));
        }
    }
    Ok(notes)
}

/// Paths of frame `i`'s four maps.
pub fn map_paths(out: &Path, i: u64) -> [PathBuf; 4] {
    let f = frame_file(i);
    MAP_DIRS.map(|d| out.join(d).join(&f))
}
