//! `--profile`: where a run's time goes, per stage — the program's own stages (preprocessing,
//! writing outputs) around the core's ([`ivggt_core::profile`]), reported in `summary.json`
//! under `"stages"` and as a table at the end. Off, nothing is timed beyond the frame latency.

use ivggt_core::profile::{Clock, Mark, Profile, Stage};
use serde::Serialize;
use std::time::Instant;

/// Nanoseconds since the clock was made (`Instant`, monotonic).
pub struct StdClock(Instant);

impl StdClock {
    pub fn new() -> Self {
        StdClock(Instant::now())
    }
}

impl Default for StdClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for StdClock {
    fn now(&self) -> u64 {
        u64::try_from(self.0.elapsed().as_nanos()).unwrap_or(u64::MAX)
    }
    fn ticks_per_second(&self) -> u64 {
        1_000_000_000
    }
}

/// The program's stages around the model's.
#[derive(Debug, Clone, Copy)]
pub enum CliStage {
    /// Reading, decoding and resizing a frame, and laying it out for the model.
    Preprocess,
    /// The model's time outside its own stages (layer budgets, token set-up).
    ModelOther,
    /// The frame's maps, its camera line, the cloud update and the periodic snapshots.
    WriteOutputs,
}

const CLI_STAGES: usize = 3;

/// One run's per-stage totals.
pub struct StageTimes<'c> {
    core: Profile<'c>,
    cli: [u64; CLI_STAGES],
    frames: u64,
}

/// One row of the report.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StageRow {
    pub stage: &'static str,
    pub total_ms: f64,
    /// Fraction of the sum over all stages (0..1).
    pub share: f64,
    pub ms_per_frame: f64,
}

/// `summary.json`'s `"stages"`: rows in the order a frame runs them.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StageReport {
    pub frames: u64,
    pub total_ms: f64,
    pub rows: Vec<StageRow>,
}

impl<'c> StageTimes<'c> {
    /// Timing with `clock`, or nothing at all with `None`.
    pub fn new(clock: Option<&'c dyn Clock>) -> Self {
        let core = match clock {
            Some(c) => Profile::new(c),
            None => Profile::off(),
        };
        StageTimes { core, cli: [0; CLI_STAGES], frames: 0 }
    }
    pub fn is_on(&self) -> bool {
        self.core.is_on()
    }
    pub fn start(&self) -> Mark {
        self.core.start()
    }
    /// The model's profile, for `forward_frame_profiled`.
    pub fn core(&mut self) -> &mut Profile<'c> {
        &mut self.core
    }
    /// Adds the time since `m` to one of the program's stages.
    pub fn stop(&mut self, stage: CliStage, m: Mark) {
        if self.is_on() {
            self.cli[stage as usize] = self.cli[stage as usize].saturating_add(self.core.start().ticks_since(m));
        }
    }
    /// Closes the model's span that started at `m`: what its stages did not cover is
    /// [`CliStage::ModelOther`]. `before` is [`model_ticks`](Self::model_ticks) at `m`.
    pub fn stop_model(&mut self, m: Mark, before: u64) {
        if self.is_on() {
            let span = self.core.start().ticks_since(m);
            let inside = self.model_ticks().saturating_sub(before);
            self.cli[CliStage::ModelOther as usize] += span.saturating_sub(inside);
            self.frames += 1;
        }
    }
    /// The model stages' ticks so far.
    pub fn model_ticks(&self) -> u64 {
        self.core.ticks_of(&Stage::ALL)
    }

    /// The report, `None` when profiling is off.
    pub fn report(&self) -> Option<StageReport> {
        if !self.is_on() {
            return None;
        }
        let ms = |t: u64| t as f64 * 1e3 / self.core.ticks_per_second().max(1) as f64;
        let mut ticks: Vec<(&'static str, u64)> = vec![("preprocessing", self.cli[CliStage::Preprocess as usize])];
        ticks.extend(Stage::ALL.iter().map(|s| (s.name(), self.core.ticks(*s))));
        ticks.push(("model_other", self.cli[CliStage::ModelOther as usize]));
        ticks.push(("writing_outputs", self.cli[CliStage::WriteOutputs as usize]));
        let total: u64 = ticks.iter().map(|(_, t)| *t).sum();
        let frames = self.frames.max(1) as f64;
        let rows = ticks
            .into_iter()
            .map(|(stage, t)| StageRow {
                stage,
                total_ms: ms(t),
                share: if total == 0 { 0.0 } else { t as f64 / total as f64 },
                ms_per_frame: ms(t) / frames,
            })
            .collect();
        Some(StageReport { frames: self.frames, total_ms: ms(total), rows })
    }
}

impl StageReport {
    /// The report as an aligned text table.
    pub fn table(&self) -> String {
        let mut s = format!("{:<18} {:>12} {:>7} {:>12}\n", "stage", "total ms", "share", "ms/frame");
        for r in &self.rows {
            s += &format!("{:<18} {:>12.1} {:>6.1}% {:>12.1}\n", r.stage, r.total_ms, r.share * 100.0, r.ms_per_frame);
        }
        s += &format!("{:<18} {:>12.1} {:>6.1}% {:>12.1}\n", "total", self.total_ms, 100.0, self.total_ms / self.frames.max(1) as f64);
        s
    }
}
