//! The `ivggt` program as a library, so its pieces can be tested.
//!
//! `cli` (arguments) → `run` (the pipeline: `preprocess`, the core model, `output`) and `demo`
//! (synthetic model and frames through the same pipeline), `info`, `model` (opening files);
//! `atomic` (crash-safe file writes), `progress`, `exec` (the thread pool), `error`; `view` (the
//! offline HTML viewer page of a run's output); `source` (where frames come from: folders, video
//! through ffmpeg, stdin streams).
pub mod atomic;
pub mod cli;
pub mod compute;
pub mod cpu;
pub mod demo;
pub mod error;
pub mod exec;
pub mod info;
pub mod memory;
pub mod model;
pub mod output;
pub mod preprocess;
pub mod profile;
pub mod progress;
pub mod run;
pub mod signal;
pub mod source;
pub mod view;

use cli::{Cli, Command, DtypeArg};
use error::{Error, Result};
use std::io::Write;

fn print_summary(s: &output::summary::Summary, out: &std::path::Path) {
    let _ = writeln!(
        std::io::stdout(),
        "wrote {} frame(s) of {}x{} to {} (latency min/median/max {:.1}/{:.1}/{:.1} ms, KV arena {} bytes, bound by {}, {} cloud points)",
        s.frames,
        s.height,
        s.width,
        out.display(),
        s.latency.min_ms,
        s.latency.median_ms,
        s.latency.max_ms,
        s.arena.kv_bytes,
        s.arena.bound,
        s.cloud_points
    );
    if let Some(t) = &s.stages {
        let _ = write!(std::io::stdout(), "{}", t.table());
    }
}

/// Runs one command.
pub fn dispatch(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Run(a) => {
            let s = run::run(&a)?;
            print_summary(&s, &a.output);
        }
        Command::Demo(a) => {
            let s = demo::run(&a)?;
            print_summary(&s, &a.output);
        }
        Command::Info(a) => {
            let r = info::report(&a)?;
            let _ = std::io::stdout().write_all(r.as_bytes());
        }
        Command::Convert(a) => {
            let dtype = match a.dtype {
                DtypeArg::F32 => ivggt_quant::TargetDtype::F32,
                DtypeArg::F16 => ivggt_quant::TargetDtype::F16,
                DtypeArg::I8 => ivggt_quant::TargetDtype::I8,
            };
            let cfg = a.config.as_deref().map(model::read_config).transpose()?;
            let r = ivggt_quant::convert_with_config(&a.input, &a.output, dtype, cfg.as_ref()).map_err(|e| Error::new(e.to_string()))?;
            let _ = write!(std::io::stdout(), "{r}");
        }
        Command::Eval(a) => {
            ivggt_eval::cli::run(&a).map_err(|e| Error::new(e.to_string()))?;
        }
        Command::View(a) => view::print_report(&view::run(&a)?),
    }
    Ok(())
}
