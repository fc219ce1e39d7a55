//! The model configuration as JSON: the `__metadata__["config"]` of our model files, with the
//! field names of `tiny_config.json` (upstream's constructor arguments).

use ivggt_core::ModelConfig;
use serde::{Deserialize, Serialize};

/// Mirror of [`ModelConfig`] for serde (the core is `no_std` and knows nothing of JSON).
/// Every field is required: a silently defaulted width would bind the wrong shapes later.
#[derive(Serialize, Deserialize)]
struct Json {
    patch_size: usize,
    embed_dim: usize,
    depth: usize,
    num_heads: usize,
    mlp_ratio: f32,
    num_register_tokens: usize,
    qk_norm: bool,
    rope_freq: f32,
    dino_depth: usize,
    dino_num_heads: usize,
    dino_img_size: usize,
    camera_trunk_depth: usize,
    camera_num_heads: usize,
    camera_iterations: usize,
    dpt_features: usize,
    dpt_out_channels: [usize; 4],
    dpt_intermediate_layers: [usize; 4],
    budget_temperature: f32,
}

/// Parses and checks a configuration (`ModelConfig::problem` must find nothing). The error is
/// the bare problem; callers add the file name.
pub fn parse(s: &str) -> Result<ModelConfig, String> {
    let j: Json = serde_json::from_str(s).map_err(|e| format!("invalid config JSON: {e}"))?;
    let c = ModelConfig {
        patch_size: j.patch_size,
        embed_dim: j.embed_dim,
        depth: j.depth,
        num_heads: j.num_heads,
        mlp_ratio: j.mlp_ratio,
        num_register_tokens: j.num_register_tokens,
        qk_norm: j.qk_norm,
        rope_freq: j.rope_freq,
        dino_depth: j.dino_depth,
        dino_num_heads: j.dino_num_heads,
        dino_img_size: j.dino_img_size,
        camera_trunk_depth: j.camera_trunk_depth,
        camera_num_heads: j.camera_num_heads,
        camera_iterations: j.camera_iterations,
        dpt_features: j.dpt_features,
        dpt_out_channels: j.dpt_out_channels,
        dpt_intermediate_layers: j.dpt_intermediate_layers,
        budget_temperature: j.budget_temperature,
    };
    if let Some(p) = c.problem() {
        return Err(format!("inconsistent config: {p}"));
    }
    Ok(c)
}

/// Pretty JSON with the same field names and order as `tiny_config.json`.
pub fn to_json(c: &ModelConfig) -> String {
    let j = Json {
        patch_size: c.patch_size,
        embed_dim: c.embed_dim,
        depth: c.depth,
        num_heads: c.num_heads,
        mlp_ratio: c.mlp_ratio,
        num_register_tokens: c.num_register_tokens,
        qk_norm: c.qk_norm,
        rope_freq: c.rope_freq,
        dino_depth: c.dino_depth,
        dino_num_heads: c.dino_num_heads,
        dino_img_size: c.dino_img_size,
        camera_trunk_depth: c.camera_trunk_depth,
        camera_num_heads: c.camera_num_heads,
        camera_iterations: c.camera_iterations,
        dpt_features: c.dpt_features,
        dpt_out_channels: c.dpt_out_channels,
        dpt_intermediate_layers: c.dpt_intermediate_layers,
        budget_temperature: c.budget_temperature,
    };
    // A plain struct of numbers and arrays always serialises.
    serde_json::to_string_pretty(&j).unwrap_or_default()
}
