//! `Block`: the pre-norm transformer block every attention stack is made of (DINOv2, the
//! aggregator's frame and global blocks, the camera trunk): `x += ls1·attn(norm1(x))`,
//! `x += ls2·mlp(norm2(x))`, with optional QK-norm and 2D RoPE, attending either to the frame's
//! own tokens or to a layer of a KV arena.

use super::workspace::{total, Bump};
use crate::error::Result;
use crate::kernels::attention::{attention_scratch_len, AttentionKernel, Heads, KvBlock, KvData};
use crate::kernels::linear::{linear, linear_scratch_len};
use crate::kernels::epilogue::{linear_then, Epilogue};
use crate::kernels::lowp::operand::{row_max_scratch_len, Operand};
use crate::kernels::lowp::PackedGemm;
use crate::kernels::{norm, rope};
use crate::kv::arena::KvArena;
use crate::kv::evict::{update_layer_par, NewTokens, Update};
use crate::parallel::{for_row_chunks, Parallel};
use crate::profile::{Profile, Stage};
use crate::weights::{Linear, Loader, Norm};

/// The shape of a block.
#[derive(Clone, Copy, Debug)]
pub struct BlockShape {
    pub dim: usize,
    pub heads: usize,
    pub hidden: usize,
    pub qk_norm: bool,
    /// LayerNorm epsilon of norm1/norm2 (1e-6 in DINOv2, 1e-5 elsewhere).
    pub eps: f32,
}

impl BlockShape {
    pub const fn head_dim(&self) -> usize {
        self.dim / self.heads
    }
}

pub struct Block<'a> {
    pub shape: BlockShape,
    norm1: Norm<'a>,
    qkv: Linear<'a>,
    q_norm: Option<Norm<'a>>,
    k_norm: Option<Norm<'a>>,
    proj: Linear<'a>,
    ls1: &'a [f32],
    norm2: Norm<'a>,
    fc1: Linear<'a>,
    fc2: Linear<'a>,
    ls2: &'a [f32],
    /// The attention of the block's precision (f32 until `model::packing` sets the stream's).
    attention: AttentionKernel,
}

/// Where a block's attention reads its keys and values.
pub enum KvTarget<'k, 'w> {
    /// The frame's own tokens (frame blocks, DINOv2).
    Own,
    /// A layer of a KV arena: the frame's tokens are added (with eviction down to `target`
    /// tokens, `anchor` of them kept forever) and the queries attend to the whole layer.
    Cache { arena: &'k mut KvArena<'w>, layer: usize, anchor: usize, target: usize },
}

/// RoPE for one frame: the cos/sin table and each token's (row, column).
pub struct Rope<'r> {
    pub table: &'r [f32],
    pub pos: &'r (dyn Fn(usize) -> (usize, usize) + Sync),
}

/// Scratch lengths of one block over `n` tokens, in carving order.
pub const fn block_scratch_lens(s: &BlockShape, n: usize, threads: usize, evict: usize) -> [usize; 7] {
    [
        n * s.dim,
        n * 3 * s.dim,
        n * s.dim,
        n * s.hidden,
        linear_scratch_len(n, if s.hidden > s.dim { s.hidden } else { s.dim }, threads),
        attention_scratch_len(threads, s.head_dim()),
        evict,
    ]
}

pub const fn block_scratch_len(s: &BlockShape, n: usize, threads: usize, evict: usize) -> usize {
    total(&block_scratch_lens(s, n, threads, evict))
}

/// The carved scratch of a block.
pub struct BlockScratch<'w> {
    h: &'w mut [f32],
    qkv: &'w mut [f32],
    att: &'w mut [f32],
    mlp: &'w mut [f32],
    gemm: &'w mut [f32],
    attn: &'w mut [f32],
    evict: &'w mut [f32],
}

impl<'w> BlockScratch<'w> {
    pub fn carve(b: &mut Bump<'w>, s: &BlockShape, n: usize, threads: usize, evict: usize) -> Result<Self> {
        let l = block_scratch_lens(s, n, threads, evict);
        Ok(BlockScratch {
            h: b.take(l[0])?,
            qkv: b.take(l[1])?,
            att: b.take(l[2])?,
            mlp: b.take(l[3])?,
            gemm: b.take(l[4])?,
            attn: b.take(l[5])?,
            evict: b.take(l[6])?,
        })
    }
}

impl<'a> Block<'a> {
    /// The four dense layers, for packing (`model::packing`).
    pub(crate) fn linears_mut(&mut self) -> [&mut Linear<'a>; 4] {
        [&mut self.qkv, &mut self.proj, &mut self.fc1, &mut self.fc2]
    }
    pub(crate) fn qkv(&self) -> &Linear<'a> {
        &self.qkv
    }
    /// The attention the block runs, and setting it (`model::packing`, with the layers).
    pub(crate) fn attention_kernel(&self) -> AttentionKernel {
        self.attention
    }
    pub(crate) fn set_attention_kernel(&mut self, k: AttentionKernel) {
        self.attention = k;
    }

    pub fn load(l: &Loader<'_, 'a>, shape: BlockShape) -> Result<Self> {
        let (c, hid, hd) = (shape.dim, shape.hidden, shape.head_dim());
        let a = l.pp("attn");
        let (q_norm, k_norm) = if shape.qk_norm {
            (Some(a.norm("q_norm", hd, 1e-5)?), Some(a.norm("k_norm", hd, 1e-5)?))
        } else {
            (None, None)
        };
        Ok(Block {
            shape,
            norm1: l.norm("norm1", c, shape.eps)?,
            qkv: a.linear("qkv", c, 3 * c, true)?,
            q_norm,
            k_norm,
            proj: a.linear("proj", c, c, true)?,
            ls1: l.pp("ls1").f32("gamma", &[c])?,
            norm2: l.norm("norm2", c, shape.eps)?,
            fc1: l.pp("mlp").linear("fc1", c, hid, true)?,
            fc2: l.pp("mlp").linear("fc2", hid, c, true)?,
            ls2: l.pp("ls2").f32("gamma", &[c])?,
            attention: AttentionKernel::F32,
        })
    }

    /// Runs the block on `x` (`n x dim`, in place).
    pub fn forward(
        &self,
        par: &dyn Parallel,
        x: &mut [f32],
        n: usize,
        rope: Option<&Rope<'_>>,
        kv: KvTarget<'_, '_>,
        s: &mut BlockScratch<'_>,
    ) -> Result<Option<Update>> {
        self.forward_profiled(par, x, n, rope, kv, s, &mut Profile::off())
    }

    /// [`forward`](Self::forward), timing a cache target's KV update and attention into `prof`
    /// ([`Stage::GlobalEviction`], [`Stage::GlobalAttention`]).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_profiled(
        &self,
        par: &dyn Parallel,
        x: &mut [f32],
        n: usize,
        rope: Option<&Rope<'_>>,
        kv: KvTarget<'_, '_>,
        s: &mut BlockScratch<'_>,
        prof: &mut Profile<'_>,
    ) -> Result<Option<Update>> {
        let BlockShape { dim: c, heads, hidden, .. } = self.shape;
        let d = self.shape.head_dim();
        let x = &mut x[..n * c];
        let (h, qkv, att, mlp) = (&mut s.h[..n * c], &mut s.qkv[..n * 3 * c], &mut s.att[..n * c], &mut s.mlp[..n * hidden]);

        // A packed qkv takes its operand from the LayerNorm directly (no f32 `h` round trip).
        match &self.qkv.packed {
            Some(p) => {
                let a = pack_normed(par, p, x, n, &self.norm1, s.gemm)?;
                p.matmul_operand_then(par, &a, self.qkv.b, &Epilogue::None, qkv, 3 * c)?;
            }
            None => {
                layer_norm_rows(par, x, h, &self.norm1)?;
                linear(par, h, n, &self.qkv, qkv, 3 * c, s.gemm)?;
            }
        }
        for qk in [&self.q_norm, &self.k_norm].into_iter().flatten() {
            // Checked once here, so the per-row calls below cannot fail.
            norm::try_layer_norm(&mut [], qk)?;
            if c % qk.dim != 0 {
                norm::try_layer_norm(&mut qkv[..c], qk)?;
            }
        }
        if let Some(r) = rope {
            // Checked for all tokens here; the row chunks below then cannot fail.
            rope::check_rope_2d(qkv.len(), n, 3 * c, heads, d, r.table, r.pos)?;
            rope::check_rope_2d(qkv.len() - c, n, 3 * c, heads, d, r.table, r.pos)?;
        }
        if self.q_norm.is_some() || self.k_norm.is_some() || rope.is_some() {
            // QK-norm and RoPE in one pass over the rows, split over the executor.
            for_row_chunks(par, qkv, 3 * c, &|rows, chunk| {
                for row in chunk.chunks_exact_mut(3 * c) {
                    if let Some(qn) = &self.q_norm {
                        norm::layer_norm(&mut row[..c], qn);
                    }
                    if let Some(kn) = &self.k_norm {
                        norm::layer_norm(&mut row[c..2 * c], kn);
                    }
                }
                if let Some(r) = rope {
                    let pos = |t: usize| (r.pos)(rows.start + t);
                    rope::apply_rope_2d(chunk, rows.len(), 3 * c, heads, d, r.table, &pos);
                    rope::apply_rope_2d(&mut chunk[c..], rows.len(), 3 * c, heads, d, r.table, &pos);
                }
            });
        }
        let shape = Heads { n, heads, head_dim: d };
        let update = match kv {
            KvTarget::Own => {
                let own = KvBlock {
                    k: KvData::F32(&qkv[c..]),
                    v: KvData::F32(&qkv[2 * c..]),
                    len: n,
                    token_stride: 3 * c,
                    head_stride: d,
                };
                self.attention.run(par, shape, qkv, 3 * c, &own, att, c, s.attn)?;
                None
            }
            KvTarget::Cache { arena, layer, anchor, target } => {
                let new = NewTokens { data: qkv, n, stride: 3 * c, k_off: c, v_off: 2 * c };
                let m = prof.start();
                let u = update_layer_par(par, arena, layer, anchor, &new, target, s.evict)?;
                prof.stop(Stage::GlobalEviction, m);
                let m = prof.start();
                self.attention.run(par, shape, qkv, 3 * c, &arena.blocks(layer), att, c, s.attn)?;
                prof.stop(Stage::GlobalAttention, m);
                Some(u)
            }
        };
        // The LayerScaled residual adds and the GELU run inside the GEMMs (kernels::epilogue).
        linear_then(par, att, n, &self.proj, &Epilogue::residual_only(x, c, self.ls1), h, c, s.gemm)?;

        let gelu = Epilogue::gelu_for(&self.fc2);
        match (&self.fc1.packed, &self.fc2.packed) {
            // bf16 throughout: fc1 writes fc2's operand (bias, GELU, rounding in its write-out),
            // `h` holding the segments in between; where the buffers are too small for that
            // (a few tokens: the operand is padded to 32 rows), fc1 writes f32 rows as below.
            (Some(p1 @ PackedGemm::Bf16(..)), Some(p2 @ PackedGemm::Bf16(..)))
                if p2.operand_scratch_len(n) <= mlp.len() && hidden <= h.len() =>
            {
                let a = pack_normed(par, p1, x, n, &self.norm2, s.gemm)?;
                let a2 = p1.matmul_operand_into(par, &a, self.fc1.b, &gelu, p2, mlp, &mut h[..hidden])?;
                p2.matmul_operand_then(par, &a2, self.fc2.b, &Epilogue::residual_only(x, c, self.ls2), h, c)?;
            }
            // int8 throughout: fc1's write-out records each row's maximum (in `h`, free until
            // fc2 writes it), so fc2's operand is quantised from fc1's rows in one pass.
            (Some(p1 @ PackedGemm::I8(..)), Some(p2 @ PackedGemm::I8(..))) if row_max_scratch_len(n, hidden) <= h.len() => {
                let a = pack_normed(par, p1, x, n, &self.norm2, s.gemm)?;
                p1.matmul_operand_then_amax(par, &a, self.fc1.b, &gelu, mlp, hidden, h)?;
                let a2 = p2.pack_rows_with_max(par, mlp, n, &h[..n], s.gemm)?;
                p2.matmul_operand_then(par, &a2, self.fc2.b, &Epilogue::residual_only(x, c, self.ls2), h, c)?;
            }
            (Some(p1), _) => {
                let a = pack_normed(par, p1, x, n, &self.norm2, s.gemm)?;
                p1.matmul_operand_then(par, &a, self.fc1.b, &gelu, mlp, hidden)?;
                linear_then(par, mlp, n, &self.fc2, &Epilogue::residual_only(x, c, self.ls2), h, c, s.gemm)?;
            }
            (None, _) => {
                layer_norm_rows(par, x, h, &self.norm2)?;
                linear_then(par, h, n, &self.fc1, &gelu, mlp, hidden, s.gemm)?;
                linear_then(par, mlp, n, &self.fc2, &Epilogue::residual_only(x, c, self.ls2), h, c, s.gemm)?;
            }
        }
        Ok(update)
    }
}

/// `LayerNorm(x)` (`n` rows) converted straight into `p`'s operand in `scratch`.
fn pack_normed<'s>(par: &dyn Parallel, p: &PackedGemm<'_>, x: &[f32], n: usize, nm: &Norm<'_>, scratch: &'s mut [f32]) -> Result<Operand<'s>> {
    // Checked once here (the per-row calls then cannot refuse them).
    norm::try_layer_norm(&mut [], nm)?;
    let d = nm.dim;
    p.pack_operand(par, n, d, &|r, emit| {
        if let Some(row) = x.get(r * d..(r + 1) * d) {
            norm::layer_norm_row_segments(row, nm, emit);
        }
    }, scratch)
}

/// `dst = LayerNorm(src)` row by row, the rows split over the executor.
pub(crate) fn layer_norm_rows(par: &dyn Parallel, src: &[f32], dst: &mut [f32], nm: &Norm<'_>) -> Result<()> {
    // An empty call checks the parameters; a bad length gets the full call for its exact
    // error. The chunks then only repeat checks that pass.
    norm::try_layer_norm_into(&src[..0], &mut dst[..0], nm)?;
    if !src.len().is_multiple_of(nm.dim) || dst.len() < src.len() {
        return norm::try_layer_norm_into(src, dst, nm);
    }
    let dst = &mut dst[..src.len()];
    for_row_chunks(par, dst, nm.dim, &|rows, d| norm::layer_norm_into(&src[rows.start * nm.dim..rows.end * nm.dim], d, nm));
    Ok(())
}

/// `x = LayerNorm(x)` row by row, the rows split over the executor.
pub(crate) fn layer_norm_rows_in_place(par: &dyn Parallel, x: &mut [f32], nm: &Norm<'_>) -> Result<()> {
    // As in `layer_norm_rows`: check once; a bad length gets the full call for its exact error.
    norm::try_layer_norm(&mut [], nm)?;
    if !x.len().is_multiple_of(nm.dim) {
        return norm::try_layer_norm(x, nm);
    }
    for_row_chunks(par, x, nm.dim, &|_, rows| norm::layer_norm(rows, nm));
    Ok(())
}
