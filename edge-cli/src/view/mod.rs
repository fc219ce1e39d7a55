//! `ivggt view OUT`: one self-contained HTML page showing a run — the cloud, the cameras as
//! frustums along the trajectory, and the previews on a frame timeline — that works offline,
//! opened from disk. [`scene`] gathers what to show from the output folder; [`page`] writes it
//! into the page with its renderer.
//!
//! The renderer is our own (`viewer.js`, WebGL 1, ~400 lines) rather than an embedded library:
//! it needs only points, lines, an orbit camera and a few sliders, and so stays small (three.js
//! alone would add ~600 kB and a vendored licence), has no network or module loading to break
//! when opened from `file://`, and runs on SwiftShader's software WebGL in CI.

pub mod page;
pub mod scene;

use crate::error::Result;
use clap::Args;
use std::path::PathBuf;

#[derive(Debug, Clone, Args)]
pub struct ViewArgs {
    /// Output folder of `ivggt run` or `ivggt demo` (finished, or still running).
    #[arg(value_name = "OUT")]
    pub out: PathBuf,
    /// The page to write (default: OUT/view.html).
    #[arg(long, short = 'o', value_name = "FILE.html")]
    pub output: Option<PathBuf>,
    /// Most points in the page (every frame's pixels are taken at one even stride).
    #[arg(long, value_name = "N", default_value_t = 500_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub points: u64,
    /// Most previews embedded for the timeline (evenly spaced over the frames; 0: none).
    #[arg(long, value_name = "N", default_value_t = 100)]
    pub previews: usize,
}

/// What `view` wrote.
#[derive(Debug)]
pub struct ViewReport {
    pub path: PathBuf,
    pub bytes: usize,
    pub frames: usize,
    pub points: usize,
    pub stride: u64,
    pub cameras: usize,
    pub previews: usize,
    pub notes: Vec<String>,
}

/// `ivggt view`.
pub fn run(a: &ViewArgs) -> Result<ViewReport> {
    let s = scene::gather(&a.out, a.points, a.previews)?;
    let summary = page::read_summary(&a.out)?;
    let html = page::render(&s, summary.as_ref());
    let path = a.output.clone().unwrap_or_else(|| a.out.join("view.html"));
    crate::atomic::write_bytes(&path, html.as_bytes())?;
    let mut notes = Vec::new();
    match s.coloring {
        Some(scene::Coloring::Height) => notes.push(format!(
            "{} has no previews (run with --preview): points are coloured by height",
            a.out.display()
        )),
        Some(scene::Coloring::Mixed) => notes
            .push("some frames have no preview: their points are coloured by height".to_string()),
        _ => {}
    }
    Ok(ViewReport {
        path,
        bytes: html.len(),
        frames: s.frames.len(),
        points: s.positions.len(),
        stride: s.stride,
        cameras: s.cameras.len(),
        previews: s.previews.len(),
        notes,
    })
}

/// Prints what `view` wrote (notes to stderr).
pub fn print_report(r: &ViewReport) {
    for n in &r.notes {
        eprintln!("ivggt: note: {n}");
    }
    println!(
        "wrote {} ({:.1} MB): {} point(s) from {} frame(s) (every {} pixel(s)), {} camera(s), {} preview(s)",
        r.path.display(),
        r.bytes as f64 / 1e6,
        r.points,
        r.frames,
        r.stride,
        r.cameras,
        r.previews
    );
}
