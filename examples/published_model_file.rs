//! Writes the published configuration (1024 wide, DINOv2 ViT-L, 24+24 blocks) with the demo's
//! synthetic, UNTRAINED weights as an f32 `.safetensors` file under upstream's tensor names, so
//! that `ivggt convert --dtype int8` can make the published-size int8 model file that the
//! README's memory table is measured with (no checkpoint needed; the outputs mean nothing).
//!
//! `cargo run --release --example published_model_file -- OUT.safetensors`

use ivggt_cli::demo::weights::SynthWeights;
use ivggt_core::model::StreamVggt;
use ivggt_core::weights::WeightSource;
use ivggt_core::ModelConfig;
use safetensors::tensor::{Dtype, TensorView};

fn main() {
    let out = std::env::args().nth(1).expect("usage: published_model_file OUT.safetensors");
    let cfg = ModelConfig::PUBLISHED;
    let synth = SynthWeights::new(&cfg, 1);
    let mut names = Vec::new();
    StreamVggt::tensor_specs(&cfg, &mut |name, _, _| names.push(name.to_string()));
    let src = &synth;
    let views: Vec<(String, TensorView<'_>)> = names
        .iter()
        .map(|n| {
            let t = src.tensor(n).expect("every spec has a synthetic tensor");
            (n.clone(), TensorView::new(Dtype::F32, t.shape.to_vec(), t.bytes).expect("consistent tensor"))
        })
        .collect();
    safetensors::serialize_to_file(views, None, std::path::Path::new(&out)).expect("write the model file");
    println!("wrote {out}: {} tensors, {} bytes of f32 weights", names.len(), synth.bytes());
}
