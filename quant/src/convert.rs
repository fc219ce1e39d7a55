//! Writing our model files: safetensors with upstream names, the configuration JSON in
//! `__metadata__["config"]`, and weight matrices in f32, f16 or symmetric per-row int8.
//!
//! What gets narrowed: the tensors the core binds as weight matrices
//! (`StreamVggt::tensor_specs`; for any it does not bind, `*.weight` tensors of rank >= 2) —
//! Linear and Conv2d weights, the bulk of the bytes. Everything the core reads as f32 (norms, biases, LayerScale, tokens,
//! positional embeddings) stays f32, and so do the DPT heads' ConvTranspose weights in int8
//! mode: they are `[Cin, Cout, k, k]`, so a per-output-channel scale would run along dim 1,
//! and the core reads them k-major in f32 or f16 only.
//!
//! The output is written to a temporary file beside it, checked by reopening, then renamed
//! over the destination: a failed conversion never leaves a partial file.

use crate::error::{Problem, QuantError};
use ivggt_core::weights::{int8_weight, int8_weight_scale};
use crate::model_file::{f16s, f32s, ModelFile, TensorView};
use half::f16;
use ivggt_core::model::{StreamVggt, TensorRole};
use ivggt_core::weights::DType;
use ivggt_core::ModelConfig;
use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::fs::{self, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// The storage type of the weight matrices in a converted file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TargetDtype {
    F32,
    F16,
    /// Symmetric int8 per output row, with an F32 `NAME.scale` of shape `[rows]`.
    I8,
}

impl TargetDtype {
    pub fn as_str(self) -> &'static str {
        match self {
            TargetDtype::F32 => "f32",
            TargetDtype::F16 => "f16",
            TargetDtype::I8 => "int8",
        }
    }
}

impl std::str::FromStr for TargetDtype {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "f32" | "float32" => Ok(TargetDtype::F32),
            "f16" | "float16" | "half" => Ok(TargetDtype::F16),
            "int8" | "i8" => Ok(TargetDtype::I8),
            _ => Err(format!("unknown dtype `{s}` (expected f32, f16 or int8)")),
        }
    }
}

/// Weight-error statistics of one kind of tensor (`|stored - original|`, over all elements).
#[derive(Debug, Clone, PartialEq)]
pub struct KindStats {
    pub kind: &'static str,
    /// How this kind is stored in the output (`F32`, `F16`, `I8`).
    pub stored: &'static str,
    pub tensors: usize,
    pub elements: u64,
    pub max_abs_err: f32,
    pub mean_abs_err: f64,
    /// Largest `|w|` of the kind, to read the errors against.
    pub max_abs_weight: f32,
}

/// What [`convert`] did.
#[derive(Debug, Clone)]
pub struct ConvertReport {
    pub input: PathBuf,
    pub output: PathBuf,
    pub dtype: TargetDtype,
    pub input_bytes: u64,
    pub output_bytes: u64,
    /// Per tensor kind, sorted by kind; `kept f32` holds everything that was not narrowed.
    pub kinds: Vec<KindStats>,
    /// From loading the input (skipped tensors, widened BF16, ...).
    pub notes: Vec<String>,
}

impl ConvertReport {
    pub fn kind(&self, kind: &str) -> Option<&KindStats> {
        self.kinds.iter().find(|k| k.kind == kind)
    }
}

fn human(b: u64) -> String {
    let b = b as f64;
    if b >= 1e9 {
        format!("{:.2} GB", b / 1e9)
    } else if b >= 1e6 {
        format!("{:.2} MB", b / 1e6)
    } else if b >= 1e3 {
        format!("{:.1} kB", b / 1e3)
    } else {
        format!("{b} B")
    }
}

impl fmt::Display for ConvertReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "{} -> {} ({})", self.input.display(), self.output.display(), self.dtype.as_str())?;
        let ratio = self.output_bytes as f64 / self.input_bytes.max(1) as f64;
        writeln!(
            f,
            "size: {} ({} bytes) -> {} ({} bytes), {:.3}x",
            human(self.input_bytes),
            self.input_bytes,
            human(self.output_bytes),
            self.output_bytes,
            ratio
        )?;
        writeln!(
            f,
            "{:<20} {:>7} {:>12} {:>6} {:>11} {:>11} {:>10}",
            "kind", "tensors", "elements", "stored", "max|err|", "mean|err|", "max|w|"
        )?;
        for k in &self.kinds {
            writeln!(
                f,
                "{:<20} {:>7} {:>12} {:>6} {:>11.3e} {:>11.3e} {:>10.3e}",
                k.kind, k.tensors, k.elements, k.stored, k.max_abs_err, k.mean_abs_err, k.max_abs_weight
            )?;
        }
        for n in &self.notes {
            writeln!(f, "note: {n}")?;
        }
        Ok(())
    }
}

/// The role of a tensor the core does not bind, from its name (and the same answer as the
/// core's for every tensor it does bind: tested on the tiny model).
pub fn name_role(name: &str, shape: &[usize]) -> TensorRole {
    if is_conv_transpose(name) {
        TensorRole::ConvTranspose
    } else if is_matrix(name, shape) {
        TensorRole::Matrix
    } else {
        TensorRole::Vector
    }
}

/// Whether a tensor is a Linear/Conv2d weight (the tensors that get narrowed).
pub fn is_matrix(name: &str, shape: &[usize]) -> bool {
    name.ends_with(".weight")
        && shape.len() >= 2
        && !name.contains("norm")
        && !name.contains("pos_embed")
        && !name.contains("token")
}

/// DPT ConvTranspose2d weights `[Cin, Cout, k, k]` (`resize_layers.0/1` of the heads).
pub fn is_conv_transpose(name: &str) -> bool {
    (name.ends_with(".resize_layers.0.weight") || name.ends_with(".resize_layers.1.weight"))
        && (name.starts_with("depth_head.") || name.starts_with("point_head."))
}

/// The report's kind of a narrowed tensor.
pub fn tensor_kind(name: &str) -> &'static str {
    if is_conv_transpose(name) {
        "dpt conv-transpose"
    } else if name.starts_with("camera_head.") {
        "camera head"
    } else if name.starts_with("depth_head.") || name.starts_with("point_head.") {
        "dpt conv"
    } else if name.contains("patch_embed.proj.") {
        "patch embed conv"
    } else if name.contains(".attn.qkv.") {
        "attn qkv"
    } else if name.contains(".attn.proj.") {
        "attn proj"
    } else if name.contains(".mlp.") {
        "mlp"
    } else {
        "other matrix"
    }
}

const KEPT: &str = "kept f32";

/// What one input tensor becomes.
#[derive(Clone, Copy, PartialEq)]
enum Out {
    F32,
    F16,
    /// The int8 values of a weight...
    I8,
    /// ...and its scales (a second output tensor of the same input).
    Scale,
}

impl Out {
    fn dtype(self) -> &'static str {
        match self {
            Out::F32 | Out::Scale => "F32",
            Out::F16 => "F16",
            Out::I8 => "I8",
        }
    }
    fn size(self) -> usize {
        match self {
            Out::F32 | Out::Scale => 4,
            Out::F16 => 2,
            Out::I8 => 1,
        }
    }
}

struct Plan<'a> {
    src: TensorView<'a>,
    out: Out,
    /// A weight matrix (reported by kind) rather than a tensor kept in f32.
    matrix: bool,
    name: String,
    shape: Vec<usize>,
}

/// Converts `input` (`.pth` or `.safetensors`) to our safetensors model file at `output`.
/// The configuration comes from the input; an input without one (an upstream checkpoint) must
/// have the published shapes, otherwise use [`convert_with_config`].
pub fn convert(input: &Path, output: &Path, dtype: TargetDtype) -> Result<ConvertReport, QuantError> {
    convert_with_config(input, output, dtype, None)
}

/// [`convert`], with the configuration to record given explicitly (it overrides the input's).
pub fn convert_with_config(
    input: &Path,
    output: &Path,
    dtype: TargetDtype,
    config: Option<&ModelConfig>,
) -> Result<ConvertReport, QuantError> {
    if same_file(input, output) {
        return Err(QuantError::format(output, "is the input file; refusing to overwrite it"));
    }
    let src = ModelFile::open(input)?;
    // Every byte is about to be read anyway: check the checksums the zero-copy open skipped.
    src.verify()?;
    let cfg = match config {
        Some(c) => {
            if let Some(p) = c.problem() {
                return Err(QuantError::new(input, Problem::Config(format!("inconsistent config: {p}"))));
            }
            *c
        }
        None => {
            if let Some(why) = src.config_mismatch() {
                return Err(QuantError::new(
                    input,
                    Problem::Config(format!(
                        "the file has no configuration and does not match the published one ({why}); give the configuration explicitly"
                    )),
                ));
            }
            src.config()
        }
    };

    // The core says which tensors it binds as matrices; the name rules cover the rest.
    let mut roles: HashMap<String, TensorRole> = HashMap::new();
    StreamVggt::tensor_specs(&cfg, &mut |name, _, role| {
        roles.insert(name.to_string(), role);
    });
    let mut plans = Vec::new();
    for t in src.tensors() {
        if t.dtype == DType::I8 {
            return Err(QuantError::new(
                input,
                Problem::Convert(format!("tensor `{}` is already int8; convert from the f32 or f16 original", t.name)),
            ));
        }
        let mut role = roles.get(t.name).copied().unwrap_or_else(|| name_role(t.name, t.shape));
        if t.shape.len() < 2 {
            // Not a matrix whatever its name; the core will report the shape when binding.
            role = TensorRole::Vector;
        }
        let out = match (role, dtype) {
            (TensorRole::Vector, _) | (_, TargetDtype::F32) => Out::F32,
            (_, TargetDtype::F16) => Out::F16,
            (TensorRole::ConvTranspose, TargetDtype::I8) => Out::F32,
            (TensorRole::Matrix, TargetDtype::I8) => Out::I8,
        };
        let matrix = role != TensorRole::Vector;
        plans.push(Plan { src: t, out, matrix, name: t.name.to_string(), shape: t.shape.to_vec() });
        if out == Out::I8 {
            let scale = format!("{}.scale", t.name);
            if src.get(&scale).is_some() {
                return Err(QuantError::new(
                    input,
                    Problem::Convert(format!("tensor `{scale}` already exists; it would clash with the int8 scales")),
                ));
            }
            plans.push(Plan { src: t, out: Out::Scale, matrix, name: scale, shape: vec![t.shape[0]] });
        }
    }
    // Widest dtype first, so every tensor starts aligned for its dtype (the data section starts
    // 8-aligned, and each group's sizes are multiples of the next group's element size).
    plans.sort_by_key(|p| std::cmp::Reverse(p.out.size()));

    let mut meta = BTreeMap::new();
    meta.insert("config".to_string(), crate::config_json::to_json(&cfg));
    meta.insert("ivggt.dtype".to_string(), dtype.as_str().to_string());
    if dtype == TargetDtype::I8 {
        meta.insert(
            "ivggt.int8".to_string(),
            "symmetric per output row: w = q * NAME.scale[row], scale = max|w_row| / 127".to_string(),
        );
    }
    let mut header = serde_json::Map::new();
    header.insert("__metadata__".into(), serde_json::to_value(&meta).unwrap_or_default());
    let mut off = 0usize;
    for p in &plans {
        let n: usize = p.shape.iter().product::<usize>() * p.out.size();
        header.insert(
            p.name.clone(),
            serde_json::json!({ "dtype": p.out.dtype(), "shape": p.shape, "data_offsets": [off, off + n] }),
        );
        off += n;
    }
    let mut htext = serde_json::to_string(&header).unwrap_or_default().into_bytes();
    htext.resize(htext.len().div_ceil(8) * 8, b' ');

    let tmp = temp_path(output);
    let result = (|| {
        let file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&tmp)
            .map_err(|e| QuantError::io(output, "create a temporary file beside the output", e))?;
        let mut w = BufWriter::with_capacity(1 << 20, file);
        let werr = |e| QuantError::io(output, "write the output", e);
        w.write_all(&(htext.len() as u64).to_le_bytes()).map_err(werr)?;
        w.write_all(&htext).map_err(werr)?;
        let mut stats: BTreeMap<&'static str, Acc> = BTreeMap::new();
        for p in &plans {
            let bytes = encode(p, input, &mut stats)?;
            w.write_all(&bytes).map_err(werr)?;
        }
        let file = w.into_inner().map_err(|e| QuantError::io(output, "write the output", e.into_error()))?;
        file.sync_all().map_err(|e| QuantError::io(output, "flush the output to disk", e))?;
        drop(file);
        // Our own reader must accept what we wrote before it takes the destination's name.
        let check = ModelFile::open(&tmp).map_err(|e| {
            QuantError::new(output, Problem::Convert(format!("the written file does not read back: {e}")))
        })?;
        if check.len() != plans.len() {
            return Err(QuantError::new(output, Problem::Convert("the written file lost tensors".into())));
        }
        drop(check);
        fs::rename(&tmp, output).map_err(|e| QuantError::io(output, "rename the temporary file over the output", e))?;
        Ok(stats)
    })();
    let stats = match result {
        Ok(s) => s,
        Err(e) => {
            let _ = fs::remove_file(&tmp);
            return Err(e);
        }
    };
    let input_bytes = fs::metadata(input).map(|m| m.len()).unwrap_or(0);
    let output_bytes = fs::metadata(output).map(|m| m.len()).unwrap_or(0);
    Ok(ConvertReport {
        input: input.to_path_buf(),
        output: output.to_path_buf(),
        dtype,
        input_bytes,
        output_bytes,
        kinds: stats.into_iter().map(|(k, a)| a.finish(k)).collect(),
        notes: src.notes().to_vec(),
    })
}

#[derive(Default)]
struct Acc {
    stored: &'static str,
    tensors: usize,
    elements: u64,
    max_err: f32,
    sum_err: f64,
    max_w: f32,
}

impl Acc {
    fn finish(self, kind: &'static str) -> KindStats {
        KindStats {
            kind,
            stored: self.stored,
            tensors: self.tensors,
            elements: self.elements,
            max_abs_err: self.max_err,
            mean_abs_err: if self.elements > 0 { self.sum_err / self.elements as f64 } else { 0.0 },
            max_abs_weight: self.max_w,
        }
    }
}

fn values(t: &TensorView<'_>) -> Vec<f32> {
    match t.dtype {
        DType::F16 => f16s(t.bytes),
        _ => f32s(t.bytes),
    }
}

/// Per-row scales `max|w| / 127` (1 for an all-zero row, so nothing divides by zero).
pub fn int8_scales(w: &[f32], rows: usize) -> Vec<f32> {
    let cols = w.len() / rows.max(1);
    (0..rows).map(|r| int8_weight_scale(w[r * cols..(r + 1) * cols].iter().fold(0f32, |m, v| m.max(v.abs())))).collect()
}

/// `round(w / scale)` clamped to `[-127, 127]` (the core's rule, `weights::int8_weight`).
pub fn int8_quantize(w: &[f32], scales: &[f32]) -> Vec<i8> {
    let cols = w.len() / scales.len().max(1);
    w.iter().enumerate().map(|(i, v)| int8_weight(*v, scales[i / cols.max(1)])).collect()
}

fn encode(p: &Plan<'_>, input: &Path, stats: &mut BTreeMap<&'static str, Acc>) -> Result<Vec<u8>, QuantError> {
    let t = &p.src;
    let kind = if p.matrix { tensor_kind(t.name) } else { KEPT };
    let cerr = |m: String| QuantError::new(input, Problem::Convert(m));
    // Bit-identity for f32 inputs kept as f32: copy the bytes, never round-trip through floats.
    if p.out == Out::F32 && t.dtype == DType::F32 {
        let a = stats.entry(kind).or_default();
        a.stored = "F32";
        a.tensors += 1;
        let n = t.bytes.len() / 4;
        a.elements += n as u64;
        a.max_w = f32s(t.bytes).iter().fold(a.max_w, |m, v| m.max(v.abs()));
        return Ok(t.bytes.to_vec());
    }
    let w = values(t);
    if p.out != Out::F32 {
        if let Some(i) = w.iter().position(|v| !v.is_finite()) {
            return Err(cerr(format!("tensor `{}` has a non-finite value at element {i}; cannot narrow it", t.name)));
        }
    }
    let rows = t.shape.first().copied().unwrap_or(1);
    let (bytes, deq): (Vec<u8>, Vec<f32>) = match p.out {
        Out::F32 => (bytemuck::cast_slice(&w).to_vec(), w.clone()),
        Out::F16 => {
            if let Some(v) = w.iter().find(|v| v.abs() > f16::MAX.to_f32()) {
                return Err(cerr(format!("tensor `{}` has the value {v}, beyond the f16 range", t.name)));
            }
            let h: Vec<f16> = w.iter().map(|&v| f16::from_f32(v)).collect();
            let deq = h.iter().map(|v| v.to_f32()).collect();
            (bytemuck::cast_slice(&h).to_vec(), deq)
        }
        Out::Scale => {
            // The scales are not weights; their tensor's error is counted with its int8 values.
            return Ok(bytemuck::cast_slice(&int8_scales(&w, rows)).to_vec());
        }
        Out::I8 => {
            let s = int8_scales(&w, rows);
            let q = int8_quantize(&w, &s);
            let cols = w.len() / rows.max(1);
            let deq = q.iter().enumerate().map(|(i, &q)| q as f32 * s[i / cols.max(1)]).collect();
            (bytemuck::cast_slice(&q).to_vec(), deq)
        }
    };
    let a = stats.entry(kind).or_default();
    a.stored = p.out.dtype();
    a.tensors += 1;
    a.elements += w.len() as u64;
    for (o, d) in w.iter().zip(&deq) {
        let e = (o - d).abs();
        a.max_err = a.max_err.max(e);
        a.sum_err += e as f64;
        a.max_w = a.max_w.max(o.abs());
    }
    Ok(bytes)
}

fn temp_path(output: &Path) -> PathBuf {
    let name = output.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "model".into());
    let nanos =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.subsec_nanos()).unwrap_or(0);
    output.with_file_name(format!(".{name}.tmp-{}-{nanos}", std::process::id()))
}

/// Whether two paths name the same existing file (also through links).
fn same_file(a: &Path, b: &Path) -> bool {
    match (fs::canonicalize(a), fs::canonicalize(b)) {
        (Ok(x), Ok(y)) if x == y => return true,
        _ => {}
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        if let (Ok(x), Ok(y)) = (fs::metadata(a), fs::metadata(b)) {
            return x.dev() == y.dev() && x.ino() == y.ino();
        }
    }
    false
}
