//! Video files, cameras and stream URLs, decoded by an `ffmpeg` child process.
//!
//! ffmpeg writes raw RGB frames (`-f rawvideo -pix_fmt rgb24`) to a pipe. Raw video carries no
//! size and no timestamps, so the last filter is `showinfo`, whose per-frame log line on stderr
//! gives each frame's size (`s:WxH`) and presentation time (`pts_time:`); a thread reads stderr,
//! passes those on in frame order and keeps ffmpeg's last messages for errors. Hand-written
//! because no crate drives the ffmpeg *program* this way (the bindings link libav*, which the
//! project does not want to build against).

use super::decoded::{DecodedFrame, DecodedFrames};
use crate::error::{Error, Result};
use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::mpsc::{self, Receiver};
use std::sync::{Arc, Mutex};

/// ffmpeg's last log lines kept for error messages.
const TAIL_LINES: usize = 8;

/// What ffmpeg reads.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FfmpegInput {
    File(PathBuf),
    /// A V4L2 device (`/dev/videoN`).
    Camera(PathBuf),
    Url(String),
}

impl FfmpegInput {
    /// How messages name it.
    pub fn describe(&self) -> String {
        match self {
            FfmpegInput::File(p) => format!("video {}", p.display()),
            FfmpegInput::Camera(p) => format!("camera {}", p.display()),
            FfmpegInput::Url(u) => format!("stream {u}"),
        }
    }
    /// How frames are named: `NAME#NNNNNN`.
    pub fn frame_prefix(&self) -> String {
        match self {
            FfmpegInput::File(p) => p
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| p.display().to_string()),
            FfmpegInput::Camera(p) => p.display().to_string(),
            FfmpegInput::Url(u) => u.clone(),
        }
    }
}

/// One frame's line of `showinfo`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct FrameInfo {
    width: usize,
    height: usize,
    pts_time: Option<f64>,
}

/// Parses a `showinfo` frame line (`... n: 3 pts: 3000 pts_time:0.3 ... s:84x56 ...`).
fn parse_showinfo(line: &str) -> Option<FrameInfo> {
    if !line.contains("Parsed_showinfo") {
        return None;
    }
    let field = |key: &str| {
        line.split_whitespace()
            .find_map(|t| t.strip_prefix(key))
            .filter(|v| !v.is_empty())
    };
    let pts_time = field("pts_time:")?.parse::<f64>().ok().filter(|t| t.is_finite());
    let (w, h) = field("s:")?.split_once('x')?;
    Some(FrameInfo {
        width: w.parse().ok()?,
        height: h.parse().ok()?,
        pts_time,
    })
}

/// Kills the ffmpeg child when the source is dropped (a stream stopped early or endless).
pub struct ChildGuard(Arc<Mutex<Child>>);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        let mut c = self.0.lock().unwrap_or_else(|p| p.into_inner());
        let _ = c.kill();
        let _ = c.wait();
    }
}

/// The frames an ffmpeg child decodes.
pub struct FfmpegFrames {
    what: String,
    child: Arc<Mutex<Child>>,
    stdout: BufReader<ChildStdout>,
    info: Receiver<FrameInfo>,
    tail: Arc<Mutex<VecDeque<String>>>,
    frames: u64,
}

/// Starts `ffmpeg` (or `--ffmpeg PATH`) on `input`; `realtime` reads a file at its frame rate.
pub fn spawn(
    program: Option<&Path>,
    input: &FfmpegInput,
    realtime: bool,
) -> Result<(FfmpegFrames, ChildGuard)> {
    let prog = program.unwrap_or(Path::new("ffmpeg"));
    let mut cmd = Command::new(prog);
    cmd.args(["-hide_banner", "-nostdin", "-nostats", "-loglevel", "info"]);
    match input {
        FfmpegInput::File(p) => {
            if realtime {
                cmd.arg("-re");
            }
            cmd.arg("-i").arg(p);
        }
        FfmpegInput::Camera(p) => {
            if cfg!(target_os = "linux") {
                cmd.args(["-f", "v4l2"]);
            }
            cmd.arg("-i").arg(p);
        }
        FfmpegInput::Url(u) => {
            cmd.args(["-i", u]);
        }
    }
    // The first video stream only; every decoded frame once (no duplication or dropping).
    cmd.args(["-map", "0:v:0", "-an", "-sn", "-dn", "-vf", "showinfo"])
        .args(["-fps_mode", "passthrough", "-f", "rawvideo", "-pix_fmt", "rgb24", "pipe:1"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let what = input.describe();
    let mut child = cmd.spawn().map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            Error::new(format!(
                "{what}: ffmpeg not found ({}): install ffmpeg (e.g. `apt-get install ffmpeg`) or name it with --ffmpeg PATH",
                if program.is_some() { format!("no program {}", prog.display()) } else { "no `ffmpeg` on PATH".into() }
            ))
        } else {
            Error::new(format!("{what}: cannot start {}: {e}", prog.display()))
        }
    })?;
    let (Some(stdout), Some(stderr)) = (child.stdout.take(), child.stderr.take()) else {
        let _ = child.kill();
        return Err(Error::new(format!("{what}: cannot connect to ffmpeg's output")));
    };
    let (tx, info) = mpsc::channel();
    let tail = Arc::new(Mutex::new(VecDeque::with_capacity(TAIL_LINES)));
    let tail_w = Arc::clone(&tail);
    std::thread::Builder::new()
        .name("ivggt-ffmpeg-log".into())
        .spawn(move || {
            let mut r = BufReader::new(stderr);
            let mut line = Vec::with_capacity(512);
            loop {
                line.clear();
                match r.read_until(b'\n', &mut line) {
                    Ok(0) | Err(_) => return,
                    Ok(_) => {}
                }
                let l = String::from_utf8_lossy(&line);
                let l = l.trim_end();
                if let Some(i) = parse_showinfo(l) {
                    if tx.send(i).is_err() {
                        return;
                    }
                } else if !l.contains("Parsed_showinfo") && !l.is_empty() {
                    let mut t = tail_w.lock().unwrap_or_else(|p| p.into_inner());
                    if t.len() == TAIL_LINES {
                        t.pop_front();
                    }
                    t.push_back(l.to_string());
                }
            }
        })
        .map_err(|e| Error::new(format!("{what}: cannot start the ffmpeg log reader: {e}")))?;
    let child = Arc::new(Mutex::new(child));
    Ok((
        FfmpegFrames {
            what,
            child: Arc::clone(&child),
            stdout: BufReader::with_capacity(1 << 20, stdout),
            info,
            tail,
            frames: 0,
        },
        ChildGuard(child),
    ))
}

impl FfmpegFrames {
    /// ffmpeg's last messages, for an error.
    fn last_words(&self) -> String {
        let t = self.tail.lock().unwrap_or_else(|p| p.into_inner());
        // The lines that say what went wrong, not the stream description before them.
        let useful: Vec<&str> = t
            .iter()
            .map(String::as_str)
            .filter(|l| !l.starts_with(' ') && !l.starts_with("Input #") && !l.starts_with("Output #") && !l.starts_with("Stream mapping"))
            .collect();
        let lines = if useful.is_empty() { t.iter().map(String::as_str).collect() } else { useful };
        lines[lines.len().saturating_sub(3)..].join(" / ")
    }

    /// The end of ffmpeg's output: a clean end if ffmpeg exits with success, else its error.
    fn finish(&mut self, mid_frame: Option<(usize, usize)>) -> Result<bool> {
        let status = {
            let mut c = self.child.lock().unwrap_or_else(|p| p.into_inner());
            c.wait()
        };
        let status = status.map_err(|e| Error::new(format!("{}: ffmpeg: {e}", self.what)))?;
        if !status.success() {
            let why = self.last_words();
            let verb = if self.frames == 0 { "cannot decode it" } else { "stopped with an error" };
            return Err(Error::new(format!(
                "{}: ffmpeg {verb} after {} frame(s) ({status}): {why}",
                self.what, self.frames
            )));
        }
        if let Some((got, want)) = mid_frame {
            return Err(Error::new(format!(
                "{}: the stream ended mid-frame (frame {}: {got} of {want} bytes)",
                self.what, self.frames
            )));
        }
        Ok(false)
    }
}

impl DecodedFrames for FfmpegFrames {
    fn read_frame(&mut self, f: &mut DecodedFrame) -> Result<bool> {
        let Ok(info) = self.info.recv() else {
            // ffmpeg closed its log: it has ended; anything still on stdout is not a frame.
            let mut extra = [0u8; 1];
            let more = self.stdout.read(&mut extra).unwrap_or(0);
            return self.finish((more > 0).then_some((more, 0)));
        };
        let n = info.width * info.height * 3;
        f.rgb.resize(n, 0);
        let mut got = 0;
        while got < n {
            match self.stdout.read(&mut f.rgb[got..n]) {
                Ok(0) => return self.finish(Some((got, n))),
                Ok(k) => got += k,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => {
                    return Err(Error::new(format!("{}: cannot read ffmpeg's output: {e}", self.what)))
                }
            }
        }
        f.width = info.width;
        f.height = info.height;
        f.timestamp = info.pts_time;
        self.frames += 1;
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn showinfo_lines() {
        let l = "[Parsed_showinfo_0 @ 0x560bceadc880] n:   0 pts:      0 pts_time:0       pos:      592 fmt:bgr0 sar:0/1 s:84x56 i:P iskey:1 type:I checksum:443DD6C1";
        assert_eq!(parse_showinfo(l), Some(FrameInfo { width: 84, height: 56, pts_time: Some(0.0) }));
        let l = "[Parsed_showinfo_0 @ 0x1] n:  12 pts:  48000 pts_time:0.48 pos: -1 fmt:rgb24 sar:1/1 s:1920x1080 i:P";
        assert_eq!(parse_showinfo(l), Some(FrameInfo { width: 1920, height: 1080, pts_time: Some(0.48) }));
        let l = "[Parsed_showinfo_0 @ 0x1] n:   1 pts:NOPTS pts_time:NOPTS pos: -1 s:4x2 i:P";
        assert_eq!(parse_showinfo(l), Some(FrameInfo { width: 4, height: 2, pts_time: None }));
        assert_eq!(parse_showinfo("[Parsed_showinfo_0 @ 0x1] config in time_base: 1/1000, frame_rate: 10/1"), None);
        assert_eq!(parse_showinfo("[Parsed_showinfo_0 @ 0x1] color_range:pc color_space:gbr"), None);
        assert_eq!(parse_showinfo("frame=  10 fps=0.0 s:84x56 pts_time:1"), None);
    }
}
