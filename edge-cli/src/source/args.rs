//! The `run` options that concern where frames come from and how fast: `--ffmpeg`, `--follow`,
//! `--idle-timeout`, `--stride`, `--realtime` (flattened into `ivggt run`'s arguments).

use clap::Args;
use std::path::PathBuf;

#[derive(Debug, Clone, Default, Args)]
pub struct LiveArgs {
    /// The ffmpeg program that decodes video files, cameras and URLs (default: `ffmpeg` on PATH).
    #[arg(long, value_name = "PATH")]
    pub ffmpeg: Option<PathBuf>,
    /// Keep watching the input folder: process new files in name order as they appear, until
    /// Ctrl-C / SIGTERM or --idle-timeout.
    #[arg(long)]
    pub follow: bool,
    /// End the stream (as complete) after SECONDS without a new frame (--follow and live inputs).
    #[arg(long, value_name = "SECONDS", value_parser = parse_seconds)]
    pub idle_timeout: Option<f64>,
    /// Take every Nth frame of the source (the first, the N+1st, ...).
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    pub stride: u64,
    /// When inference falls behind a live source, drop frames and always take the latest
    /// (summary.json counts them as dropped_frames); a video file is read at its own frame rate.
    #[arg(long)]
    pub realtime: bool,
}

fn parse_seconds(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("`{s}` is not a positive number of seconds")),
    }
}
