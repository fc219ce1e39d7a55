//! `Dino`: the DINOv2 ViT with register tokens that embeds one frame into patch tokens
//! (upstream `DinoVisionTransformer`, `x_norm_patchtokens`).
//!
//! 14x14 stride-14 patch convolution, a cls token plus the stored positional embedding
//! (antialiased-bicubic resized to the frame's patch grid unless the frame is the stored square
//! size), register tokens inserted after cls (they get no positional embedding), pre-norm
//! blocks with LayerScale, and a final LayerNorm (eps 1e-6 throughout).

use super::block::{Block, BlockScratch, BlockShape, KvTarget};
use super::workspace::{total, Bump};
use crate::config::{ModelConfig, MAX_DINO_DEPTH};
use crate::error::{Error, Result};
use crate::kernels::conv::{conv2d, ConvShape};
use crate::kernels::gemm::gemm_scratch_len;
use crate::kernels::resize;
use crate::parallel::Parallel;
use crate::weights::{Linear, Loader, Norm};

/// ImageNet normalisation the aggregator applies before the patch embedding.
const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];

pub struct Dino<'a> {
    patch: Linear<'a>,
    cls: &'a [f32],
    pos: &'a [f32],
    registers: &'a [f32],
    blocks: heapless::Vec<Block<'a>, MAX_DINO_DEPTH>,
    norm: Norm<'a>,
    dim: usize,
    grid: usize,
    patch_size: usize,
    regs: usize,
}

pub const fn block_shape(cfg: &ModelConfig) -> BlockShape {
    // DINOv2 ViT blocks: mlp_ratio 4, no QK-norm, LayerNorm eps 1e-6.
    BlockShape { dim: cfg.embed_dim, heads: cfg.dino_num_heads, hidden: 4 * cfg.embed_dim, qk_norm: false, eps: 1e-6 }
}

/// Scratch for [`Dino::forward`] on an `h x w` frame, besides the token buffer.
pub const fn scratch_lens(cfg: &ModelConfig, h: usize, w: usize, threads: usize) -> [usize; 4] {
    let (gh, gw) = cfg.patch_grid(h, w);
    let m = cfg.dino_grid();
    [
        3 * h * w,                                   // normalised image, HWC
        gh * gw * cfg.embed_dim,                     // resized positional embedding
        resize::bicubic_aa_scratch_len(m, gw, cfg.embed_dim) + gemm_scratch_len(threads),
        super::block::block_scratch_len(&block_shape(cfg), cfg.frame_tokens(h, w), threads, 0),
    ]
}

impl<'a> Dino<'a> {
    /// The blocks, for packing (`model::packing`).
    pub(crate) fn blocks_mut(&mut self) -> &mut [Block<'a>] {
        &mut self.blocks
    }
    pub(crate) fn blocks(&self) -> &[Block<'a>] {
        &self.blocks
    }
    /// The patch embedding (a `patch × patch` convolution), for packing.
    pub(crate) fn patch_mut(&mut self) -> &mut Linear<'a> {
        &mut self.patch
    }
    pub(crate) fn patch(&self) -> &Linear<'a> {
        &self.patch
    }

    pub fn load(l: &Loader<'_, 'a>, cfg: &ModelConfig) -> Result<Self> {
        let c = cfg.embed_dim;
        let m = cfg.dino_grid();
        let p = cfg.patch_size;
        let mut blocks = heapless::Vec::new();
        for i in 0..cfg.dino_depth {
            let b = Block::load(&l.pp("blocks").pp(i), block_shape(cfg))?;
            blocks.push(b).map_err(|_| Error::Config { what: "dino_depth exceeds MAX_DINO_DEPTH" })?;
        }
        Ok(Dino {
            patch: l.pp("patch_embed").conv("proj", 3, c, p, true)?,
            cls: l.f32("cls_token", &[1, 1, c])?,
            pos: l.f32("pos_embed", &[1, 1 + m * m, c])?,
            registers: l.f32("register_tokens", &[1, cfg.num_register_tokens, c])?,
            blocks,
            norm: l.norm("norm", c, 1e-6)?,
            dim: c,
            grid: m,
            patch_size: p,
            regs: cfg.num_register_tokens,
        })
    }

    /// Embeds `image` (`[3, h, w]` in [0, 1]) into `x` (`frame_tokens x dim`):
    /// `[cls, registers, patches]`, normalised by the final LayerNorm.
    #[allow(clippy::too_many_arguments)] // the frame, its size, the output, scratch and threads
    pub fn forward(&self, par: &dyn Parallel, image: &[f32], h: usize, w: usize, x: &mut [f32], ws: &mut Bump<'_>, threads: usize) -> Result<()> {
        let (c, p) = (self.dim, self.patch_size);
        let (gh, gw) = (h / p, w / p);
        let n = 1 + self.regs + gh * gw;
        // Carved in the order of `scratch_lens`.
        let hwc = ws.take(3 * h * w)?;
        let pos = ws.take(gh * gw * c)?;
        for ch in 0..3 {
            for i in 0..h * w {
                hwc[i * 3 + ch] = (image[ch * h * w + i] - MEAN[ch]) / STD[ch];
            }
        }
        let start = (1 + self.regs) * c;
        let gemm_len = gemm_scratch_len(threads);
        let tmp = ws.take(resize::bicubic_aa_scratch_len(self.grid, gw, c) + gemm_len)?;
        let shape = ConvShape { h, w, cin: 3, k: p, stride: p, pad: 0 };
        conv2d(par, hwc, shape, &self.patch, &mut x[start..n * c], &mut tmp[..gemm_len])?;

        // Positional embedding: the stored grid as is for the stored square size, else resized.
        let stored = &self.pos[c..];
        if gh * gw == self.grid * self.grid && h == w {
            pos.copy_from_slice(stored);
        } else {
            let m = self.grid;
            resize::try_resize_bicubic_aa(stored, m, m, c, pos, gh, gw, &mut tmp[..m * gw * c])?;
        }
        for (t, pv) in x[start..n * c].iter_mut().zip(pos.iter()) {
            *t += *pv;
        }
        for ((xi, cls), pos) in x[..c].iter_mut().zip(&self.cls[..c]).zip(&self.pos[..c]) {
            *xi = cls + pos;
        }
        x[c..start].copy_from_slice(self.registers);

        let mut s = BlockScratch::carve(ws, &block_shape_of(self), n, threads, 0)?;
        for b in &self.blocks {
            b.forward(par, x, n, None, KvTarget::Own, &mut s)?;
        }
        super::block::layer_norm_rows_in_place(par, &mut x[..n * c], &self.norm)?;
        Ok(())
    }
}

fn block_shape_of(d: &Dino<'_>) -> BlockShape {
    match d.blocks.first() {
        Some(b) => b.shape,
        None => BlockShape { dim: d.dim, heads: 1, hidden: 4 * d.dim, qk_norm: false, eps: 1e-6 },
    }
}

/// Total scratch for the DINOv2 stage.
pub const fn scratch_len(cfg: &ModelConfig, h: usize, w: usize, threads: usize) -> usize {
    total(&scratch_lens(cfg, h, w, threads))
}
