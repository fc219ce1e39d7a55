//! Streams of decoded frames (ffmpeg's raw RGB, YUV4MPEG2, JPEG/PNG streams) and
//! [`DecodedSource`], which turns one into a [`FrameSource`]: a [`Pump`] thread reads the
//! stream ahead of the pipeline, and each frame goes through the folder path's preprocessing
//! ([`preprocess::fit_rgb8`]).

use super::pump::{Pump, PumpOptions};
use super::FrameSource;
use crate::error::{Error, Result};
use crate::preprocess::{self, Mode};
use std::path::Path;

/// One decoded frame: 8-bit RGB, HWC, at the source's resolution. The buffer is reused from
/// frame to frame (it grows to the largest frame once).
#[derive(Debug, Default)]
pub struct DecodedFrame {
    pub rgb: Vec<u8>,
    pub width: usize,
    pub height: usize,
    /// Presentation time in seconds, when the stream has one.
    pub timestamp: Option<f64>,
    /// The frame's number in the source (before `--stride` or drops).
    pub index: u64,
}

/// A blocking reader of decoded frames. It runs on the pump's thread.
pub trait DecodedFrames: Send + 'static {
    /// Decodes the next frame into `frame` (reusing its buffer; `index` is set by the pump).
    /// `Ok(false)` at a clean end of the stream. An [`Error::BadFrame`] skips that frame only
    /// (the stream can go on); any other error ends the stream.
    fn read_frame(&mut self, frame: &mut DecodedFrame) -> Result<bool>;
}

/// A decoded stream preprocessed into the pipeline's frames. The frame size is that of the
/// first frame after preprocessing; smaller later frames are padded white (as a folder's),
/// larger ones are bad frames.
pub struct DecodedSource {
    pump: Pump,
    /// Names frames: `NAME#NNNNNN` (the source's frame number).
    name: String,
    target: usize,
    mode: Mode,
    h: usize,
    w: usize,
    first: Option<DecodedFrame>,
    timestamp: Option<f64>,
    /// Kept alive as long as the source (e.g. kills the ffmpeg child when dropped).
    _guard: Option<Box<dyn Send>>,
}

impl DecodedSource {
    /// Starts reading `frames` and waits for the first frame, which fixes the frame size.
    /// `name` names the stream in messages and frames (`clip.mkv`, `stdin`, `/dev/video0`).
    pub fn start(
        frames: Box<dyn DecodedFrames>,
        name: &str,
        target: usize,
        mode: Mode,
        opts: PumpOptions,
        guard: Option<Box<dyn Send>>,
    ) -> Result<Self> {
        let mut pump = Pump::start(frames, opts);
        let first = match pump.receive() {
            None if crate::signal::stop_requested() => {
                return Err(Error::Interrupted(format!(
                    "interrupted while waiting for the first frame of {name}; nothing was written"
                )))
            }
            None => {
                return Err(Error::new(format!(
                    "{name}: the stream ended before its first frame"
                )))
            }
            Some(Ok(f)) => f,
            // The first frame fixes the stream's frame size: it must decode.
            Some(Err(e @ Error::BadFrame { .. })) => {
                return Err(Error::new(format!("{e} (the first frame of {name})")))
            }
            Some(Err(e)) => return Err(e),
        };
        let g = preprocess::geometry(first.width, first.height, target, mode)
            .map_err(|m| Error::new(format!("{name}: {m}")))?;
        Ok(DecodedSource {
            pump,
            name: name.to_string(),
            target,
            mode,
            h: g.frame_h,
            w: g.frame_w,
            first: Some(first),
            timestamp: None,
            _guard: guard,
        })
    }
}

impl FrameSource for DecodedSource {
    fn frame_size(&self) -> (usize, usize) {
        (self.h, self.w)
    }
    fn len_hint(&self) -> Option<u64> {
        None
    }
    fn next_frame(&mut self, rgb: &mut [u8]) -> Option<(String, Result<()>)> {
        let f = match self.first.take() {
            Some(f) => f,
            None => match self.pump.receive()? {
                Ok(f) => f,
                Err(e) => {
                    self.timestamp = None;
                    let label = match &e {
                        Error::BadFrame { file, .. } => file.clone(),
                        _ => self.name.clone(),
                    };
                    return Some((label, Err(e)));
                }
            },
        };
        let name = format!("{}#{:06}", self.name, f.index);
        self.timestamp = f.timestamp;
        let r = preprocess::fit_rgb8(
            Path::new(&name),
            &f.rgb,
            f.width,
            f.height,
            self.target,
            self.mode,
            self.h,
            self.w,
            rgb,
        )
        .map(|_| ());
        self.pump.recycle(f);
        Some((name, r))
    }
    fn timestamp(&self) -> Option<f64> {
        self.timestamp
    }
    fn dropped_frames(&self) -> u64 {
        self.pump.dropped()
    }
}
