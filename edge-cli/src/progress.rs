//! Progress: an indicatif bar (frames/s, latency, KV occupancy) when stderr is a terminal,
//! one plain line per frame otherwise. Notes go through here so they do not tear the bar.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;
use std::time::Instant;

pub struct Progress {
    bar: Option<ProgressBar>,
    total: Option<u64>,
    start: Instant,
}

/// What one finished frame reports.
pub struct FrameReport<'a> {
    pub index: u64,
    pub file: &'a str,
    pub latency_ms: f64,
    pub kv_tokens: u64,
    pub kv_capacity: u64,
}

impl Progress {
    pub fn new(total: Option<u64>, allow_bar: bool) -> Self {
        let bar = (allow_bar && std::io::stderr().is_terminal()).then(|| {
            let b = match total {
                Some(n) => ProgressBar::with_draw_target(Some(n), ProgressDrawTarget::stderr()),
                None => ProgressBar::with_draw_target(None, ProgressDrawTarget::stderr()),
            };
            let style = ProgressStyle::with_template(
                "{bar:30.cyan/blue} {pos}/{len} frames  {msg}  [{elapsed_precise}]",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar());
            b.set_style(style);
            b
        });
        Progress {
            bar,
            total,
            start: Instant::now(),
        }
    }

    pub fn note(&self, msg: &str) {
        match &self.bar {
            Some(b) => b.println(format!("ivggt: note: {msg}")),
            None => eprintln!("ivggt: note: {msg}"),
        }
    }

    pub fn frame(&self, r: &FrameReport<'_>) {
        let done = r.index + 1;
        let fps = done as f64 / self.start.elapsed().as_secs_f64().max(1e-9);
        let occ = 100.0 * r.kv_tokens as f64 / r.kv_capacity.max(1) as f64;
        let kv = format!("KV {}/{} tokens ({occ:.0}%)", r.kv_tokens, r.kv_capacity);
        match &self.bar {
            Some(b) => {
                b.set_position(done);
                b.set_message(format!("{fps:.2} frames/s  {:.1} ms  {kv}", r.latency_ms));
            }
            None => {
                let of = self.total.map(|t| format!("/{t}")).unwrap_or_default();
                eprintln!(
                    "frame {done}{of} {}: {:.1} ms, {fps:.2} frames/s, {kv}",
                    r.file, r.latency_ms
                );
            }
        }
    }

    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}
