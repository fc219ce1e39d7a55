//! Shared test helpers: where the golden files are, scratch directories, and builders for
//! hand-made (and hostile) safetensors and torch zip files.
#![allow(dead_code)]

use std::io::Write;
use std::path::{Path, PathBuf};

/// The golden vectors: `tests/data/golden` of the workspace, or `$IVGGT_SHARED/golden`. A missing
/// folder fails the test by name (never a silent skip).
pub fn golden() -> PathBuf {
    let d = match std::env::var_os("IVGGT_SHARED") {
        Some(s) => PathBuf::from(s).join("golden"),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/data/golden"),
    };
    assert!(d.is_dir(), "test data missing: {} (tests/data/README.md lists every file)", d.display());
    d
}

/// A fresh empty directory for one test.
pub fn scratch(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("ivggt-quant").join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A safetensors file from a raw header JSON and data section.
pub fn raw_safetensors(header: &str, data: &[u8]) -> Vec<u8> {
    let mut v = (header.len() as u64).to_le_bytes().to_vec();
    v.extend_from_slice(header.as_bytes());
    v.extend_from_slice(data);
    v
}

/// A well-formed safetensors file: `(name, dtype, shape, bytes)` laid out in order.
pub fn safetensors(tensors: &[(&str, &str, &[usize], Vec<u8>)], meta: Option<&str>) -> Vec<u8> {
    let mut h = serde_json::Map::new();
    if let Some(m) = meta {
        h.insert("__metadata__".into(), serde_json::json!({ "config": m }));
    }
    let mut data = Vec::new();
    for (name, dtype, shape, bytes) in tensors {
        h.insert(
            name.to_string(),
            serde_json::json!({"dtype": dtype, "shape": shape, "data_offsets": [data.len(), data.len() + bytes.len()]}),
        );
        data.extend_from_slice(bytes);
    }
    let mut text = serde_json::to_string(&h).unwrap();
    let padded = text.len().div_ceil(8) * 8;
    while text.len() < padded {
        text.push(' ');
    }
    raw_safetensors(&text, &data)
}

pub fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

pub fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// Minimal protocol-2 pickle writer, enough for state dicts and for hostile variants of them.
#[derive(Default)]
pub struct Pickle(pub Vec<u8>);

impl Pickle {
    pub fn new() -> Self {
        Pickle(vec![0x80, 2])
    }
    pub fn op(&mut self, b: u8) -> &mut Self {
        self.0.push(b);
        self
    }
    pub fn str(&mut self, s: &str) -> &mut Self {
        self.0.push(b'X');
        self.0.extend_from_slice(&(s.len() as u32).to_le_bytes());
        self.0.extend_from_slice(s.as_bytes());
        self
    }
    pub fn int(&mut self, i: u32) -> &mut Self {
        self.0.push(b'J');
        self.0.extend_from_slice(&i.to_le_bytes());
        self
    }
    pub fn global(&mut self, m: &str, n: &str) -> &mut Self {
        self.0.push(b'c');
        self.0.extend_from_slice(format!("{m}\n{n}\n").as_bytes());
        self
    }
    pub fn ints(&mut self, v: &[usize]) -> &mut Self {
        self.op(b'(');
        for &x in v {
            self.int(x as u32);
        }
        self.op(b't')
    }
    /// `_rebuild_tensor_v2(storage(key, numel), offset, shape, stride, False, OrderedDict())`.
    pub fn tensor(
        &mut self,
        storage: &str,
        key: &str,
        numel: usize,
        offset: usize,
        shape: &[usize],
        stride: &[usize],
    ) -> &mut Self {
        self.global("torch._utils", "_rebuild_tensor_v2");
        self.op(b'(');
        self.op(b'(').str("storage").global("torch", storage).str(key).str("cpu").int(numel as u32).op(b't');
        self.op(b'Q');
        self.int(offset as u32).ints(shape).ints(stride).op(0x89);
        self.global("collections", "OrderedDict").op(b')').op(b'R');
        self.op(b't').op(b'R')
    }
    pub fn finish(&mut self) -> Vec<u8> {
        self.0.push(b'.');
        self.0.clone()
    }
}

/// Contiguous strides of a shape.
pub fn strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}

/// A `torch.save` zip: `archive/data.pkl` (if given) and `archive/data/KEY` entries.
pub fn torch_zip(pkl: Option<&[u8]>, storages: &[(&str, Vec<u8>)], deflate: bool) -> Vec<u8> {
    let mut buf = std::io::Cursor::new(Vec::new());
    {
        let mut z = zip::ZipWriter::new(&mut buf);
        let opts = zip::write::SimpleFileOptions::default().compression_method(if deflate {
            zip::CompressionMethod::Deflated
        } else {
            zip::CompressionMethod::Stored
        });
        if let Some(p) = pkl {
            z.start_file("archive/data.pkl", opts).unwrap();
            z.write_all(p).unwrap();
        }
        z.start_file("archive/byteorder", opts).unwrap();
        z.write_all(b"little").unwrap();
        for (k, b) in storages {
            z.start_file(format!("archive/data/{k}"), opts).unwrap();
            z.write_all(b).unwrap();
        }
        z.finish().unwrap();
    }
    buf.into_inner()
}

/// A one-entry state dict `{name: tensor}` pickle.
pub fn one_tensor_pickle(
    name: &str,
    storage: &str,
    numel: usize,
    offset: usize,
    shape: &[usize],
    stride: &[usize],
) -> Vec<u8> {
    let mut p = Pickle::new();
    p.op(b'}').op(b'(').str(name).tensor(storage, "0", numel, offset, shape, stride).op(b'u');
    p.finish()
}

/// Runs `f` and fails the test if it panics (so a panic is reported with the case's name).
pub fn no_panic<T>(what: &str, f: impl FnOnce() -> T) -> T {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(v) => v,
        Err(_) => panic!("panicked on {what}"),
    }
}
