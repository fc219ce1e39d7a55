//! Where frames come from: the [`FrameSource`] trait the pipeline reads, and the sources behind
//! `--input` (a folder, a folder being filled with `--follow`, a video file, a camera or a URL
//! through an `ffmpeg` child process, a YUV4MPEG2 or JPEG/PNG stream on stdin).
//!
//! Every source hands the pipeline frames already preprocessed to the stream's frame size by the
//! folder path's code ([`crate::preprocess`]): a decoded video frame and a PNG file of the same
//! pixels become the same model input.
//!
//! An embedding program implements [`FrameSource`] for its own capture loop and passes it to
//! [`crate::run::stream`] (see `edge-cli/examples/capture_loop.rs`).

pub mod args;
pub mod decoded;
pub mod ffmpeg;
pub mod folder;
pub mod follow;
pub mod input;
pub mod pump;
pub mod stills;
pub mod stdin;
pub mod y4m;

pub use args::LiveArgs;
pub use decoded::{DecodedFrame, DecodedFrames, DecodedSource};
pub use folder::FolderSource;
pub use follow::FollowSource;
pub use input::Input;

use crate::error::Result;

/// A stream of frames for [`crate::run::stream`]. Everything about a frame that the pipeline
/// needs comes through here; the pipeline calls the methods from one thread, in order:
/// `frame_size` and `len_hint` once before it allocates, then `next_frame` until it returns
/// `None`, with `timestamp` and `dropped_frames` after each call.
pub trait FrameSource: Send {
    /// `(height, width)` of every frame, after preprocessing (multiples of the patch size).
    fn frame_size(&self) -> (usize, usize);
    /// Number of frames, when known. `None` (a live or endless stream) sizes the KV arenas by
    /// the budget alone.
    fn len_hint(&self) -> Option<u64>;
    /// Fills `rgb` (8-bit RGB, HWC, `frame_size`) with the next frame and returns its name (the
    /// `file` of `cameras.jsonl`); `None` at the end of the stream. An `Err` of kind
    /// [`crate::error::Error::BadFrame`] concerns that frame only (`--skip-bad-frames` goes
    /// on); any other ends the run. A source that waits for frames returns `None` soon after
    /// [`crate::signal::stop_requested`] turns true, so that Ctrl-C stops a stalled stream.
    fn next_frame(&mut self, rgb: &mut [u8]) -> Option<(String, Result<()>)>;
    /// The source timestamp in seconds (a video's presentation time) of the frame the last
    /// `next_frame` returned; `None` when the source has no clock (then `cameras.jsonl` gives
    /// the frame's name).
    fn timestamp(&self) -> Option<f64> {
        None
    }
    /// Frames the source left out so far because the pipeline fell behind (`--realtime`).
    fn dropped_frames(&self) -> u64 {
        0
    }
}

/// Opens the source `--input` names, with the `run` options; returns it with notes to print.
pub fn open(args: &crate::cli::RunArgs) -> Result<(Box<dyn FrameSource>, Vec<String>)> {
    let input = Input::parse(&args.input)?;
    input.open(args)
}
