//! What the model is: its widths and depths, and the sizes derived from them.
//!
//! Everything here is `const fn`, so that a caller can size statics (workspace, KV arena) and
//! assert memory bounds at compile time from a configuration constant.

/// The architecture hyper-parameters, with the fields of upstream's model config
/// (`__metadata__["config"]` of our model files).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelConfig {
    pub patch_size: usize,
    pub embed_dim: usize,
    /// Aggregator depth: this many frame blocks and as many global blocks.
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_ratio: f32,
    pub num_register_tokens: usize,
    pub qk_norm: bool,
    pub rope_freq: f32,
    pub dino_depth: usize,
    pub dino_num_heads: usize,
    /// DINOv2's training resolution; its positional grid is `dino_img_size / patch_size` squared.
    pub dino_img_size: usize,
    pub camera_trunk_depth: usize,
    pub camera_num_heads: usize,
    pub camera_iterations: usize,
    pub dpt_features: usize,
    pub dpt_out_channels: [usize; 4],
    pub dpt_intermediate_layers: [usize; 4],
    pub budget_temperature: f32,
}

/// Capacities compiled into the core (the model structs hold their blocks in fixed arrays).
pub const MAX_DEPTH: usize = 48;
pub const MAX_DINO_DEPTH: usize = 48;
pub const MAX_CAMERA_DEPTH: usize = 16;

impl ModelConfig {
    /// The published StreamVGGT / VGGT-1B configuration (DINOv2 ViT-L/14 with 4 registers).
    pub const PUBLISHED: ModelConfig = ModelConfig {
        patch_size: 14,
        embed_dim: 1024,
        depth: 24,
        num_heads: 16,
        mlp_ratio: 4.0,
        num_register_tokens: 4,
        qk_norm: true,
        rope_freq: 100.0,
        dino_depth: 24,
        dino_num_heads: 16,
        dino_img_size: 518,
        camera_trunk_depth: 4,
        camera_num_heads: 16,
        camera_iterations: 4,
        dpt_features: 256,
        dpt_out_channels: [256, 512, 1024, 1024],
        dpt_intermediate_layers: [4, 11, 17, 23],
        budget_temperature: 0.5,
    };

    /// The small configuration of the golden vectors (`../shared/golden/tiny_config.json`).
    pub const TINY: ModelConfig = ModelConfig {
        patch_size: 14,
        embed_dim: 32,
        depth: 24,
        num_heads: 4,
        mlp_ratio: 4.0,
        num_register_tokens: 4,
        qk_norm: true,
        rope_freq: 100.0,
        dino_depth: 2,
        dino_num_heads: 4,
        dino_img_size: 98,
        camera_trunk_depth: 4,
        camera_num_heads: 4,
        camera_iterations: 4,
        dpt_features: 16,
        dpt_out_channels: [8, 16, 32, 32],
        dpt_intermediate_layers: [4, 11, 17, 23],
        budget_temperature: 0.5,
    };

    pub const fn head_dim(&self) -> usize {
        self.embed_dim / self.num_heads
    }
    /// MLP hidden width, `int(dim * mlp_ratio)` as upstream.
    pub const fn mlp_hidden(&self) -> usize {
        (self.embed_dim as f32 * self.mlp_ratio) as usize
    }
    /// Width of the aggregator's outputs (frame and global block outputs concatenated).
    pub const fn head_in_dim(&self) -> usize {
        2 * self.embed_dim
    }
    pub const fn camera_head_dim(&self) -> usize {
        self.head_in_dim() / self.camera_num_heads
    }
    /// Camera token + register tokens: the tokens before the patch tokens.
    pub const fn special_tokens(&self) -> usize {
        1 + self.num_register_tokens
    }
    /// DINOv2's stored positional grid side.
    pub const fn dino_grid(&self) -> usize {
        self.dino_img_size / self.patch_size
    }
    /// Patch grid of an `h x w` frame.
    pub const fn patch_grid(&self, h: usize, w: usize) -> (usize, usize) {
        (h / self.patch_size, w / self.patch_size)
    }
    /// Aggregator tokens of one `h x w` frame (special tokens + patches).
    pub const fn frame_tokens(&self, h: usize, w: usize) -> usize {
        let (gh, gw) = self.patch_grid(h, w);
        self.special_tokens() + gh * gw
    }
    /// DINOv2 tokens of one frame (cls + registers + patches).
    pub const fn dino_tokens(&self, h: usize, w: usize) -> usize {
        self.frame_tokens(h, w)
    }

    /// Checks the invariants the kernels rely on; `None` when consistent.
    pub const fn problem(&self) -> Option<&'static str> {
        if self.patch_size == 0 || self.embed_dim == 0 || self.num_heads == 0 {
            return Some("zero patch size, width or head count");
        }
        if !self.embed_dim.is_multiple_of(self.num_heads) || !self.embed_dim.is_multiple_of(self.dino_num_heads) {
            return Some("embed_dim is not a multiple of the head count");
        }
        if !self.head_in_dim().is_multiple_of(self.camera_num_heads) {
            return Some("2*embed_dim is not a multiple of camera_num_heads");
        }
        if !self.head_dim().is_multiple_of(4) {
            return Some("head_dim must be a multiple of 4 for 2D RoPE");
        }
        if self.depth == 0 || self.depth > MAX_DEPTH {
            return Some("depth is zero or exceeds MAX_DEPTH");
        }
        if self.dino_depth > MAX_DINO_DEPTH {
            return Some("dino_depth exceeds MAX_DINO_DEPTH");
        }
        if self.camera_trunk_depth > MAX_CAMERA_DEPTH || self.camera_iterations == 0 {
            return Some("camera trunk depth exceeds MAX_CAMERA_DEPTH or zero iterations");
        }
        if self.dino_grid() == 0 {
            return Some("dino_img_size is smaller than a patch");
        }
        if !self.dpt_features.is_multiple_of(2) || self.dpt_features == 0 {
            return Some("dpt_features must be even");
        }
        let mut i = 0;
        while i < 4 {
            if self.dpt_intermediate_layers[i] >= self.depth {
                return Some("a DPT intermediate layer is beyond the aggregator depth");
            }
            if !self.dpt_out_channels[i].is_multiple_of(2) {
                return Some("DPT out_channels must be even (sin/cos positional embedding)");
            }
            i += 1;
        }
        // Negated on purpose: NaN must fail this check too.
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(self.budget_temperature > 0.0) {
            return Some("budget_temperature must be positive");
        }
        None
    }
}
