//! StreamVGGT, one frame at a time. Read top to bottom, this is the model's data flow:
//!
//! 1. [`dino`]: the frame's pixels become patch tokens (DINOv2 with registers);
//! 2. [`aggregator`]: camera and register tokens join them, and `depth` layers of frame
//!    attention and global attention (against the rolling KV memory of the stream) refine them;
//! 3. [`camera_head`]: the last layer's camera token becomes a pose, by iterative refinement;
//! 4. [`dpt_head`]: four layers' patch tokens become a depth map and a world-point map, each
//!    with a confidence;
//! 5. [`pose`]: the pose encoding becomes camera matrices.
//!
//! [`block`] is the transformer block all attention stacks share; [`stream`] holds what lives
//! from frame to frame; [`workspace`] carves the caller's scratch memory.

pub mod aggregator;
pub mod block;
pub mod camera_head;
pub mod dino;
pub mod dpt_head;
pub mod packing;
pub mod pose;
pub mod stream;
pub mod workspace;

pub use camera_head::POSE_DIM;
pub use stream::{stream_sizes, workspace_len, Stream, StreamOptions, StreamSizes};
pub use crate::weights::TensorRole;

/// A caller's look at each aggregator layer's output as it is made: `(layer, frame-block
/// tokens, global-block tokens)` (the parity tests compare intermediate layers through it).
pub type LayerTap<'a> = dyn FnMut(usize, &[f32], &[f32]) + 'a;

use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::kv::budget::layer_budgets;
use crate::parallel::Parallel;
use crate::profile::{Profile, Stage};
use crate::weights::{Bound, Loader, WeightSource};
use aggregator::{Aggregator, LayerCaches};
use camera_head::CameraHead;
use dino::Dino;
use dpt_head::{Activation, DptHead};
use workspace::Bump;

/// The whole model, its weights borrowed from a [`WeightSource`].
pub struct StreamVggt<'a> {
    cfg: ModelConfig,
    dino: Dino<'a>,
    aggregator: Aggregator<'a>,
    camera: CameraHead<'a>,
    depth: DptHead<'a>,
    points: DptHead<'a>,
    params: u64,
    bytes: u64,
    /// Bytes of the stored weights that `pack` repacked (no longer read once packed).
    packed_from: u64,
}

/// Where one frame's maps go (row-major, `h x w` pixels).
pub struct FrameOutputs<'o> {
    pub depth: &'o mut [f32],
    pub depth_conf: &'o mut [f32],
    /// `h x w x 3` world points.
    pub points: &'o mut [f32],
    pub points_conf: &'o mut [f32],
}

/// One frame's camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameInfo {
    /// `[T (3), quaternion xyzw (4), fov_h, fov_w]`.
    pub pose_enc: [f32; POSE_DIM],
    /// Camera from world, OpenCV axes.
    pub extrinsic: [[f32; 4]; 3],
    /// Pixels.
    pub intrinsic: [[f32; 3]; 3],
}

impl<'a> StreamVggt<'a> {
    /// Binds every tensor of the model from `src` (upstream names), checking shapes and dtypes.
    pub fn load(cfg: ModelConfig, src: &dyn WeightSource<'a>) -> Result<Self> {
        if let Some(what) = cfg.problem() {
            return Err(Error::Config { what });
        }
        let bound = Bound::default();
        let l = Loader::new(src, &bound);
        let mut m = Self::bind(&cfg, &l)?;
        m.params = bound.params.get();
        m.bytes = bound.bytes.get();
        Ok(m)
    }

    fn bind(cfg: &ModelConfig, l: &Loader<'_, 'a>) -> Result<Self> {
        let agg = l.pp("aggregator");
        Ok(StreamVggt {
            cfg: *cfg,
            dino: Dino::load(&agg.pp("patch_embed"), cfg)?,
            aggregator: Aggregator::load(&agg, cfg)?,
            camera: CameraHead::load(&l.pp("camera_head"), cfg)?,
            depth: DptHead::load(&l.pp("depth_head"), cfg, 1, Activation::Exp)?,
            points: DptHead::load(&l.pp("point_head"), cfg, 3, Activation::InvLog)?,
            params: 0,
            bytes: 0,
            packed_from: 0,
        })
    }

    /// Calls `f(name, shape, role)` for every tensor [`StreamVggt::load`] expects.
    pub fn tensor_specs(cfg: &ModelConfig, f: &mut dyn FnMut(&str, &[usize], TensorRole)) {
        let visitor = Loader::visitor(f);
        let l = Loader::spec(&visitor);
        let _ = StreamVggt::bind(cfg, &l);
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }
    /// Parameters bound (int8 scales not counted).
    pub fn parameter_count(&self) -> u64 {
        self.params
    }
    /// Bytes of the bound weights as stored.
    pub fn weight_bytes(&self) -> u64 {
        self.bytes
    }

    /// Runs one frame (`image`: `[3, h, w]`, values in [0, 1]) through the model, updating the
    /// stream's memory, writing the maps into `out` and returning the camera.
    pub fn forward_frame(
        &self,
        par: &dyn Parallel,
        stream: &mut Stream<'_>,
        image: &[f32],
        ws: &mut [f32],
        out: FrameOutputs<'_>,
    ) -> Result<FrameInfo> {
        self.forward_frame_tapped(par, stream, image, ws, out, &mut |_, _, _| {})
    }

    /// [`forward_frame`](Self::forward_frame), also showing `tap(layer, frame_out, global_out)`
    /// every aggregator layer's two outputs (`P x C` each).
    pub fn forward_frame_tapped(
        &self,
        par: &dyn Parallel,
        stream: &mut Stream<'_>,
        image: &[f32],
        ws: &mut [f32],
        out: FrameOutputs<'_>,
        tap: &mut LayerTap<'_>,
    ) -> Result<FrameInfo> {
        self.run_frame(par, stream, image, ws, out, tap, &mut Profile::off())
    }

    /// [`forward_frame`](Self::forward_frame), adding each stage's time to `prof` (see
    /// [`crate::profile`]); the results are the same as without it.
    pub fn forward_frame_profiled(
        &self,
        par: &dyn Parallel,
        stream: &mut Stream<'_>,
        image: &[f32],
        ws: &mut [f32],
        out: FrameOutputs<'_>,
        prof: &mut Profile<'_>,
    ) -> Result<FrameInfo> {
        self.run_frame(par, stream, image, ws, out, &mut |_, _, _| {}, prof)
    }

    #[allow(clippy::too_many_arguments)]
    fn run_frame(
        &self,
        par: &dyn Parallel,
        stream: &mut Stream<'_>,
        image: &[f32],
        ws: &mut [f32],
        out: FrameOutputs<'_>,
        tap: &mut LayerTap<'_>,
        prof: &mut Profile<'_>,
    ) -> Result<FrameInfo> {
        let cfg = &self.cfg;
        let (h, w) = (stream.h, stream.w);
        if stream.cfg != *cfg {
            return Err(Error::Config { what: "the stream was created for another configuration" });
        }
        if image.len() != 3 * h * w {
            return Err(Error::BadInput { what: "image is not 3 x h x w for this stream" });
        }
        let n = h * w;
        if out.depth.len() < n || out.depth_conf.len() < n || out.points.len() < 3 * n || out.points_conf.len() < n {
            return Err(Error::BadInput { what: "an output map is smaller than the frame" });
        }
        let threads = par.threads().max(1);
        let need = workspace_len(cfg, h, w, threads, stream.max_layer_tokens, crate::error::to_usize(stream.opts.camera_budget, "camera budget")?);
        if ws.len() < need {
            return Err(Error::BufferTooSmall { what: "workspace", needed: need as u64, got: ws.len() as u64 });
        }

        let p = cfg.frame_tokens(h, w);
        let c2 = cfg.head_in_dim();
        let (slots, kept_n) = stream::keep_slots(cfg);
        let mut bump = Bump::new(ws);
        let kept = bump.take(kept_n * p * c2)?;
        let x = bump.take(p * cfg.embed_dim)?;
        let phase = bump.rest();

        // 1. Patch tokens.
        let m = prof.start();
        self.dino.forward(par, image, h, w, x, &mut Bump::new(&mut *phase), threads)?;
        prof.stop(Stage::Dino, m);

        // 2. The aggregator, against the stream's memory, with this frame's layer budgets.
        let depth = cfg.depth;
        layer_budgets(&stream.last_scores[..depth], stream.opts.total_budget, cfg.budget_temperature, &mut stream.budgets[..depth]);
        let caches = LayerCaches {
            arena: &mut stream.kv,
            budgets: &stream.budgets[..depth],
            last_scores: &mut stream.last_scores[..depth],
            first_frame: stream.frames == 0,
            tightened: &mut stream.tightened,
        };
        let slot = |layer: usize| -> Option<usize> { slots.get(layer).copied().filter(|s| *s != u8::MAX).map(usize::from) };
        self.aggregator.forward(par, x, h, w, caches, kept, &slot, tap, &mut Bump::new(&mut *phase), threads, stream.max_layer_tokens, prof)?;
        let layer_out = |layer: usize| -> Result<&[f32]> {
            let s = slot(layer).ok_or(Error::Config { what: "a head reads a layer that was not kept" })?;
            Ok(&kept[s * p * c2..(s + 1) * p * c2])
        };

        // 3. The camera, from the last layer's camera token.
        let cam_budget = crate::error::to_usize(stream.opts.camera_budget, "camera budget")?;
        let last = layer_out(depth - 1)?;
        let m = prof.start();
        let pose_enc = self.camera.forward(par, &last[..c2], &mut stream.camera, cam_budget, &mut Bump::new(&mut *phase), threads)?;
        prof.stop(Stage::CameraHead, m);

        // 4. Depth and world points.
        let il = cfg.dpt_intermediate_layers;
        let layers = [layer_out(il[0])?, layer_out(il[1])?, layer_out(il[2])?, layer_out(il[3])?];
        let m = prof.start();
        self.depth.forward(par, cfg, layers, h, w, out.depth, out.depth_conf, &mut Bump::new(&mut *phase), threads)?;
        prof.stop(Stage::DepthHead, m);
        let m = prof.start();
        self.points.forward(par, cfg, layers, h, w, out.points, out.points_conf, &mut Bump::new(&mut *phase), threads)?;
        prof.stop(Stage::PointHead, m);

        stream.frames += 1;
        // 5. Camera matrices.
        Ok(FrameInfo { pose_enc, extrinsic: pose::extrinsic(&pose_enc), intrinsic: pose::intrinsic(&pose_enc, h, w) })
    }
}
