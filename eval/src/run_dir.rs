//! Reading an `ivggt run` output folder: `cloud.ply`, `depth/NNNNNN.npy`, `points/NNNNNN.npy`
//! (float32 `[H, W, 3]`, world frame of the run) and `cameras.jsonl` (one JSON object per frame,
//! with `extrinsic` 3x4 camera-from-world, OpenCV axes, and `intrinsic` 3x3).

use crate::depth::list_files;
use crate::error::{read_bytes, EvalError};
use crate::pose::{pose_from_extrinsic, Pose};
use std::path::{Path, PathBuf};

/// One camera of `cameras.jsonl`.
#[derive(Debug, Clone, Copy)]
pub struct Camera {
    /// World-from-camera.
    pub pose: Pose,
    /// `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`.
    pub intrinsic: [[f64; 3]; 3],
}

/// Paths of a run folder.
#[derive(Debug, Clone)]
pub struct RunDir {
    pub root: PathBuf,
}

impl RunDir {
    pub fn cloud(&self) -> PathBuf {
        self.root.join("cloud.ply")
    }
    pub fn cameras_path(&self) -> PathBuf {
        self.root.join("cameras.jsonl")
    }
    pub fn depth_dir(&self) -> PathBuf {
        self.root.join("depth")
    }
    pub fn points_dir(&self) -> PathBuf {
        self.root.join("points")
    }
    pub fn depth_files(&self) -> Result<Vec<PathBuf>, EvalError> {
        let d = self.depth_dir();
        let v = list_files(&d, &["npy"])?;
        if v.is_empty() {
            return Err(EvalError::input(format!("{}: no predicted depth maps (.npy)", d.display())));
        }
        Ok(v)
    }
    pub fn points_files(&self) -> Result<Vec<PathBuf>, EvalError> {
        let d = self.points_dir();
        let v = list_files(&d, &["npy"])?;
        if v.is_empty() {
            return Err(EvalError::input(format!("{}: no predicted point maps (.npy)", d.display())));
        }
        Ok(v)
    }
    pub fn cameras(&self) -> Result<Vec<Camera>, EvalError> {
        read_cameras(&self.cameras_path())
    }
}

fn mat_rows<const R: usize, const C: usize>(v: &serde_json::Value) -> Option<[[f64; C]; R]> {
    let rows = v.as_array()?;
    if rows.len() < R {
        return None;
    }
    let mut m = [[0.0; C]; R];
    for (i, row) in rows.iter().take(R).enumerate() {
        let r = row.as_array()?;
        if r.len() != C {
            return None;
        }
        for (j, x) in r.iter().enumerate() {
            m[i][j] = x.as_f64()?;
            if !m[i][j].is_finite() {
                return None;
            }
        }
    }
    Some(m)
}

/// Reads `cameras.jsonl`, in file order.
pub fn read_cameras(path: &Path) -> Result<Vec<Camera>, EvalError> {
    let bytes = read_bytes(path)?;
    let text = String::from_utf8_lossy(&bytes);
    let mut out = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v: serde_json::Value =
            serde_json::from_str(line).map_err(|e| EvalError::format(path, format!("line {}: {e}", ln + 1)))?;
        let e: [[f64; 4]; 3] = v
            .get("extrinsic")
            .and_then(mat_rows::<3, 4>)
            .ok_or_else(|| EvalError::format(path, format!("line {}: 'extrinsic' is not a finite 3x4 matrix", ln + 1)))?;
        let k: [[f64; 3]; 3] = v
            .get("intrinsic")
            .and_then(mat_rows::<3, 3>)
            .ok_or_else(|| EvalError::format(path, format!("line {}: 'intrinsic' is not a finite 3x3 matrix", ln + 1)))?;
        out.push(Camera { pose: pose_from_extrinsic(&e), intrinsic: k });
    }
    if out.is_empty() {
        return Err(EvalError::format(path, "no cameras"));
    }
    Ok(out)
}
