//! Feeding the `ivggt` pipeline from your own capture loop: implement
//! [`ivggt_cli::source::FrameSource`] and call [`ivggt_cli::run::stream`].
//!
//! Here a "camera" thread renders the demo's synthetic room (a stand-in for a driver's
//! callback) and hands frames over through a pair of channels that recycle two buffers, so the
//! steady state allocates nothing. Frames are preprocessed with upstream's resize and crop
//! ([`ivggt_cli::preprocess::fit_rgb8`], what every `--input` uses). The model is the demo's small
//! UNTRAINED one, so the outputs show the plumbing, not a reconstruction.
//!
//! ```sh
//! cargo run --release -p ivggt-cli --example capture_loop -- /tmp/capture_out [FRAMES]
//! ```

use clap::Parser;
use ivggt_cli::demo::{scene, weights::SynthWeights, DEMO_CONFIG};
use ivggt_cli::error::{Error, Result};
use ivggt_cli::preprocess::{self, Mode};
use ivggt_cli::run::ModelLabel;
use ivggt_cli::source::FrameSource;
use std::path::Path;
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender};
use std::time::{Duration, Instant};

/// A captured frame: pixels at the camera's resolution and when they were taken.
struct Shot {
    rgb: Vec<u8>,
    width: usize,
    height: usize,
    seconds: f64,
}

/// The pipeline's side of the capture loop.
struct Capture {
    full: Receiver<Shot>,
    empty: SyncSender<Shot>,
    h: usize,
    w: usize,
    target: usize,
    n: u64,
    t: Option<f64>,
}

impl FrameSource for Capture {
    fn frame_size(&self) -> (usize, usize) {
        (self.h, self.w)
    }
    /// A camera has no length: the KV arena is sized by the budget alone.
    fn len_hint(&self) -> Option<u64> {
        None
    }
    fn next_frame(&mut self, rgb: &mut [u8]) -> Option<(String, Result<()>)> {
        loop {
            // Ctrl-C while waiting for the camera ends the stream (reported as interrupted).
            if ivggt_cli::signal::stop_requested() {
                return None;
            }
            match self.full.recv_timeout(Duration::from_millis(100)) {
                Ok(shot) => {
                    let name = format!("capture#{:06}", self.n);
                    let r = preprocess::fit_rgb8(
                        Path::new(&name),
                        &shot.rgb,
                        shot.width,
                        shot.height,
                        self.target,
                        Mode::Crop,
                        self.h,
                        self.w,
                        rgb,
                    );
                    self.t = Some(shot.seconds);
                    self.n += 1;
                    let _ = self.empty.send(shot); // back to the camera for reuse
                    return Some((name, r.map(|_| ())));
                }
                Err(RecvTimeoutError::Timeout) => continue,
                Err(RecvTimeoutError::Disconnected) => return None, // the camera stopped
            }
        }
    }
    fn timestamp(&self) -> Option<f64> {
        self.t
    }
}

/// `run`'s stream options, parsed so that every option keeps its default.
#[derive(Parser)]
struct Options {
    #[command(flatten)]
    stream: ivggt_cli::cli::StreamArgs,
}

fn main() -> std::process::ExitCode {
    let args: Vec<String> = std::env::args().collect();
    let out = args.get(1).map(String::as_str).unwrap_or("capture_out");
    let frames: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(6);
    match capture_and_stream(Path::new(out), frames) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("capture_loop: error: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn capture_and_stream(out: &Path, frames: u64) -> Result<()> {
    // The camera delivers 252x168 frames; the model takes them at width 84 (84x56).
    let (cam_w, cam_h, target) = (252usize, 168usize, 84usize);
    let g = preprocess::geometry(cam_w, cam_h, target, Mode::Crop).map_err(Error::new)?;
    let (full_tx, full) = mpsc::sync_channel::<Shot>(2);
    let (empty, empty_rx) = mpsc::sync_channel::<Shot>(2);
    for _ in 0..2 {
        let _ = empty.send(Shot { rgb: vec![0; cam_w * cam_h * 3], width: cam_w, height: cam_h, seconds: 0.0 });
    }
    let start = Instant::now();
    let camera = std::thread::spawn(move || {
        for i in 0..frames {
            let Ok(mut shot) = empty_rx.recv() else { return };
            scene::render(i, frames, cam_w, cam_h, &mut shot.rgb);
            shot.seconds = start.elapsed().as_secs_f64();
            if full_tx.send(shot).is_err() {
                return;
            }
        }
    });
    let mut source = Capture { full, empty, h: g.frame_h, w: g.frame_w, target, n: 0, t: None };

    let weights = SynthWeights::new(&DEMO_CONFIG, 0);
    let w = &weights;
    let model = ivggt_core::model::StreamVggt::load(DEMO_CONFIG, &w)
        .map_err(|e| Error::new(format!("model: {e}")))?;
    let label = ModelLabel { name: "capture_loop (untrained demo model)".into(), bytes: model.weight_bytes(), file: None };
    let opts = Options::parse_from(["capture_loop", "--budget", "20000", "--force", "--no-progress-bar"]);
    let progress = ivggt_cli::progress::Progress::new(None, false);
    let s = ivggt_cli::run::stream(model, &label, &mut source, &opts.stream, out, &progress)?;
    let _ = camera.join();
    println!("{} frames of {}x{} written to {}", s.frames, s.height, s.width, out.display());
    Ok(())
}
