//! `--input FOLDER`: the folder's png/jpg files in lexicographic order of name, read once.

use super::FrameSource;
use crate::error::{Error, Result};
use crate::preprocess::{self, Mode};
use crate::run::with_skip_hint;
use std::path::{Path, PathBuf};

/// The frames of a folder: png/jpg files in lexicographic order of name.
pub struct FolderSource {
    files: std::vec::IntoIter<(PathBuf, String)>,
    n: u64,
    h: usize,
    w: usize,
    target: usize,
    mode: Mode,
}

impl FolderSource {
    /// Lists `dir`, reads every frame's header to find the stream's frame size (upstream pads
    /// frames of different sizes to the largest), and returns the source with notes to print.
    /// Frames whose header does not read are an error, or skipped with `skip_bad`.
    pub fn scan(
        dir: &Path,
        target: usize,
        mode: Mode,
        skip_bad: bool,
        max_frames: Option<u64>,
        stride: u64,
    ) -> Result<(Self, Vec<String>)> {
        let mut notes = Vec::new();
        if !dir.is_dir() {
            return Err(Error::new(format!(
                "input folder {} does not exist or is not a folder",
                dir.display()
            )));
        }
        let rd =
            std::fs::read_dir(dir).map_err(|e| Error::io("cannot read input folder", dir, e))?;
        let mut files = Vec::new();
        let mut ignored = Vec::new();
        for e in rd {
            let e = e.map_err(|e| Error::io("cannot read input folder", dir, e))?;
            let p = e.path();
            if !p.is_file() {
                continue;
            }
            let name = e.file_name().to_string_lossy().into_owned();
            if preprocess::is_frame_file(&p) {
                files.push((p, name));
            } else {
                ignored.push(name);
            }
        }
        if !ignored.is_empty() {
            ignored.sort();
            let shown: Vec<&str> = ignored.iter().take(3).map(String::as_str).collect();
            notes.push(format!(
                "ignoring {} file(s) in {} that are not png or jpg ({}{})",
                ignored.len(),
                dir.display(),
                shown.join(", "),
                if ignored.len() > 3 { ", ..." } else { "" }
            ));
        }
        files.sort_by(|a, b| a.0.file_name().cmp(&b.0.file_name()));
        if files.is_empty() {
            return Err(Error::new(format!(
                "input folder {} has no png or jpg files",
                dir.display()
            )));
        }
        // `--stride N`: every Nth file, counted before any is skipped as bad.
        let files: Vec<_> = files.into_iter().step_by(stride.max(1) as usize).collect();
        let limit = max_frames.unwrap_or(u64::MAX);
        let mut kept = Vec::new();
        let mut shapes: Vec<(usize, usize)> = Vec::new();
        for (p, name) in files {
            if kept.len() as u64 >= limit {
                break;
            }
            let g = preprocess::image_size(&p).and_then(|(w, h)| {
                preprocess::geometry(w, h, target, mode).map_err(|m| Error::bad_frame(&p, m))
            });
            match g {
                Ok(g) => {
                    if !shapes.contains(&(g.frame_h, g.frame_w)) {
                        shapes.push((g.frame_h, g.frame_w));
                    }
                    kept.push((p, name));
                }
                Err(e @ Error::BadFrame { .. }) if skip_bad => notes.push(format!("skipping {e}")),
                Err(e) => return Err(with_skip_hint(e)),
            }
        }
        if kept.is_empty() {
            return Err(Error::new(format!(
                "input folder {}: no frame could be read",
                dir.display()
            )));
        }
        let h = shapes.iter().map(|s| s.0).max().unwrap_or(0);
        let w = shapes.iter().map(|s| s.1).max().unwrap_or(0);
        if shapes.len() > 1 {
            let list: Vec<String> = shapes
                .iter()
                .take(4)
                .map(|(a, b)| format!("{a}x{b}"))
                .collect();
            notes.push(format!(
                "frames have different sizes after preprocessing ({}{}): padding them with white to {h}x{w}, as upstream",
                list.join(", "),
                if shapes.len() > 4 { ", ..." } else { "" }
            ));
        }
        let n = kept.len() as u64;
        Ok((
            FolderSource {
                files: kept.into_iter(),
                n,
                h,
                w,
                target,
                mode,
            },
            notes,
        ))
    }
}

impl FrameSource for FolderSource {
    fn frame_size(&self) -> (usize, usize) {
        (self.h, self.w)
    }
    fn len_hint(&self) -> Option<u64> {
        Some(self.n)
    }
    fn next_frame(&mut self, rgb: &mut [u8]) -> Option<(String, Result<()>)> {
        let (p, name) = self.files.next()?;
        let r = preprocess::load_frame(&p, self.target, self.mode, self.h, self.w, rgb).map(|_| ());
        Some((name, r))
    }
}

