//! `ivggt demo`: no files needed. A small deterministic model with UNTRAINED weights
//! ([`weights`]) and a synthetic textured room seen from a moving camera ([`scene`]), streamed
//! through the same pipeline as `ivggt run` (including the same preprocessing: frames are
//! rendered at three times the size and resized like photos), writing the same files.

pub mod scene;
pub mod weights;

use crate::cli::DemoArgs;
use crate::error::{Error, Result};
use crate::output::summary::Summary;
use crate::preprocess::{self, Geometry, Mode};
use crate::run::{FrameSource, ModelLabel};
use ivggt_core::model::StreamVggt;
use ivggt_core::ModelConfig;

/// Frames of the synthetic room, rendered at 3x and preprocessed to `width`.
pub struct DemoSource {
    n: u64,
    i: u64,
    g: Geometry,
    render: Vec<u8>,
}

impl DemoSource {
    pub fn new(frames: u64, width: usize) -> Result<Self> {
        if width == 0 || !width.is_multiple_of(preprocess::PATCH) {
            return Err(Error::new(format!(
                "--width {width}: must be a positive multiple of {}",
                preprocess::PATCH
            )));
        }
        let h = (preprocess::round_half_even(width as f64 * 2.0 / 3.0 / 14.0) as usize).max(1) * 14;
        let (rw, rh) = (3 * width, 3 * h);
        let g = preprocess::geometry(rw, rh, width, Mode::Crop).map_err(Error::new)?;
        Ok(DemoSource {
            n: frames,
            i: 0,
            g,
            render: vec![0; rw * rh * 3],
        })
    }
}

impl FrameSource for DemoSource {
    fn frame_size(&self) -> (usize, usize) {
        (self.g.frame_h, self.g.frame_w)
    }
    fn len_hint(&self) -> Option<u64> {
        Some(self.n)
    }
    fn next_frame(&mut self, rgb: &mut [u8]) -> Option<(String, Result<()>)> {
        if self.i >= self.n {
            return None;
        }
        let g = self.g;
        scene::render(self.i, self.n, g.src_w, g.src_h, &mut self.render);
        let resized =
            preprocess::resize_rgb8(&self.render, g.src_w, g.src_h, g.resize_w, g.resize_h);
        preprocess::place(&resized, &g, g.frame_h, g.frame_w, rgb);
        let name = format!("room_{:06}", self.i);
        self.i += 1;
        Some((name, Ok(())))
    }
}

/// The demo's configuration: the golden vectors' tiny model.
pub const DEMO_CONFIG: ModelConfig = ModelConfig::TINY;

/// `ivggt demo`.
pub fn run(args: &DemoArgs) -> Result<Summary> {
    crate::memory::program_bytes();
    if args.frames == 0 {
        return Err(Error::new("--frames 0: nothing to render"));
    }
    let mut src = DemoSource::new(args.frames, args.width)?;
    let w = weights::SynthWeights::new(&DEMO_CONFIG, args.seed);
    let sw = &w;
    let model =
        StreamVggt::load(DEMO_CONFIG, &sw).map_err(|e| Error::new(format!("demo model: {e}")))?;
    let progress = crate::progress::Progress::new(Some(args.frames), !args.stream.no_progress_bar);
    progress.note(&format!(
        "demo: {} frames of a synthetic room at {}x{}, tiny model with UNTRAINED weights (seed {}): the outputs show the pipeline, not a reconstruction",
        args.frames,
        src.frame_size().0,
        src.frame_size().1,
        args.seed
    ));
    let label = ModelLabel {
        name: format!("demo (untrained, seed {})", args.seed),
        bytes: model.weight_bytes(),
        file: None,
    };
    let r = crate::run::stream(
        model,
        &label,
        &mut src,
        &args.stream,
        &args.output,
        &progress,
    );
    progress.finish();
    r
}
