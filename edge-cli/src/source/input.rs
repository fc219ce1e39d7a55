//! What `--input` names, and opening it with the `run` options.

use super::decoded::DecodedSource;
use super::ffmpeg::{self, FfmpegInput};
use super::follow::{FollowOptions, FollowSource};
use super::pump::PumpOptions;
use super::stdin::{self, StreamKind};
use super::{FolderSource, FrameSource};
use crate::cli::RunArgs;
use crate::error::{Error, Result};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// URL schemes handed to ffmpeg.
const URL_SCHEMES: [&str; 9] = ["rtsp", "rtsps", "rtmp", "rtmps", "http", "https", "udp", "tcp", "srt"];

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Input {
    /// A folder of png/jpg files.
    Folder(PathBuf),
    /// `-`: a YUV4MPEG2 or JPEG/PNG stream on stdin.
    Stdin,
    /// Decoded by ffmpeg: a video file, a camera, a URL.
    Ffmpeg(FfmpegInput),
}

impl Input {
    /// Tells what `--input` names: `-`, a URL (`scheme://`), a camera (`/dev/video*`), a
    /// folder, or any other existing file (a video: ffmpeg says if it is not one).
    pub fn parse(p: &Path) -> Result<Input> {
        let s = p.to_string_lossy();
        if s == "-" {
            return Ok(Input::Stdin);
        }
        if let Some((scheme, _)) = s.split_once("://") {
            if URL_SCHEMES.contains(&scheme.to_ascii_lowercase().as_str()) {
                return Ok(Input::Ffmpeg(FfmpegInput::Url(s.into_owned())));
            }
            return Err(Error::new(format!(
                "--input {s}: unknown URL scheme `{scheme}` (ffmpeg inputs: {})",
                URL_SCHEMES.join(", ")
            )));
        }
        if s.starts_with("/dev/video") {
            if !p.exists() {
                return Err(Error::new(format!("camera {s} does not exist (no such device)")));
            }
            return Ok(Input::Ffmpeg(FfmpegInput::Camera(p.to_path_buf())));
        }
        if p.is_dir() {
            return Ok(Input::Folder(p.to_path_buf()));
        }
        if p.is_file() {
            return Ok(Input::Ffmpeg(FfmpegInput::File(p.to_path_buf())));
        }
        if p.exists() {
            return Err(Error::new(format!(
                "--input {s}: neither a folder, a file, `-`, a camera nor a URL"
            )));
        }
        Err(Error::new(format!(
            "input {s} does not exist (--input takes a folder of frames, a video file, `-` for stdin, /dev/videoN or a URL)"
        )))
    }

    fn is_live(&self) -> bool {
        !matches!(self, Input::Folder(_) | Input::Ffmpeg(FfmpegInput::File(_)))
    }

    /// Opens the source with the `run` options; notes to print come with it.
    pub fn open(&self, a: &RunArgs) -> Result<(Box<dyn FrameSource>, Vec<String>)> {
        let l = &a.live;
        let idle = l.idle_timeout.map(Duration::from_secs_f64);
        let folder = matches!(self, Input::Folder(_));
        if l.follow && !folder {
            return Err(Error::new("--follow watches a folder; --input is not one"));
        }
        if folder && !l.follow {
            if l.idle_timeout.is_some() {
                return Err(Error::new(
                    "--idle-timeout: a folder without --follow is read once; add --follow to wait for new files",
                ));
            }
            if l.realtime {
                return Err(Error::new(
                    "--realtime: a folder without --follow has no clock to keep up with; add --follow",
                ));
            }
        }
        if l.idle_timeout.is_some() && !folder && !self.is_live() {
            return Err(Error::new(format!(
                "--idle-timeout: a video file ends by itself ({})",
                a.input.display()
            )));
        }
        // A live source may wait for its first frame: Ctrl-C must stop that wait cleanly.
        crate::signal::install();
        let mut notes = Vec::new();
        let pump = PumpOptions { stride: l.stride, realtime: l.realtime, idle_timeout: idle };
        let src: Box<dyn FrameSource> = match self {
            Input::Folder(d) if l.follow => Box::new(FollowSource::start(
                d,
                FollowOptions {
                    target: a.width,
                    mode: a.mode,
                    stride: l.stride,
                    realtime: l.realtime,
                    idle_timeout: idle,
                },
            )?),
            Input::Folder(d) => {
                let (s, n) = FolderSource::scan(
                    d,
                    a.width,
                    a.mode,
                    a.stream.skip_bad_frames,
                    a.stream.max_frames,
                    l.stride,
                )?;
                notes = n;
                Box::new(s)
            }
            Input::Stdin => {
                let (frames, kind) = stdin::open(std::io::stdin(), "stdin")?;
                notes.push(match kind {
                    StreamKind::Y4m(i) => format!(
                        "stdin: YUV4MPEG2 {}x{} {:?}, {:?} {:?} range",
                        i.width, i.height, i.chroma, i.matrix, i.range
                    ),
                    StreamKind::Jpeg => "stdin: a stream of JPEG images".into(),
                    StreamKind::Png => "stdin: a stream of PNG images".into(),
                });
                Box::new(DecodedSource::start(frames, "stdin", a.width, a.mode, pump, None)?)
            }
            Input::Ffmpeg(f) => {
                let (frames, guard) = ffmpeg::spawn(l.ffmpeg.as_deref(), f, l.realtime)?;
                Box::new(DecodedSource::start(
                    Box::new(frames),
                    &f.frame_prefix(),
                    a.width,
                    a.mode,
                    pump,
                    Some(Box::new(guard)),
                )?)
            }
        };
        Ok((src, notes))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn what_input_names() {
        assert_eq!(Input::parse(Path::new("-")).unwrap(), Input::Stdin);
        assert_eq!(
            Input::parse(Path::new("rtsp://cam.local/stream")).unwrap(),
            Input::Ffmpeg(FfmpegInput::Url("rtsp://cam.local/stream".into()))
        );
        assert!(matches!(Input::parse(Path::new("HTTPS://x/y.m3u8")).unwrap(), Input::Ffmpeg(FfmpegInput::Url(_))));
        let e = Input::parse(Path::new("gopher://x")).unwrap_err().to_string();
        assert!(e.contains("unknown URL scheme `gopher`"), "{e}");
        let d = std::env::temp_dir();
        assert_eq!(Input::parse(&d).unwrap(), Input::Folder(d.clone()));
        let e = Input::parse(&d.join("ivggt-no-such-input.mkv")).unwrap_err().to_string();
        assert!(e.contains("does not exist"), "{e}");
        let e = Input::parse(Path::new("/dev/video987")).unwrap_err().to_string();
        assert!(e.contains("camera /dev/video987 does not exist"), "{e}");
    }
}
