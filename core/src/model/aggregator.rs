//! `Aggregator`: alternating attention over the stream. Each of its `depth` layers is a frame
//! block (the frame's tokens attend to each other) followed by a global block (they attend to
//! the layer's KV cache: the anchor frame plus the kept tokens of every earlier frame, and
//! themselves). Both use QK-norm and 2D RoPE on the patch grid; special tokens sit at (0, 0),
//! patches at (row + 1, column + 1).
//!
//! A layer's output is the frame block's and the global block's outputs concatenated
//! (`P x 2C`); only the layers the heads read are kept.

use super::block::{Block, BlockScratch, BlockShape, KvTarget, Rope};
use super::workspace::Bump;
use crate::config::{ModelConfig, MAX_DEPTH};
use crate::error::{Error, Result};
use crate::kernels::rope::{rope_table_len, try_rope_table};
use crate::kv::arena::KvArena;
use crate::kv::evict::{evict_scratch_len_par, Update};
use crate::parallel::{for_row_chunks, Parallel};
use crate::profile::{Profile, Stage};
use crate::weights::Loader;

pub struct Aggregator<'a> {
    camera_token: &'a [f32],
    register_token: &'a [f32],
    frame_blocks: heapless::Vec<Block<'a>, MAX_DEPTH>,
    global_blocks: heapless::Vec<Block<'a>, MAX_DEPTH>,
    cfg: ModelConfig,
}

pub const fn block_shape(cfg: &ModelConfig) -> BlockShape {
    BlockShape { dim: cfg.embed_dim, heads: cfg.num_heads, hidden: cfg.mlp_hidden(), qk_norm: cfg.qk_norm, eps: 1e-5 }
}

/// Largest RoPE position of an `h x w` frame.
const fn max_pos(cfg: &ModelConfig, h: usize, w: usize) -> usize {
    let (gh, gw) = cfg.patch_grid(h, w);
    if gh > gw {
        gh
    } else {
        gw
    }
}

/// Scratch for [`Aggregator::forward`] when a layer may hold `max_layer_tokens` tokens.
pub const fn scratch_len(cfg: &ModelConfig, h: usize, w: usize, threads: usize, max_layer_tokens: usize) -> usize {
    let p = cfg.frame_tokens(h, w);
    // One eviction scratch per task: the heads are evicted in parallel.
    let evict = evict_scratch_len_par(max_layer_tokens, p, cfg.head_dim(), threads);
    p * cfg.embed_dim // the frame block's output, kept for the concatenation
        + rope_table_len(cfg.head_dim(), max_pos(cfg, h, w))
        + super::block::block_scratch_len(&block_shape(cfg), p, threads, evict)
}

/// What the aggregator needs from the stream for one frame.
pub struct LayerCaches<'k, 'w> {
    pub arena: &'k mut KvArena<'w>,
    /// Upstream's budget of each layer for this frame.
    pub budgets: &'k [u64],
    /// Each layer's average key score at its last eviction; updated in place.
    pub last_scores: &'k mut [f32],
    pub first_frame: bool,
    /// Counts layers whose target the pool could not honour.
    pub tightened: &'k mut u64,
}

impl<'a> Aggregator<'a> {
    /// The frame blocks, then the global blocks, for packing (`model::packing`).
    pub(crate) fn blocks_mut(&mut self) -> impl Iterator<Item = &mut Block<'a>> {
        self.frame_blocks.iter_mut().chain(self.global_blocks.iter_mut())
    }

    pub fn load(l: &Loader<'_, 'a>, cfg: &ModelConfig) -> Result<Self> {
        let c = cfg.embed_dim;
        let mut frame_blocks = heapless::Vec::new();
        let mut global_blocks = heapless::Vec::new();
        for i in 0..cfg.depth {
            let f = Block::load(&l.pp("frame_blocks").pp(i), block_shape(cfg))?;
            let g = Block::load(&l.pp("global_blocks").pp(i), block_shape(cfg))?;
            frame_blocks.push(f).map_err(|_| Error::Config { what: "depth exceeds MAX_DEPTH" })?;
            global_blocks.push(g).map_err(|_| Error::Config { what: "depth exceeds MAX_DEPTH" })?;
        }
        Ok(Aggregator {
            camera_token: l.f32("camera_token", &[1, 2, 1, c])?,
            register_token: l.f32("register_token", &[1, 2, cfg.num_register_tokens, c])?,
            frame_blocks,
            global_blocks,
            cfg: *cfg,
        })
    }

    /// Runs every layer on `x` (`P x C`: DINOv2's output, whose first `1 + R` rows are replaced
    /// by this frame's camera and register tokens). Layers with a `slot` are kept, concatenated
    /// (`P x 2C`), in that slot of `kept`; `tap` sees every layer's two outputs.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        par: &dyn Parallel,
        x: &mut [f32],
        h: usize,
        w: usize,
        caches: LayerCaches<'_, '_>,
        kept: &mut [f32],
        slot: &dyn Fn(usize) -> Option<usize>,
        tap: &mut super::LayerTap<'_>,
        ws: &mut Bump<'_>,
        threads: usize,
        max_layer_tokens: usize,
        prof: &mut Profile<'_>,
    ) -> Result<()> {
        let cfg = &self.cfg;
        let c = cfg.embed_dim;
        let special = cfg.special_tokens();
        let (_, gw) = cfg.patch_grid(h, w);
        let p = cfg.frame_tokens(h, w);
        let which = if caches.first_frame { 0 } else { 1 };
        let r = cfg.num_register_tokens;
        x[..c].copy_from_slice(&self.camera_token[which * c..(which + 1) * c]);
        x[c..special * c].copy_from_slice(&self.register_token[which * r * c..(which + 1) * r * c]);

        let saved = ws.take(p * c)?;
        let mp = max_pos(cfg, h, w);
        let table = ws.take(rope_table_len(cfg.head_dim(), mp))?;
        try_rope_table(cfg.rope_freq, cfg.head_dim(), mp, table)?;
        let pos = move |t: usize| if t < special { (0, 0) } else { ((t - special) / gw + 1, (t - special) % gw + 1) };
        let rope = Rope { table, pos: &pos };
        let evict = evict_scratch_len_par(max_layer_tokens, p, cfg.head_dim(), threads);
        let mut s = BlockScratch::carve(ws, &block_shape(cfg), p, threads, evict)?;

        let LayerCaches { arena, budgets, last_scores, tightened, .. } = caches;
        for layer in 0..cfg.depth {
            let m = prof.start();
            self.frame_blocks[layer].forward(par, x, p, Some(&rope), KvTarget::Own, &mut s)?;
            // The copies are split over the executor too: serial, they idled a core ~0.5%.
            for_row_chunks(par, saved, c, &|rows, d| d.copy_from_slice(&x[rows.start * c..rows.end * c]));
            prof.stop(Stage::FrameBlocks, m);
            let target = usize::try_from(budgets[layer]).unwrap_or(usize::MAX);
            let kv = KvTarget::Cache { arena: &mut *arena, layer, anchor: p, target };
            const NESTED: [Stage; 2] = [Stage::GlobalAttention, Stage::GlobalEviction];
            let (m, nested) = (prof.start(), prof.ticks_of(&NESTED));
            let up = self.global_blocks[layer].forward_profiled(par, x, p, Some(&rope), kv, &mut s, prof)?;
            if let Some(Update { score, tightened: t }) = up {
                if let Some(sc) = score {
                    last_scores[layer] = sc;
                }
                *tightened += t as u64;
            }
            if let Some(k) = slot(layer) {
                let out = &mut kept[k * p * 2 * c..(k + 1) * p * 2 * c];
                let (saved, x) = (&*saved, &*x);
                for_row_chunks(par, out, 2 * c, &|rows, o| {
                    for (i, t) in rows.enumerate() {
                        o[i * 2 * c..i * 2 * c + c].copy_from_slice(&saved[t * c..(t + 1) * c]);
                        o[i * 2 * c + c..(i + 1) * 2 * c].copy_from_slice(&x[t * c..(t + 1) * c]);
                    }
                });
            }
            prof.stop_excluding(Stage::GlobalBlocks, m, &NESTED, nested);
            tap(layer, saved, &x[..p * c]);
        }
        Ok(())
    }
}
