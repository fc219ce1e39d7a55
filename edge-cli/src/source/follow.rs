//! `--input FOLDER --follow`: a folder that is still being filled. New png/jpg files are taken
//! in name order as they appear, once complete, until Ctrl-C / SIGTERM or `--idle-timeout`.
//!
//! Complete means settled: a file is taken once its size is non-zero and it has not been
//! modified for [`SETTLE`] (a writer that writes the file in place is done with it; one that
//! renames a finished file into place is seen at once, after the settle time). Hidden files
//! (`.x.png.tmp`, the usual temporary names) are never frames. Only names after the last one
//! taken count, so memory does not grow with the stream; a file that arrives out of order
//! (named before one already taken) is left out.

use super::FrameSource;
use crate::error::{Error, Result};
use crate::preprocess::{self, Mode};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

/// How long a file must be left alone before it counts as complete.
pub const SETTLE: Duration = Duration::from_millis(500);
/// How often the folder is listed while waiting.
const POLL: Duration = Duration::from_millis(50);

/// What to take from the folder and when to stop.
#[derive(Debug, Clone, Copy)]
pub struct FollowOptions {
    pub target: usize,
    pub mode: Mode,
    pub stride: u64,
    pub realtime: bool,
    pub idle_timeout: Option<Duration>,
}

pub struct FollowSource {
    dir: PathBuf,
    o: FollowOptions,
    h: usize,
    w: usize,
    /// The last name taken (or passed over): only later names are new.
    last: Option<String>,
    /// Settled files seen so far, for `--stride`.
    seen: u64,
    dropped: u64,
    last_new: Instant,
    /// The first frame, decoded to fix the frame size.
    first: Option<(String, Vec<u8>, usize, usize)>,
}

/// A candidate file: a frame file named after `last`.
struct Candidate {
    name: String,
    ready: bool,
}

impl FollowSource {
    /// Waits for the first complete file (it fixes the frame size: later frames are padded to
    /// it, larger ones are bad frames).
    pub fn start(dir: &Path, o: FollowOptions) -> Result<Self> {
        if !dir.is_dir() {
            return Err(Error::new(format!(
                "input folder {} does not exist or is not a folder",
                dir.display()
            )));
        }
        let mut s = FollowSource {
            dir: dir.to_path_buf(),
            o,
            h: 0,
            w: 0,
            last: None,
            seen: 0,
            dropped: 0,
            last_new: Instant::now(),
            first: None,
        };
        let Some(name) = s.next_file()? else {
            if crate::signal::stop_requested() {
                return Err(Error::Interrupted(format!(
                    "interrupted while waiting for the first frame in {}; nothing was written",
                    dir.display()
                )));
            }
            return Err(Error::new(format!(
                "input folder {}: no png or jpg file appeared within --idle-timeout",
                dir.display()
            )));
        };
        let p = s.dir.join(&name);
        let (rgb, w, h) = preprocess::decode_rgb8(&p).map_err(|e| {
            Error::new(format!("{e} (the first frame fixes the stream's frame size)"))
        })?;
        let g = preprocess::geometry(w, h, o.target, o.mode)
            .map_err(|m| Error::new(format!("frame {}: {m}", p.display())))?;
        (s.h, s.w) = (g.frame_h, g.frame_w);
        s.first = Some((name, rgb, w, h));
        Ok(s)
    }

    /// Frame files named after `last`, sorted, each marked ready when settled.
    fn candidates(&mut self) -> Result<Vec<Candidate>> {
        let rd = std::fs::read_dir(&self.dir)
            .map_err(|e| Error::io("cannot read input folder", &self.dir, e))?;
        let now = SystemTime::now();
        let mut out = Vec::new();
        for e in rd {
            let Ok(e) = e else { continue };
            let name = e.file_name().to_string_lossy().into_owned();
            let p = e.path();
            if name.starts_with('.') || !preprocess::is_frame_file(&p) {
                continue;
            }
            if self.last.as_deref().is_some_and(|l| name.as_str() <= l) {
                continue;
            }
            let Ok(md) = e.metadata() else { continue };
            if !md.is_file() {
                continue;
            }
            let settled = md
                .modified()
                .ok()
                .and_then(|m| now.duration_since(m).ok())
                .is_some_and(|age| age >= SETTLE);
            out.push(Candidate { name, ready: md.len() > 0 && settled });
        }
        out.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(out)
    }

    /// The next file to take, waiting for it; `None` at a stop request or the idle timeout.
    /// Files are taken in name order; a file is only taken when every earlier new name is
    /// ready too, so that order holds while several are being written.
    fn next_file(&mut self) -> Result<Option<String>> {
        loop {
            if crate::signal::stop_requested() {
                return Ok(None);
            }
            let c = self.candidates()?;
            let ready = c.iter().take_while(|c| c.ready).count();
            if ready > 0 {
                self.last_new = Instant::now();
                // --stride: count every settled file; take every Nth.
                let mut chosen = None;
                let mut passed = 0u64;
                for f in &c[..ready] {
                    let take = self.seen.is_multiple_of(self.o.stride.max(1));
                    self.seen += 1;
                    self.last = Some(f.name.clone());
                    if take {
                        if !self.o.realtime {
                            return Ok(Some(f.name.clone()));
                        }
                        // --realtime: only the newest is taken; the others are dropped.
                        if chosen.is_some() {
                            passed += 1;
                        }
                        chosen = Some(f.name.clone());
                    }
                }
                self.dropped += passed;
                if chosen.is_some() {
                    return Ok(chosen);
                }
                continue;
            }
            if let Some(t) = self.o.idle_timeout {
                if self.last_new.elapsed() >= t {
                    return Ok(None);
                }
            }
            std::thread::sleep(POLL);
        }
    }
}

impl FrameSource for FollowSource {
    fn frame_size(&self) -> (usize, usize) {
        (self.h, self.w)
    }
    fn len_hint(&self) -> Option<u64> {
        None
    }
    fn next_frame(&mut self, rgb: &mut [u8]) -> Option<(String, Result<()>)> {
        if let Some((name, px, w, h)) = self.first.take() {
            let p = self.dir.join(&name);
            let r = preprocess::fit_rgb8(&p, &px, w, h, self.o.target, self.o.mode, self.h, self.w, rgb);
            return Some((name, r.map(|_| ())));
        }
        let name = match self.next_file() {
            Ok(Some(n)) => n,
            Ok(None) => return None,
            Err(e) => return Some((self.dir.display().to_string(), Err(e))),
        };
        let p = self.dir.join(&name);
        let r = preprocess::load_frame(&p, self.o.target, self.o.mode, self.h, self.w, rgb);
        Some((name, r.map(|_| ())))
    }
    fn dropped_frames(&self) -> u64 {
        self.dropped
    }
}
