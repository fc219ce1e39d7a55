//! The safetensors header: an 8-byte little-endian length, a JSON table of tensors, then the
//! data section. This module trusts nothing in it: every offset, size and overlap is checked
//! against the bytes actually present before any tensor is handed out.
//!
//! Hand-written rather than `safetensors::SafeTensors::read_metadata` because that parser's
//! errors do not say which tensors overlap or where the gap is ("invalid offset for tensor"),
//! and it sizes dtypes we cannot run. The tests check that every header accepted here is
//! accepted by the reference crate as well.

use crate::error::Problem;
use ivggt_core::weights::DType;
use std::collections::BTreeMap;

/// Same bound as the reference crate: a header is a table of names, never this large.
pub const MAX_HEADER_BYTES: u64 = 100_000_000;

/// A validated header.
#[derive(Debug, Clone)]
pub struct Header {
    /// `__metadata__` (string to string).
    pub metadata: BTreeMap<String, String>,
    /// Tensors sorted by their offset in the data section.
    pub tensors: Vec<HeaderTensor>,
    /// Offset of the data section in the file (`8 + header length`).
    pub data_start: usize,
}

/// One tensor of the table; `start..end` is relative to the data section and lies inside it.
#[derive(Debug, Clone)]
pub struct HeaderTensor {
    pub name: String,
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub start: usize,
    pub end: usize,
}

/// The safetensors name of a dtype we read, and its element size.
pub fn dtype_from_str(s: &str) -> Option<DType> {
    Some(match s {
        "F32" => DType::F32,
        "F16" => DType::F16,
        "BF16" => DType::BF16,
        "I8" => DType::I8,
        _ => return None,
    })
}

/// Parses and validates the header of the whole file `file`. The data section must be covered
/// exactly: no overlaps, no gaps, no trailing bytes (as the safetensors format requires).
pub fn parse(file: &[u8]) -> Result<Header, Problem> {
    let fmt = |m: String| Problem::Format(m);
    if file.len() < 8 {
        return Err(fmt(format!("file is {} bytes, too short for a safetensors header (truncated?)", file.len())));
    }
    let mut len8 = [0u8; 8];
    len8.copy_from_slice(&file[..8]);
    let n = u64::from_le_bytes(len8);
    let after = (file.len() - 8) as u64;
    if n > MAX_HEADER_BYTES {
        return Err(fmt(format!("header length {n} is implausible (more than {MAX_HEADER_BYTES} bytes)")));
    }
    if n > after {
        return Err(fmt(format!(
            "header claims {n} bytes but only {after} bytes follow the length prefix (truncated file?)"
        )));
    }
    let data_start = 8 + n as usize;
    let text = std::str::from_utf8(&file[8..data_start])
        .map_err(|e| fmt(format!("header is not UTF-8 (byte {})", 8 + e.valid_up_to())))?;
    let obj: Object = serde_json::from_str(text).map_err(|e| fmt(format!("header is not a JSON object: {e}")))?;
    let data_len = file.len() - data_start;

    let mut metadata = BTreeMap::new();
    let mut tensors = Vec::with_capacity(obj.0.len());
    for (name, raw) in &obj.0 {
        if name == "__metadata__" {
            let m: Object = serde_json::from_str(raw.get())
                .map_err(|e| fmt(format!("`__metadata__` is not a JSON object: {e}")))?;
            for (k, v) in m.0 {
                let s: String = serde_json::from_str(v.get())
                    .map_err(|_| fmt(format!("`__metadata__` entry `{k}` is not a string")))?;
                metadata.insert(k, s);
            }
            continue;
        }
        let o: Object = serde_json::from_str(raw.get())
            .map_err(|e| fmt(format!("tensor `{name}`: entry is not a JSON object: {e}")))?;
        let mut fields = serde_json::Map::new();
        for (k, v) in o.0 {
            let v: serde_json::Value =
                serde_json::from_str(v.get()).map_err(|e| fmt(format!("tensor `{name}`: field `{k}`: {e}")))?;
            fields.insert(k, v);
        }
        tensors.push(entry(name, &serde_json::Value::Object(fields), data_len)?);
    }

    tensors.sort_by_key(|t| (t.start, t.end));
    let mut covered = 0usize;
    let mut prev: Option<&HeaderTensor> = None;
    for t in &tensors {
        if t.start < covered {
            // `prev` is set whenever `covered > 0`.
            let p = prev.map(|p| (p.name.as_str(), p.start, p.end)).unwrap_or(("?", 0, 0));
            return Err(fmt(format!(
                "tensors `{}` (bytes {}..{}) and `{}` (bytes {}..{}) overlap",
                p.0, p.1, p.2, t.name, t.start, t.end
            )));
        }
        if t.start > covered {
            return Err(fmt(format!(
                "bytes {covered}..{} of the data section belong to no tensor (before `{}`)",
                t.start, t.name
            )));
        }
        covered = t.end;
        if t.end > t.start || prev.is_none() {
            prev = Some(t);
        }
    }
    if covered != data_len {
        return Err(fmt(format!(
            "the data section has {data_len} bytes but the tensors cover only {covered} (trailing bytes)"
        )));
    }
    Ok(Header { metadata, tensors, data_start })
}

/// A JSON object read key by key: a repeated key is an error, not "the last one wins" (a
/// header with two entries for one tensor is ambiguous, and readers disagree on it).
struct Object(Vec<(String, Box<serde_json::value::RawValue>)>);

impl<'de> serde::Deserialize<'de> for Object {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Object;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, mut m: A) -> Result<Object, A::Error> {
                let mut v: Vec<(String, Box<serde_json::value::RawValue>)> = Vec::new();
                let mut seen = std::collections::HashSet::new();
                while let Some((k, raw)) = m.next_entry::<String, Box<serde_json::value::RawValue>>()? {
                    if !seen.insert(k.clone()) {
                        return Err(serde::de::Error::custom(format!("key `{k}` appears twice")));
                    }
                    v.push((k, raw));
                }
                Ok(Object(v))
            }
        }
        d.deserialize_map(V)
    }
}

fn entry(name: &str, v: &serde_json::Value, data_len: usize) -> Result<HeaderTensor, Problem> {
    let fmt = |m: String| Problem::Format(m);
    let o = v.as_object().ok_or_else(|| fmt(format!("tensor `{name}`: entry is not a JSON object")))?;
    let dtype_s = o
        .get("dtype")
        .and_then(|d| d.as_str())
        .ok_or_else(|| fmt(format!("tensor `{name}`: missing or non-string `dtype`")))?;
    let dtype = dtype_from_str(dtype_s)
        .ok_or_else(|| Problem::UnsupportedDtype { tensor: name.to_string(), dtype: dtype_s.to_string() })?;
    let shape_v = o
        .get("shape")
        .and_then(|s| s.as_array())
        .ok_or_else(|| fmt(format!("tensor `{name}`: missing or non-array `shape`")))?;
    let mut shape = Vec::with_capacity(shape_v.len());
    for d in shape_v {
        let d = d
            .as_u64()
            .and_then(|d| usize::try_from(d).ok())
            .ok_or_else(|| fmt(format!("tensor `{name}`: shape {} is not a list of sizes", short(shape_v))))?;
        shape.push(d);
    }
    let off = o
        .get("data_offsets")
        .and_then(|s| s.as_array())
        .ok_or_else(|| fmt(format!("tensor `{name}`: missing or non-array `data_offsets`")))?;
    let offs: Option<Vec<usize>> = off.iter().map(|x| x.as_u64().and_then(|x| usize::try_from(x).ok())).collect();
    let (start, end) = match offs.as_deref() {
        Some([s, e]) => (*s, *e),
        _ => return Err(fmt(format!("tensor `{name}`: data_offsets {} is not a pair of offsets", short(off)))),
    };
    if end < start {
        return Err(fmt(format!("tensor `{name}` has data_offsets [{start}, {end}]: end before start")));
    }
    if end > data_len {
        return Err(fmt(format!(
            "tensor `{name}` claims bytes {start}..{end} but the data section has {data_len} bytes"
        )));
    }
    let bytes = shape
        .iter()
        .try_fold(dtype.size(), |a, &d| a.checked_mul(d))
        .ok_or_else(|| fmt(format!("tensor `{name}`: shape {shape:?} overflows")))?;
    if bytes != end - start {
        return Err(fmt(format!(
            "tensor `{name}` has shape {shape:?} of {} ({bytes} bytes) but its offsets span {} bytes",
            dtype.as_str(),
            end - start
        )));
    }
    Ok(HeaderTensor { name: name.to_string(), dtype, shape, start, end })
}

/// A JSON array for a message, cut short: it comes from the file and may be huge.
fn short(v: &[serde_json::Value]) -> String {
    let mut s = serde_json::to_string(v).unwrap_or_default();
    if s.len() > 80 {
        let cut = (0..=80).rev().find(|&i| s.is_char_boundary(i)).unwrap_or(0);
        s.truncate(cut);
        s.push_str("...");
    }
    s
}
