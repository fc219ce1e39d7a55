//! Per-stage timing of a frame: where [`StreamVggt::forward_frame_profiled`] spends its time.
//!
//! The core has no clock of its own: the caller plugs one in through [`Clock`] (the CLI reads
//! `std::time::Instant`, bare metal may read a cycle counter). Without a clock ([`Profile::off`])
//! every probe is one untaken branch, so profiling costs nothing when it is not asked for.
//!
//! Stages are exclusive: a global block's attention and eviction are not also counted in
//! [`Stage::GlobalBlocks`], so the stages of a frame add up to the frame.
//!
//! [`StreamVggt::forward_frame_profiled`]: crate::model::StreamVggt::forward_frame_profiled

/// A monotonic time source in caller-defined ticks.
pub trait Clock: Sync {
    /// The current time; only differences are used.
    fn now(&self) -> u64;
    /// Ticks in one second (for turning totals into milliseconds).
    fn ticks_per_second(&self) -> u64;
}

/// A part of a frame, in the order the frame runs them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// DINOv2: patch embedding and its 24 blocks.
    Dino,
    /// The aggregator's frame-attention blocks (with the copies that keep their outputs).
    FrameBlocks,
    /// The aggregator's global blocks without their attention and eviction (norms, the qkv,
    /// projection and MLP products, RoPE).
    GlobalBlocks,
    /// The global blocks' attention against the KV memory.
    GlobalAttention,
    /// The global blocks' KV update: appending the frame and the key-diversity eviction.
    GlobalEviction,
    CameraHead,
    DepthHead,
    PointHead,
}

impl Stage {
    pub const COUNT: usize = 8;
    pub const ALL: [Stage; Stage::COUNT] = [
        Stage::Dino,
        Stage::FrameBlocks,
        Stage::GlobalBlocks,
        Stage::GlobalAttention,
        Stage::GlobalEviction,
        Stage::CameraHead,
        Stage::DepthHead,
        Stage::PointHead,
    ];

    /// A stable identifier (the keys of the CLI's `summary.json` `"stages"`).
    pub const fn name(self) -> &'static str {
        match self {
            Stage::Dino => "dino",
            Stage::FrameBlocks => "frame_blocks",
            Stage::GlobalBlocks => "global_blocks",
            Stage::GlobalAttention => "global_attention",
            Stage::GlobalEviction => "global_eviction",
            Stage::CameraHead => "camera_head",
            Stage::DepthHead => "depth_head",
            Stage::PointHead => "point_head",
        }
    }
}

/// A probe's start time (0 when profiling is off).
#[derive(Debug, Clone, Copy)]
pub struct Mark(u64);

impl Mark {
    /// Ticks from `earlier` to this mark.
    pub fn ticks_since(self, earlier: Mark) -> u64 {
        self.0.saturating_sub(earlier.0)
    }
}

/// Ticks and probe counts per stage, accumulated over as many frames as the caller likes.
pub struct Profile<'c> {
    clock: Option<&'c dyn Clock>,
    ticks: [u64; Stage::COUNT],
    calls: [u64; Stage::COUNT],
}

impl<'c> Profile<'c> {
    /// Profiling with `clock`.
    pub fn new(clock: &'c dyn Clock) -> Self {
        Profile { clock: Some(clock), ticks: [0; Stage::COUNT], calls: [0; Stage::COUNT] }
    }
    /// No profiling: probes do nothing.
    pub const fn off() -> Profile<'static> {
        Profile { clock: None, ticks: [0; Stage::COUNT], calls: [0; Stage::COUNT] }
    }
    pub fn is_on(&self) -> bool {
        self.clock.is_some()
    }
    /// The clock's ticks per second (0 when off).
    pub fn ticks_per_second(&self) -> u64 {
        self.clock.map_or(0, |c| c.ticks_per_second())
    }

    #[inline]
    pub fn start(&self) -> Mark {
        Mark(self.clock.map_or(0, |c| c.now()))
    }
    /// Adds the time since `m` to `stage`.
    #[inline]
    pub fn stop(&mut self, stage: Stage, m: Mark) {
        if let Some(c) = self.clock {
            let i = stage as usize;
            self.ticks[i] = self.ticks[i].saturating_add(c.now().saturating_sub(m.0));
            self.calls[i] += 1;
        }
    }
    /// Like [`stop`](Self::stop), minus the ticks `inner` stages gained since `before` (their
    /// [`ticks_of`](Self::ticks_of) sum at `m`), which were timed inside this span.
    #[inline]
    pub(crate) fn stop_excluding(&mut self, stage: Stage, m: Mark, inner: &[Stage], before: u64) {
        if let Some(c) = self.clock {
            let span = c.now().saturating_sub(m.0);
            let nested = self.ticks_of(inner).saturating_sub(before);
            let i = stage as usize;
            self.ticks[i] = self.ticks[i].saturating_add(span.saturating_sub(nested));
            self.calls[i] += 1;
        }
    }
    /// The summed ticks of `stages`.
    pub fn ticks_of(&self, stages: &[Stage]) -> u64 {
        stages.iter().map(|s| self.ticks[*s as usize]).fold(0, u64::saturating_add)
    }
    /// Ticks spent in `stage` so far.
    pub fn ticks(&self, stage: Stage) -> u64 {
        self.ticks[stage as usize]
    }
    /// How many spans of `stage` were timed so far.
    pub fn calls(&self, stage: Stage) -> u64 {
        self.calls[stage as usize]
    }
    /// Forgets the totals (the clock stays).
    pub fn reset(&mut self) {
        self.ticks = [0; Stage::COUNT];
        self.calls = [0; Stage::COUNT];
    }
}
