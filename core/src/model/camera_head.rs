//! `CameraHead`: the pose of a frame from its camera token, by iterative refinement.
//!
//! The camera token of the last aggregator layer is normalised; each of `iterations` steps
//! embeds the current pose estimate (a learned empty pose at first), turns it into an adaLN
//! shift/scale/gate that modulates the token, runs the trunk blocks (which attend, through
//! their own KV cache, to every earlier step of every earlier frame) and adds the predicted
//! delta. The pose encoding is `[T (3), quaternion xyzw (4), fov_h, fov_w]` (fov through ReLU).
//!
//! Unlike upstream, whose trunk caches grow by `iterations` tokens per frame forever, the trunk
//! caches here are bounded by a token budget with the same diversity eviction, anchored on the
//! first frame's steps.

use super::block::{Block, BlockScratch, BlockShape, KvTarget};
use super::workspace::{total, Bump};
use crate::config::{ModelConfig, MAX_CAMERA_DEPTH};
use crate::error::{Error, Result};
use crate::kernels::epilogue::Epilogue;
use crate::kernels::gemm::{gemm_scratch_len, matmul, matmul_fused, Dense};
use crate::kernels::{act, norm};
use crate::kv::arena::KvArena;
use crate::kv::evict::evict_scratch_len;
use crate::parallel::Parallel;
use crate::weights::{Linear, Loader, Norm};

/// Width of the pose encoding.
pub const POSE_DIM: usize = 9;

pub struct CameraHead<'a> {
    token_norm: Norm<'a>,
    trunk: heapless::Vec<Block<'a>, MAX_CAMERA_DEPTH>,
    trunk_norm: Norm<'a>,
    empty_pose: &'a [f32],
    embed_pose: Linear<'a>,
    modulation: Linear<'a>,
    adaln: Norm<'a>,
    fc1: Linear<'a>,
    fc2: Linear<'a>,
    dim: usize,
    iterations: usize,
}

pub const fn block_shape(cfg: &ModelConfig) -> BlockShape {
    let d = cfg.head_in_dim();
    // Upstream's camera trunk: mlp_ratio 4, no QK-norm, default LayerNorm eps.
    BlockShape { dim: d, heads: cfg.camera_num_heads, hidden: 4 * d, qk_norm: false, eps: 1e-5 }
}

const fn scratch_lens(cfg: &ModelConfig, threads: usize, camera_budget: usize) -> [usize; 6] {
    let d = cfg.head_in_dim();
    [
        d,     // normalised camera token
        d,     // modulated token
        3 * d, // adaLN shift, scale, gate
        d / 2 + POSE_DIM + d,
        gemm_scratch_len(threads),
        super::block::block_scratch_len(&block_shape(cfg), 1, threads, evict_scratch_len(camera_budget + 1, 1, cfg.camera_head_dim())),
    ]
}

pub const fn scratch_len(cfg: &ModelConfig, threads: usize, camera_budget: usize) -> usize {
    total(&scratch_lens(cfg, threads, camera_budget))
}

impl<'a> CameraHead<'a> {
    /// The trunk blocks, for packing (`model::packing`).
    pub(crate) fn blocks_mut(&mut self) -> &mut [Block<'a>] {
        &mut self.trunk
    }

    pub fn load(l: &Loader<'_, 'a>, cfg: &ModelConfig) -> Result<Self> {
        let d = cfg.head_in_dim();
        let mut trunk = heapless::Vec::new();
        for i in 0..cfg.camera_trunk_depth {
            let b = Block::load(&l.pp("trunk").pp(i), block_shape(cfg))?;
            trunk.push(b).map_err(|_| Error::Config { what: "camera_trunk_depth exceeds MAX_CAMERA_DEPTH" })?;
        }
        Ok(CameraHead {
            token_norm: l.norm("token_norm", d, 1e-5)?,
            trunk,
            trunk_norm: l.norm("trunk_norm", d, 1e-5)?,
            empty_pose: l.f32("empty_pose_tokens", &[1, 1, POSE_DIM])?,
            embed_pose: l.linear("embed_pose", POSE_DIM, d, true)?,
            modulation: l.pp("poseLN_modulation").linear("1", d, 3 * d, true)?,
            adaln: Norm { weight: None, bias: None, eps: 1e-6, dim: d },
            fc1: l.pp("pose_branch").linear("fc1", d, d / 2, true)?,
            fc2: l.pp("pose_branch").linear("fc2", d / 2, POSE_DIM, true)?,
            dim: d,
            iterations: cfg.camera_iterations,
        })
    }

    /// The pose encoding of the frame whose last-layer camera token is `token` (`2C` wide).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        par: &dyn Parallel,
        token: &[f32],
        arena: &mut KvArena<'_>,
        camera_budget: usize,
        ws: &mut Bump<'_>,
        threads: usize,
    ) -> Result<[f32; POSE_DIM]> {
        let d = self.dim;
        let tok = ws.take(d)?;
        let x = ws.take(d)?;
        let modv = ws.take(3 * d)?;
        let small = ws.take(d / 2 + POSE_DIM + d)?;
        let (hid, rest) = small.split_at_mut(d / 2);
        let (delta, emb) = rest.split_at_mut(POSE_DIM);
        let gemm = ws.take(gemm_scratch_len(threads))?;
        let evict = evict_scratch_len(camera_budget + 1, 1, d / self.trunk.first().map_or(1, |b| b.shape.heads));
        let mut s = BlockScratch::carve(ws, &block_shape_of(self), 1, threads, evict)?;

        norm::try_layer_norm_into(&token[..d], tok, &self.token_norm)?;
        let mut pred = [0.0f32; POSE_DIM];
        let mut activated = [0.0f32; POSE_DIM];
        for it in 0..self.iterations {
            let input: &[f32] = if it == 0 { self.empty_pose } else { &pred };
            matmul(par, &Dense::new(input, 1, POSE_DIM), &self.embed_pose.w, self.embed_pose.b, emb, d, gemm)?;
            act::silu(emb);
            matmul(par, &Dense::new(emb, 1, d), &self.modulation.w, self.modulation.b, modv, 3 * d, gemm)?;
            let (shift, rest) = modv.split_at(d);
            let (scale, gate) = rest.split_at(d);
            norm::try_layer_norm_into(tok, x, &self.adaln)?;
            for i in 0..d {
                x[i] = gate[i] * (x[i] * (1.0 + scale[i]) + shift[i]) + tok[i];
            }
            for (b, block) in self.trunk.iter().enumerate() {
                let kv = KvTarget::Cache { arena: &mut *arena, layer: b, anchor: self.iterations, target: camera_budget };
                block.forward(par, x, 1, None, kv, &mut s)?;
            }
            norm::try_layer_norm(x, &self.trunk_norm)?;
            matmul_fused(par, &Dense::new(x, 1, d), &self.fc1.w, self.fc1.b, &Epilogue::Gelu, hid, d / 2, gemm)?;
            matmul(par, &Dense::new(hid, 1, d / 2), &self.fc2.w, self.fc2.b, delta, POSE_DIM, gemm)?;
            for (p, dl) in pred.iter_mut().zip(delta.iter()) {
                *p += *dl;
            }
            activated = pred;
            for f in &mut activated[7..] {
                *f = f.max(0.0);
            }
        }
        Ok(activated)
    }
}

fn block_shape_of(c: &CameraHead<'_>) -> BlockShape {
    match c.trunk.first() {
        Some(b) => b.shape,
        None => BlockShape { dim: c.dim, heads: 1, hidden: 4 * c.dim, qk_norm: false, eps: 1e-5 },
    }
}
