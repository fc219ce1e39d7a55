//! `KvArena`: one caller-provided region holding the KV caches of all layers of one attention
//! stack, as a pool of fixed-size pages.
//!
//! Why pages: upstream's layer budgets move every frame (a softmax of diversity scores), so a
//! fixed slice per layer would have to reserve every layer's worst case. Pages are handed out
//! and returned as layers grow and shrink, and the pool only has to cover the sum of what all
//! layers hold at once. The blockwise attention iterates a layer's pages in order.
//!
//! Page layout (`PAGE_TOKENS` tokens, all heads): `[K: heads x PAGE_TOKENS x head_dim]` then
//! `[V: same]`, head-major so one head of one page is a contiguous block. int8 pages keep one
//! f32 scale per row (one head of one token) in a parallel array, `2 x heads x PAGE_TOKENS` per
//! page in the same order, so the row at element `o` of the page data has scale `o / head_dim`.

use crate::error::{to_usize, Error, Result};
use crate::kernels::attention::{KvBlock, KvBlocks, KvData};
use crate::kernels::kv_int8::{dequantise_row, quantise_row};
use crate::parallel::SharedMut;
use half::{f16, slice::HalfFloatSliceExt};

/// Tokens per page.
pub const PAGE_TOKENS: usize = 64;
/// Most layers one arena can hold.
pub const MAX_LAYERS: usize = 48;
/// Longest int8 row [`KvArena::as_stored`] quantises on the stack (heads are 64 wide in every
/// configuration; [`KvArena::new`] refuses int8 arenas with longer heads).
const MAX_ROW: usize = 256;
/// Alignment slack added to every region size, so a `[u8; N]` static of any alignment works.
const ALIGN_SLACK: u64 = 64;

/// Storage type of cached keys and values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KvDtype {
    F32,
    F16,
    /// Symmetric int8 with an f32 scale per (token, head) row.
    I8,
}

impl KvDtype {
    /// Bytes of one stored K or V element (int8's scales are counted by [`page_bytes`]).
    pub const fn size(self) -> u64 {
        match self {
            KvDtype::F32 => 4,
            KvDtype::F16 => 2,
            KvDtype::I8 => 1,
        }
    }
}

/// Bytes of one page of `heads x head_dim` keys and values: the elements, and for int8 one f32
/// scale per (token, head) row of K and of V.
pub const fn page_bytes(heads: usize, head_dim: usize, dtype: KvDtype) -> u64 {
    let rows = (2 * PAGE_TOKENS as u64).saturating_mul(heads as u64);
    let data = rows.saturating_mul(head_dim as u64).saturating_mul(dtype.size());
    match dtype {
        KvDtype::I8 => data.saturating_add(rows.saturating_mul(4)),
        _ => data,
    }
}

/// Pages in a pool that must hold `capacity_tokens` tokens spread over `layers` layers: every
/// layer may leave its last page partly empty.
pub const fn pool_pages(layers: usize, capacity_tokens: u64) -> u64 {
    capacity_tokens.div_ceil(PAGE_TOKENS as u64).saturating_add(layers as u64)
}

/// Bytes of an arena region for `layers` layers of `heads x head_dim` keys holding
/// `capacity_tokens` tokens in all: page data (with int8's scales), the per-layer page tables
/// and the free list (u32 each), and slack for alignment. Computed in u64 so that 32-bit targets see the true size (the published
/// model's is ~4.9 GB); saturates at `u64::MAX` (no region is that large) rather than wrapping
/// to a small size for absurd budgets.
pub const fn arena_bytes(layers: usize, heads: usize, head_dim: usize, capacity_tokens: u64, dtype: KvDtype) -> u64 {
    let pages = pool_pages(layers, capacity_tokens);
    pages
        .saturating_mul(page_bytes(heads, head_dim, dtype))
        .saturating_add(pages.saturating_mul(4 * (layers as u64 + 1)))
        .saturating_add(ALIGN_SLACK)
}

/// Token capacity of the aggregator's arena for a total budget: the budget (never less than the
/// anchor frame in every layer) plus one frame in flight.
pub const fn aggregator_capacity(depth: usize, total_budget: u64, frame_tokens: usize) -> u64 {
    let anchors = depth as u64 * frame_tokens as u64;
    let base = if total_budget > anchors { total_budget } else { anchors };
    base.saturating_add(frame_tokens as u64)
}

/// Bytes of the aggregator's KV arena: `kv_arena_bytes(&CFG, BUDGET, FRAME_TOKENS, dtype)`.
pub const fn kv_arena_bytes(cfg: &crate::ModelConfig, total_budget: u64, frame_tokens: usize, dtype: KvDtype) -> u64 {
    arena_bytes(cfg.depth, cfg.num_heads, cfg.head_dim(), aggregator_capacity(cfg.depth, total_budget, frame_tokens), dtype)
}

/// Token capacity of the camera head's arena: `camera_budget` tokens per trunk block plus one
/// refinement token in flight.
pub const fn camera_capacity(cfg: &crate::ModelConfig, camera_budget: u64) -> u64 {
    (cfg.camera_trunk_depth as u64).saturating_mul(camera_budget.saturating_add(1))
}

/// Bytes of the camera head's KV arena.
pub const fn camera_arena_bytes(cfg: &crate::ModelConfig, camera_budget: u64, dtype: KvDtype) -> u64 {
    arena_bytes(cfg.camera_trunk_depth, cfg.camera_num_heads, cfg.camera_head_dim(), camera_capacity(cfg, camera_budget), dtype)
}

enum Store<'a> {
    F32(&'a mut [f32]),
    F16(&'a mut [f16]),
    /// `scale[o / head_dim]` belongs to the row at element `o` of `q`.
    I8 { q: &'a mut [i8], scale: &'a mut [f32] },
}

/// The page pool and the page tables of every layer.
pub struct KvArena<'a> {
    store: Store<'a>,
    /// `layers x pages`: layer `l`'s i-th page is `tables[l * pages + i]`.
    tables: &'a mut [u32],
    /// Stack of free page indices, `free[..free_len]`.
    free: &'a mut [u32],
    free_len: usize,
    lens: [usize; MAX_LAYERS],
    held: [usize; MAX_LAYERS],
    layers: usize,
    heads: usize,
    head_dim: usize,
    pages: usize,
}

impl<'a> KvArena<'a> {
    /// Carves an arena for `layers` layers of `heads x head_dim` keys holding `capacity_tokens`
    /// tokens out of `region` (at least [`arena_bytes`] long).
    pub fn new(
        region: &'a mut [u8],
        layers: usize,
        heads: usize,
        head_dim: usize,
        capacity_tokens: u64,
        dtype: KvDtype,
    ) -> Result<Self> {
        if layers == 0 || layers > MAX_LAYERS || heads == 0 || head_dim == 0 {
            return Err(Error::Config { what: "KV arena: layer count (1..=48), heads and head_dim must be positive" });
        }
        if dtype == KvDtype::I8 && head_dim > MAX_ROW {
            return Err(Error::Config { what: "KV arena: int8 storage needs head_dim <= 256" });
        }
        // `heads * head_dim` checked: the usize product could wrap (first on 32-bit targets).
        let width = (heads as u64).checked_mul(head_dim as u64).ok_or(Error::TooLarge { what: "KV width" })?;
        let need = arena_bytes(layers, heads, head_dim, capacity_tokens, dtype);
        // An arena larger than any slice can be (isize::MAX bytes: the published model's ~4.9 GB
        // on a 32-bit target) is TooLarge, not a buffer the caller could have made bigger.
        if need > isize::MAX as u64 {
            return Err(Error::TooLarge { what: "KV arena size" });
        }
        if (region.len() as u64) < need {
            return Err(Error::BufferTooSmall { what: "KV arena region", needed: need, got: region.len() as u64 });
        }
        let pages = to_usize(pool_pages(layers, capacity_tokens), "KV page count")?;
        if pages > u32::MAX as usize {
            return Err(Error::TooLarge { what: "KV page count" });
        }
        let data_elems = to_usize(pages as u64 * 2 * width * PAGE_TOKENS as u64, "KV arena size")?;
        // Tables first (u32-aligned), then page data (aligned for its element type). The usize
        // products below cannot wrap: each is at most `need`, which fits the region.
        let off = region.as_ptr().align_offset(16);
        let region = &mut region[off..];
        let (tab_bytes, rest) = region.split_at_mut(pages * 4 * (layers + 1));
        let words: &mut [u32] = bytemuck::cast_slice_mut(tab_bytes);
        let (tables, free) = words.split_at_mut(pages * layers);
        let store = match dtype {
            KvDtype::F32 => {
                let (_, d, _) = bytemuck::pod_align_to_mut::<u8, f32>(rest);
                if d.len() < data_elems {
                    return Err(Error::BufferTooSmall { what: "KV arena region", needed: need, got: 0 });
                }
                Store::F32(&mut d[..data_elems])
            }
            KvDtype::F16 => {
                let (_, d, _) = bytemuck::pod_align_to_mut::<u8, f16>(rest);
                if d.len() < data_elems {
                    return Err(Error::BufferTooSmall { what: "KV arena region", needed: need, got: 0 });
                }
                Store::F16(&mut d[..data_elems])
            }
            KvDtype::I8 => {
                // Scales first (f32-aligned after the u32 tables), then the int8 rows.
                let rows = data_elems / head_dim;
                let (_, sc, _) = bytemuck::pod_align_to_mut::<u8, f32>(rest);
                if sc.len() < rows {
                    return Err(Error::BufferTooSmall { what: "KV arena region", needed: need, got: 0 });
                }
                let (scale, after) = sc.split_at_mut(rows);
                let q: &mut [i8] = bytemuck::cast_slice_mut(bytemuck::cast_slice_mut::<f32, u8>(after));
                if q.len() < data_elems {
                    return Err(Error::BufferTooSmall { what: "KV arena region", needed: need, got: 0 });
                }
                Store::I8 { q: &mut q[..data_elems], scale }
            }
        };
        let mut a = KvArena {
            store,
            tables,
            free,
            free_len: 0,
            lens: [0; MAX_LAYERS],
            held: [0; MAX_LAYERS],
            layers,
            heads,
            head_dim,
            pages,
        };
        a.reset();
        Ok(a)
    }

    /// Empties every layer.
    pub fn reset(&mut self) {
        for (i, f) in self.free.iter_mut().enumerate() {
            *f = (self.pages - 1 - i) as u32;
        }
        self.free_len = self.pages;
        self.lens = [0; MAX_LAYERS];
        self.held = [0; MAX_LAYERS];
    }

    pub fn layers(&self) -> usize {
        self.layers
    }
    pub fn heads(&self) -> usize {
        self.heads
    }
    pub fn head_dim(&self) -> usize {
        self.head_dim
    }
    /// Tokens cached in `layer`.
    pub fn len(&self, layer: usize) -> usize {
        self.lens[layer]
    }
    /// Tokens cached in all layers.
    pub fn total_len(&self) -> usize {
        self.lens[..self.layers].iter().sum()
    }
    pub fn total_pages(&self) -> usize {
        self.pages
    }
    pub fn free_pages(&self) -> usize {
        self.free_len
    }
    /// Pages in use.
    pub fn used_pages(&self) -> usize {
        self.pages - self.free_len
    }
    /// The longest `layer` could become with the pages it holds and every free page.
    pub fn max_len(&self, layer: usize) -> usize {
        (self.held[layer] + self.free_len) * PAGE_TOKENS
    }

    fn page_elems(&self) -> usize {
        2 * self.heads * self.head_dim * PAGE_TOKENS
    }

    /// Makes `layer` hold exactly the pages needed for `tokens` tokens (contents of kept pages
    /// are untouched). Fails, changing nothing, when the pool is short.
    pub(crate) fn resize_pages(&mut self, layer: usize, tokens: usize) -> Result<()> {
        let want = tokens.div_ceil(PAGE_TOKENS);
        let have = self.held[layer];
        if want > have {
            if want - have > self.free_len {
                return Err(Error::BufferTooSmall {
                    what: "KV arena pages",
                    needed: (want - have) as u64,
                    got: self.free_len as u64,
                });
            }
            for i in have..want {
                self.free_len -= 1;
                self.tables[layer * self.pages + i] = self.free[self.free_len];
            }
        } else {
            for i in want..have {
                self.free[self.free_len] = self.tables[layer * self.pages + i];
                self.free_len += 1;
            }
        }
        self.held[layer] = want;
        Ok(())
    }

    pub(crate) fn set_len(&mut self, layer: usize, len: usize) {
        debug_assert!(len <= self.held[layer] * PAGE_TOKENS);
        self.lens[layer] = len;
    }

    fn value_delta(&self) -> usize {
        self.heads * self.head_dim * PAGE_TOKENS
    }

    /// A view of `layer` through which parallel tasks read and write, each task its own heads
    /// (one head of one page is a contiguous block, so heads never share an element). The
    /// layer's page table is frozen while the view lives.
    pub(crate) fn heads_view(&mut self, layer: usize) -> LayerHeads<'_> {
        let d = self.head_dim;
        let geo = Geometry { table: &self.tables[layer * self.pages..(layer + 1) * self.pages], page_elems: self.page_elems(), value_delta: self.value_delta(), head_dim: d };
        let store = match &mut self.store {
            Store::F32(s) => SharedStore::F32(SharedMut::new(s)),
            Store::F16(s) => SharedStore::F16(SharedMut::new(s)),
            Store::I8 { q, scale } => SharedStore::I8 { q: SharedMut::new(q), scale: SharedMut::new(scale) },
        };
        LayerHeads { store, geo }
    }

    /// The cached tokens of `layer`, as attention blocks (one per page).
    pub fn blocks(&self, layer: usize) -> LayerBlocks<'_, 'a> {
        LayerBlocks { arena: self, layer }
    }
}

/// The pages of one layer, in token order.
pub struct LayerBlocks<'r, 'a> {
    arena: &'r KvArena<'a>,
    layer: usize,
}

impl KvBlocks for LayerBlocks<'_, '_> {
    fn for_each_block(&self, f: &mut dyn FnMut(&KvBlock<'_>)) {
        let a = self.arena;
        let len = a.lens[self.layer];
        let pe = a.page_elems();
        let vd = a.value_delta();
        let mut pos = 0;
        let mut i = 0;
        while pos < len {
            let page = a.tables[self.layer * a.pages + i] as usize;
            let n = PAGE_TOKENS.min(len - pos);
            let base = page * pe;
            let (k, v) = match &a.store {
                Store::F32(s) => (KvData::F32(&s[base..base + vd]), KvData::F32(&s[base + vd..base + pe])),
                Store::F16(s) => (KvData::F16(&s[base..base + vd]), KvData::F16(&s[base + vd..base + pe])),
                Store::I8 { q, scale } => {
                    let (r, rv, re) = (base / a.head_dim, (base + vd) / a.head_dim, (base + pe) / a.head_dim);
                    (
                        KvData::I8 { q: &q[base..base + vd], scale: &scale[r..rv] },
                        KvData::I8 { q: &q[base + vd..base + pe], scale: &scale[rv..re] },
                    )
                }
            };
            f(&KvBlock { k, v, len: n, token_stride: a.head_dim, head_stride: PAGE_TOKENS * a.head_dim });
            pos += n;
            i += 1;
        }
    }
}


/// Where head `h` of token `pos` of one layer lies.
struct Geometry<'r> {
    table: &'r [u32],
    page_elems: usize,
    value_delta: usize,
    head_dim: usize,
}

impl Geometry<'_> {
    /// Element offset of head `h` of the key of token `pos` (the value is `value_delta`
    /// further on).
    #[inline]
    fn key_offset(&self, pos: usize, h: usize) -> usize {
        self.table[pos / PAGE_TOKENS] as usize * self.page_elems + (h * PAGE_TOKENS + pos % PAGE_TOKENS) * self.head_dim
    }
}

enum SharedStore<'r> {
    F32(SharedMut<'r, f32>),
    F16(SharedMut<'r, f16>),
    I8 { q: SharedMut<'r, i8>, scale: SharedMut<'r, f32> },
}

/// One layer of a [`KvArena`], shared by tasks that each own a disjoint set of heads
/// ([`KvArena::heads_view`]). Every method's safety contract is that one head is touched by
/// one task at a time.
pub(crate) struct LayerHeads<'r> {
    store: SharedStore<'r>,
    geo: Geometry<'r>,
}

impl LayerHeads<'_> {
    /// Reads head `h` of the key at `pos` into `dst` (`head_dim` long).
    ///
    /// # Safety
    /// No other task writes head `h` while this runs.
    pub(crate) unsafe fn read_key(&self, pos: usize, h: usize, dst: &mut [f32]) {
        let (o, d) = (self.geo.key_offset(pos, h), self.geo.head_dim);
        // SAFETY (all three): head `h` is this task's (the caller's contract).
        match &self.store {
            SharedStore::F32(s) => dst[..d].copy_from_slice(unsafe { s.slice_ref(o..o + d) }),
            // The crate's slice conversion: 8 lanes of F16C where present, the same rounding.
            SharedStore::F16(s) => unsafe { s.slice_ref(o..o + d) }.convert_to_f32_slice(&mut dst[..d]),
            SharedStore::I8 { q, scale } => {
                dequantise_row(unsafe { q.slice_ref(o..o + d) }, unsafe { scale.slice_ref(o / d..o / d + 1) }[0], &mut dst[..d])
            }
        }
    }

    /// Writes head `h` of a token's key and value at `pos` (pages must be held).
    ///
    /// # Safety
    /// No other task reads or writes head `h` while this runs.
    pub(crate) unsafe fn write(&self, pos: usize, h: usize, k: &[f32], v: &[f32]) {
        let (o, d) = (self.geo.key_offset(pos, h), self.geo.head_dim);
        let vo = o + self.geo.value_delta;
        // SAFETY (all): head `h` is this task's (the caller's contract); K and V rows are
        // disjoint (`value_delta` >= `head_dim`).
        match &self.store {
            SharedStore::F32(s) => {
                unsafe { s.slice(o..o + d) }.copy_from_slice(&k[..d]);
                unsafe { s.slice(vo..vo + d) }.copy_from_slice(&v[..d]);
            }
            SharedStore::F16(s) => {
                unsafe { s.slice(o..o + d) }.convert_from_f32_slice(&k[..d]);
                unsafe { s.slice(vo..vo + d) }.convert_from_f32_slice(&v[..d]);
            }
            SharedStore::I8 { q, scale } => {
                let sk = quantise_row(&k[..d], unsafe { q.slice(o..o + d) });
                unsafe { scale.slice(o / d..o / d + 1) }.fill(sk);
                let sv = quantise_row(&v[..d], unsafe { q.slice(vo..vo + d) });
                unsafe { scale.slice(vo / d..vo / d + 1) }.fill(sv);
            }
        }
    }

    /// Moves head `h` of token `from` to position `to`.
    ///
    /// # Safety
    /// No other task reads or writes head `h` while this runs.
    pub(crate) unsafe fn copy_within(&self, from: usize, to: usize, h: usize) {
        if from == to {
            return;
        }
        let (fo, t, vd, d) = (self.geo.key_offset(from, h), self.geo.key_offset(to, h), self.geo.value_delta, self.geo.head_dim);
        // SAFETY (all): head `h` is this task's; `from != to`, so each source row and its
        // destination are distinct `head_dim`-long rows, which never overlap.
        match &self.store {
            SharedStore::F32(s) => {
                unsafe { s.slice(t..t + d) }.copy_from_slice(unsafe { s.slice_ref(fo..fo + d) });
                unsafe { s.slice(t + vd..t + vd + d) }.copy_from_slice(unsafe { s.slice_ref(fo + vd..fo + vd + d) });
            }
            SharedStore::F16(s) => {
                unsafe { s.slice(t..t + d) }.copy_from_slice(unsafe { s.slice_ref(fo..fo + d) });
                unsafe { s.slice(t + vd..t + vd + d) }.copy_from_slice(unsafe { s.slice_ref(fo + vd..fo + vd + d) });
            }
            SharedStore::I8 { q, scale } => {
                unsafe { q.slice(t..t + d) }.copy_from_slice(unsafe { q.slice_ref(fo..fo + d) });
                unsafe { q.slice(t + vd..t + vd + d) }.copy_from_slice(unsafe { q.slice_ref(fo + vd..fo + vd + d) });
                let (a, b) = (unsafe { scale.slice_ref(fo / d..fo / d + 1) }[0], unsafe { scale.slice_ref((fo + vd) / d..(fo + vd) / d + 1) }[0]);
                unsafe { scale.slice(t / d..t / d + 1) }.fill(a);
                unsafe { scale.slice((t + vd) / d..(t + vd) / d + 1) }.fill(b);
            }
        }
    }

    /// `src` (one head of a key, `head_dim` long) as this arena would store and read it back:
    /// int8 rows are quantised and widened again, so eviction scores new keys on the values
    /// the cache will hold. f32 and f16 arenas copy it unchanged (the scores of f16 arenas stay
    /// those of the exact new keys, as before int8 existed).
    pub(crate) fn as_stored(&self, src: &[f32], dst: &mut [f32]) {
        match &self.store {
            SharedStore::I8 { .. } => {
                let mut q = [0i8; MAX_ROW];
                let n = src.len().min(MAX_ROW);
                let s = quantise_row(&src[..n], &mut q[..n]);
                dequantise_row(&q[..n], s, &mut dst[..n]);
            }
            _ => dst.copy_from_slice(src),
        }
    }
}
