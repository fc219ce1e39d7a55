//! `Stream`: the state that carries one camera stream from frame to frame — the aggregator's
//! and the camera head's KV arenas, each layer's last diversity score, the budgets in force,
//! and counters — plus the sizes a caller must provide for it.

use super::{aggregator, camera_head, dino, dpt_head, workspace};
use crate::config::{ModelConfig, MAX_DEPTH};
use crate::error::{to_usize, Error, Result};
use crate::kv::arena::{aggregator_capacity, arena_bytes, camera_capacity, pool_pages, KvArena, KvDtype, PAGE_TOKENS};

/// How a stream is run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamOptions {
    /// Upstream's `total_budget`: KV tokens shared by all aggregator layers.
    pub total_budget: u64,
    /// KV tokens each camera-trunk block keeps (upstream keeps all, without bound).
    pub camera_budget: u64,
    pub kv_dtype: KvDtype,
    /// When the stream's length is known, the arenas are sized for no more than it can fill.
    pub max_frames: Option<u64>,
}

impl StreamOptions {
    /// Upstream's default budget, a 512-token camera memory (128 frames), f16 KV, endless.
    pub const DEFAULT: StreamOptions =
        StreamOptions { total_budget: 1_200_000, camera_budget: 512, kv_dtype: KvDtype::F16, max_frames: None };
}

impl Default for StreamOptions {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// Everything a caller allocates to run a stream of `h x w` frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamSizes {
    /// f32 elements of the per-frame workspace; `usize::MAX` when the options ask for more than
    /// this target can address (then [`Stream::new`] fails with `TooLarge`).
    pub workspace_f32: usize,
    pub kv_arena_bytes: u64,
    pub camera_arena_bytes: u64,
    /// Tokens the aggregator arena holds across all layers.
    pub kv_capacity_tokens: u64,
    pub camera_capacity_tokens: u64,
    /// Aggregator tokens per frame (the anchor size of every layer).
    pub frame_tokens: usize,
    /// True when `max_frames`, not the budget, bounded the aggregator arena.
    pub bounded_by_frames: bool,
}

const fn min(a: u64, b: u64) -> u64 {
    if a < b {
        a
    } else {
        b
    }
}

/// Sizes for `threads` workers (see [`StreamSizes`]).
pub const fn stream_sizes(cfg: &ModelConfig, h: usize, w: usize, threads: usize, opts: &StreamOptions) -> StreamSizes {
    let p = cfg.frame_tokens(h, w);
    let by_budget = aggregator_capacity(cfg.depth, opts.total_budget, p);
    let (kv_cap, bounded_by_frames) = match opts.max_frames {
        Some(n) => {
            let by_frames = (cfg.depth as u64 * p as u64).saturating_mul(if n == 0 { 1 } else { n });
            (min(by_budget, by_frames), by_frames < by_budget)
        }
        None => (by_budget, false),
    };
    let cam_cap = match opts.max_frames {
        Some(n) => min(
            camera_capacity(cfg, opts.camera_budget),
            (cfg.camera_trunk_depth as u64 * cfg.camera_iterations as u64).saturating_mul(if n == 0 { 1 } else { n }),
        ),
        None => camera_capacity(cfg, opts.camera_budget),
    };
    let max_layer = pool_pages(cfg.depth, kv_cap).saturating_mul(PAGE_TOKENS as u64);
    let kv_arena_bytes = arena_bytes(cfg.depth, cfg.num_heads, cfg.head_dim(), kv_cap, opts.kv_dtype);
    let camera_arena_bytes = arena_bytes(cfg.camera_trunk_depth, cfg.camera_num_heads, cfg.camera_head_dim(), cam_cap, opts.kv_dtype);
    // The workspace is summed in usize. Its u64-derived terms (about 2 f32 per cached token)
    // stay far from wrapping when each count is at most isize::MAX / 8, the most any
    // allocation can hold of them; past that (or with arenas beyond the address space, as the
    // published model's on a 32-bit target) no stream can exist, so report the impossible
    // size rather than truncate with `as usize`.
    let lim = (isize::MAX / 8) as u64;
    let addressable = kv_arena_bytes <= isize::MAX as u64 && camera_arena_bytes <= isize::MAX as u64;
    let workspace_f32 = if addressable && max_layer <= lim && opts.camera_budget <= lim {
        workspace_len(cfg, h, w, threads, max_layer as usize, opts.camera_budget as usize)
    } else {
        usize::MAX
    };
    StreamSizes {
        workspace_f32,
        kv_arena_bytes,
        camera_arena_bytes,
        kv_capacity_tokens: kv_cap,
        camera_capacity_tokens: cam_cap,
        frame_tokens: p,
        bounded_by_frames,
    }
}

/// Layers whose outputs the heads read, and the slot each is kept in.
pub(crate) const fn keep_slots(cfg: &ModelConfig) -> ([u8; MAX_DEPTH], usize) {
    const NONE: u8 = u8::MAX;
    let mut slots = [NONE; MAX_DEPTH];
    let mut n = 0;
    let mut i = 0;
    while i < 5 {
        let layer = if i < 4 { cfg.dpt_intermediate_layers[i] } else { cfg.depth - 1 };
        if layer < MAX_DEPTH && slots[layer] == NONE {
            slots[layer] = n as u8;
            n += 1;
        }
        i += 1;
    }
    (slots, n)
}

/// f32 elements of the per-frame workspace.
pub const fn workspace_len(cfg: &ModelConfig, h: usize, w: usize, threads: usize, max_layer_tokens: usize, camera_budget: usize) -> usize {
    let p = cfg.frame_tokens(h, w);
    let (_, kept) = keep_slots(cfg);
    let shared = kept * p * cfg.head_in_dim() + p * cfg.embed_dim;
    let phase = workspace::max(
        workspace::max(dino::scratch_len(cfg, h, w, threads), aggregator::scratch_len(cfg, h, w, threads, max_layer_tokens)),
        workspace::max(camera_head::scratch_len(cfg, threads, camera_budget), dpt_head::scratch_len(cfg, h, w, threads)),
    );
    shared + phase
}

/// The state of one stream.
pub struct Stream<'w> {
    pub(crate) cfg: ModelConfig,
    pub(crate) h: usize,
    pub(crate) w: usize,
    pub(crate) opts: StreamOptions,
    pub(crate) kv: KvArena<'w>,
    pub(crate) camera: KvArena<'w>,
    pub(crate) frames: u64,
    pub(crate) last_scores: [f32; MAX_DEPTH],
    pub(crate) budgets: [u64; MAX_DEPTH],
    pub(crate) tightened: u64,
    pub(crate) max_layer_tokens: usize,
}

impl<'w> Stream<'w> {
    /// A new stream of `h x w` frames whose KV caches live in the two regions (at least
    /// [`stream_sizes`]' `kv_arena_bytes` and `camera_arena_bytes`).
    pub fn new(cfg: &ModelConfig, h: usize, w: usize, opts: &StreamOptions, kv_region: &'w mut [u8], camera_region: &'w mut [u8]) -> Result<Self> {
        if let Some(what) = cfg.problem() {
            return Err(Error::Config { what });
        }
        check_frame_size(cfg, h, w)?;
        let sizes = stream_sizes(cfg, h, w, 1, opts);
        let p = sizes.frame_tokens as u64;
        let needed = cfg.depth as u64 * p;
        if opts.total_budget < needed {
            return Err(Error::BudgetTooSmall { budget: opts.total_budget, needed });
        }
        if opts.camera_budget < cfg.camera_iterations as u64 {
            return Err(Error::Config { what: "camera budget is smaller than one frame's refinement steps" });
        }
        let kv = KvArena::new(kv_region, cfg.depth, cfg.num_heads, cfg.head_dim(), sizes.kv_capacity_tokens, opts.kv_dtype)?;
        let camera = KvArena::new(
            camera_region,
            cfg.camera_trunk_depth.max(1),
            cfg.camera_num_heads,
            cfg.camera_head_dim(),
            sizes.camera_capacity_tokens,
            opts.kv_dtype,
        )?;
        let max_layer_tokens = to_usize(pool_pages(cfg.depth, sizes.kv_capacity_tokens) * PAGE_TOKENS as u64, "KV layer length")?;
        if sizes.workspace_f32 == usize::MAX {
            return Err(Error::TooLarge { what: "stream workspace" });
        }
        Ok(Stream {
            cfg: *cfg,
            h,
            w,
            opts: *opts,
            kv,
            camera,
            frames: 0,
            last_scores: [0.0; MAX_DEPTH],
            budgets: [0; MAX_DEPTH],
            tightened: 0,
            max_layer_tokens,
        })
    }

    /// Frames processed so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }
    pub fn options(&self) -> &StreamOptions {
        &self.opts
    }
    /// The per-layer budgets used for the last frame.
    pub fn budgets(&self) -> &[u64] {
        &self.budgets[..self.cfg.depth]
    }
    /// Each layer's average key score at its last eviction (0 before any).
    pub fn last_scores(&self) -> &[f32] {
        &self.last_scores[..self.cfg.depth]
    }
    /// Tokens in `layer`'s aggregator cache.
    pub fn cache_len(&self, layer: usize) -> usize {
        self.kv.len(layer)
    }
    /// The aggregator's KV arena, read-only: what each layer keeps (tests compare kept sets).
    pub fn kv_arena(&self) -> &KvArena<'w> {
        &self.kv
    }
    /// Tokens in camera-trunk block `block`'s cache.
    pub fn camera_cache_len(&self, block: usize) -> usize {
        self.camera.len(block)
    }
    /// Times a layer kept fewer tokens than its budget because the arena was full.
    pub fn tightened(&self) -> u64 {
        self.tightened
    }
    /// Tokens cached in all aggregator layers.
    pub fn kv_tokens(&self) -> usize {
        self.kv.total_len()
    }
    /// Pages in use and in total in the aggregator arena (each `PAGE_TOKENS` tokens).
    pub fn kv_pages(&self) -> (usize, usize) {
        (self.kv.used_pages(), self.kv.total_pages())
    }
    pub fn kv_capacity_tokens(&self) -> u64 {
        self.kv.total_pages() as u64 * PAGE_TOKENS as u64
    }
    /// Starts over: empties the caches and forgets the scores (the next frame is an anchor).
    pub fn reset(&mut self) {
        self.kv.reset();
        self.camera.reset();
        self.frames = 0;
        self.last_scores = [0.0; MAX_DEPTH];
        self.budgets = [0; MAX_DEPTH];
        self.tightened = 0;
    }
}

/// Frames must be whole patches, at least one.
pub(crate) fn check_frame_size(cfg: &ModelConfig, h: usize, w: usize) -> Result<()> {
    if h == 0 || w == 0 || !h.is_multiple_of(cfg.patch_size) || !w.is_multiple_of(cfg.patch_size) {
        return Err(Error::BadInput { what: "frame height and width must be positive multiples of the patch size" });
    }
    Ok(())
}
