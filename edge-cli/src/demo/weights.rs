//! Deterministic synthetic weights for the demo: every tensor the model asks for (from
//! `StreamVggt::tensor_specs`), filled from a seeded PRNG keyed by the tensor's name, scaled
//! like a freshly initialised network (matrices ~ U(±1/sqrt(fan_in)), norm weights near 1,
//! LayerScale ~0.1, biases and tokens small). UNTRAINED: the outputs mean nothing.

use ivggt_core::model::{StreamVggt, TensorRole};
use ivggt_core::weights::{DType, TensorRef, WeightSource};
use ivggt_core::ModelConfig;
use std::collections::HashMap;

pub struct SynthWeights {
    tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
}

/// splitmix64.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [-1, 1).
    fn sym(&mut self) -> f32 {
        ((self.next() >> 40) as f32 / (1u64 << 23) as f32) - 1.0
    }
}

fn name_hash(s: &str) -> u64 {
    // FNV-1a: stable across platforms and Rust versions.
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for b in s.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
    }
    h
}

fn init(name: &str, shape: &[usize], role: TensorRole, rng: &mut Rng) -> Vec<f32> {
    let n: usize = shape.iter().product();
    let leaf = name.rsplit('.').next().unwrap_or(name);
    let parent = name.rsplit('.').nth(1).unwrap_or("");
    let mut v = Vec::with_capacity(n);
    match role {
        TensorRole::Matrix | TensorRole::ConvTranspose => {
            let fan_in = if role == TensorRole::ConvTranspose {
                shape[0]
            } else {
                shape[1..].iter().product::<usize>()
            };
            let b = 1.0 / (fan_in.max(1) as f32).sqrt();
            v.extend((0..n).map(|_| b * rng.sym()));
        }
        TensorRole::Vector => {
            let (base, spread) = if leaf == "gamma" || parent.starts_with("ls") {
                (0.1, 0.02)
            } else if leaf == "weight" && (parent.contains("norm") || parent.starts_with("ln")) {
                (1.0, 0.05)
            } else {
                // Biases, tokens, positional embeddings.
                (0.0, 0.02)
            };
            v.extend((0..n).map(|_| base + spread * rng.sym()));
        }
    }
    v
}

impl SynthWeights {
    /// Every tensor `StreamVggt::load` expects for `cfg`, seeded by `seed`.
    pub fn new(cfg: &ModelConfig, seed: u64) -> Self {
        let mut tensors = HashMap::new();
        StreamVggt::tensor_specs(cfg, &mut |name, shape, role| {
            let mut rng = Rng(name_hash(name) ^ seed.wrapping_mul(0x2545_F491_4F6C_DD1D));
            let mut v = init(name, shape, role, &mut rng);
            if name == "camera_head.pose_branch.fc2.bias" && v.len() == 9 {
                // The fields of view go through a ReLU and accumulate over the refinement
                // iterations: start them positive (~70 degrees) so the demo's cameras are finite.
                v[7] += 0.6;
                v[8] += 0.6;
            }
            tensors.insert(name.to_string(), (shape.to_vec(), v));
        });
        SynthWeights { tensors }
    }
    pub fn len(&self) -> usize {
        self.tensors.len()
    }
    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }
    pub fn bytes(&self) -> u64 {
        self.tensors.values().map(|t| t.1.len() as u64 * 4).sum()
    }
}

impl<'a> WeightSource<'a> for &'a SynthWeights {
    fn tensor(&self, name: &str) -> Option<TensorRef<'a>> {
        let s: &'a SynthWeights = self;
        s.tensors.get(name).map(|(shape, v)| TensorRef {
            dtype: DType::F32,
            shape,
            bytes: bytemuck::cast_slice(v),
        })
    }
}
