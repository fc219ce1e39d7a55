//! Test and benchmark support for the workspace's top-level `tests/` and `benches/`: where the
//! golden vectors live, an owned tensor store to read them, and the parity comparison.

pub mod accuracy;
pub mod rng;
pub mod threads;

use ivggt_core::model::{StreamVggt, TensorRole};
use ivggt_core::weights::{DType, TensorRef, WeightSource};
use ivggt_core::ModelConfig;
use std::collections::HashMap;
use std::path::PathBuf;

/// The test data: `tests/data` in the repository (see its README), or `$IVGGT_SHARED`, a folder
/// of the same layout (`golden/`, `images/`).
pub fn shared_dir() -> PathBuf {
    match std::env::var_os("IVGGT_SHARED") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data")),
    }
}

/// A golden file; a missing one fails the test that asked for it, by name (never a silent skip).
pub fn golden(name: &str) -> PathBuf {
    let p = shared_dir().join("golden").join(name);
    assert!(p.exists(), "test data missing: {} (tests/data/README.md lists every file)", p.display());
    p
}

/// One tensor, copied into storage aligned for its dtype.
pub struct Owned {
    pub dtype: DType,
    pub shape: Vec<usize>,
    words: Vec<u64>,
    len: usize,
}

impl Owned {
    pub fn from_f32(shape: &[usize], v: &[f32]) -> Owned {
        let bytes: &[u8] = bytemuck::cast_slice(v);
        let mut words = vec![0u64; bytes.len().div_ceil(8)];
        bytemuck::cast_slice_mut::<u64, u8>(&mut words)[..bytes.len()].copy_from_slice(bytes);
        Owned { dtype: DType::F32, shape: shape.to_vec(), words, len: bytes.len() }
    }
    pub fn bytes(&self) -> &[u8] {
        &bytemuck::cast_slice(&self.words)[..self.len]
    }
    pub fn f32(&self) -> Vec<f32> {
        assert_eq!(self.dtype, DType::F32, "not an f32 tensor");
        bytemuck::cast_slice::<u8, f32>(self.bytes()).to_vec()
    }
    pub fn i64(&self) -> Vec<i64> {
        assert_eq!(self.dtype, DType::I64, "not an i64 tensor");
        bytemuck::cast_slice::<u8, i64>(self.bytes()).to_vec()
    }
}

/// All tensors of a safetensors file, plus its metadata.
pub struct Tensors {
    pub map: HashMap<String, Owned>,
    pub metadata: HashMap<String, String>,
}

impl Tensors {
    pub fn load(path: &std::path::Path) -> Tensors {
        let buf = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let (_, meta) = safetensors::SafeTensors::read_metadata(&buf).expect("safetensors header");
        let st = safetensors::SafeTensors::deserialize(&buf).expect("safetensors");
        let mut map = HashMap::new();
        for (name, view) in st.tensors() {
            let dtype = match view.dtype() {
                safetensors::Dtype::F32 => DType::F32,
                safetensors::Dtype::F16 => DType::F16,
                safetensors::Dtype::BF16 => DType::BF16,
                safetensors::Dtype::I8 => DType::I8,
                safetensors::Dtype::U8 => DType::U8,
                safetensors::Dtype::I64 => DType::I64,
                _ => DType::Other,
            };
            let data = view.data();
            let mut words = vec![0u64; data.len().div_ceil(8)];
            bytemuck::cast_slice_mut::<u64, u8>(&mut words)[..data.len()].copy_from_slice(data);
            map.insert(name.to_string(), Owned { dtype, shape: view.shape().to_vec(), words, len: data.len() });
        }
        let metadata = meta.metadata().clone().unwrap_or_default();
        Tensors { map, metadata }
    }

    pub fn get(&self, name: &str) -> &Owned {
        self.map.get(name).unwrap_or_else(|| panic!("no tensor {name}"))
    }
    pub fn f32(&self, name: &str) -> Vec<f32> {
        self.get(name).f32()
    }
}

impl<'a> WeightSource<'a> for &'a Tensors {
    fn tensor(&self, name: &str) -> Option<TensorRef<'a>> {
        self.map.get(name).map(|t| TensorRef { dtype: t.dtype, shape: &t.shape, bytes: t.bytes() })
    }
}

/// Worst error of `ours` against `reference` under `|a − r| ≤ tol·(1 + |r|)`.
#[derive(Debug, Clone, Copy, Default)]
pub struct Parity {
    /// max |a − r| / (1 + |r|)
    pub worst: f64,
    pub worst_abs: f64,
    pub at: usize,
    pub count: usize,
}

pub fn parity(ours: &[f32], reference: &[f32]) -> Parity {
    assert_eq!(ours.len(), reference.len(), "length mismatch");
    let mut p = Parity { count: ours.len(), ..Default::default() };
    for (i, (a, r)) in ours.iter().zip(reference).enumerate() {
        let d = (*a as f64 - *r as f64).abs();
        let rel = if d.is_nan() { f64::INFINITY } else { d / (1.0 + (*r as f64).abs()) };
        if rel > p.worst {
            p.worst = rel;
            p.worst_abs = d;
            p.at = i;
        }
    }
    p
}

/// The parity tolerance of the golden vectors (their README): float64 reruns agree to 1e-5.
pub const TOL: f64 = 1e-3;

/// A model's weights converted in memory as `ivggt convert` writes them: weight matrices to
/// f16, or to int8 per output row with `NAME.scale`; transposed-convolution weights to f16 for
/// both; everything else f32. For benchmarks of synthetic published-size models.
pub struct Converted {
    tensors: HashMap<String, (DType, Vec<usize>, Vec<u8>)>,
}

impl Converted {
    pub fn new<'a>(cfg: &ModelConfig, src: &dyn WeightSource<'a>, dtype: DType) -> Converted {
        let mut tensors = HashMap::new();
        StreamVggt::tensor_specs(cfg, &mut |name, _, role| {
            let t = src.tensor(name).expect("the source has every tensor the model expects");
            let f: &[f32] = bytemuck::cast_slice(t.bytes);
            let shape = t.shape.to_vec();
            let (dt, bytes) = match (role, dtype) {
                (TensorRole::Matrix, DType::I8) => {
                    let scales = ivggt_quant::int8_scales(f, shape[0]);
                    let q = ivggt_quant::int8_quantize(f, &scales);
                    tensors.insert(format!("{name}.scale"), (DType::F32, vec![shape[0]], bytemuck::cast_slice(&scales).to_vec()));
                    (DType::I8, bytemuck::cast_slice(&q).to_vec())
                }
                (TensorRole::Matrix | TensorRole::ConvTranspose, DType::F16 | DType::I8) => {
                    let h: Vec<half::f16> = f.iter().map(|v| half::f16::from_f32(*v)).collect();
                    (DType::F16, bytemuck::cast_slice(&h).to_vec())
                }
                _ => (DType::F32, t.bytes.to_vec()),
            };
            tensors.insert(name.to_string(), (dt, shape, bytes));
        });
        Converted { tensors }
    }
}

impl<'a> WeightSource<'a> for &'a Converted {
    fn tensor(&self, name: &str) -> Option<TensorRef<'a>> {
        let s: &'a Converted = self;
        s.tensors.get(name).map(|(d, shape, b)| TensorRef { dtype: *d, shape, bytes: b })
    }
}
