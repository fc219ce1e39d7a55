//! Reader for NumPy `.npy` files (format versions 1, 2 and 3), as written by `ivggt run`
//! (`depth/`, `points/`, `*_conf/`: float32, C order) and by dataset tools for ground-truth depth.
//!
//! Hand-written: the format is a magic string, a Python-literal header dict and raw data, and the
//! subset needed here (little/big-endian floats and integers, C order) is ~100 lines, smaller than
//! any crate's API surface. Fortran-ordered arrays are rejected with a clear error rather than
//! silently transposed.

use crate::error::{read_bytes, EvalError};
use std::path::Path;

/// A dense array converted to `f32`, in C (row-major) order.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// Reads `path` and converts its elements to `f32`.
pub fn read_npy(path: &Path) -> Result<NpyArray, EvalError> {
    let bytes = read_bytes(path)?;
    parse_npy(&bytes).map_err(|m| EvalError::format(path, m))
}

/// Parses the bytes of a `.npy` file; the error is a message without the file name.
pub fn parse_npy(bytes: &[u8]) -> Result<NpyArray, String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not a .npy file (missing \\x93NUMPY magic)".into());
    }
    let major = bytes[6];
    let (hlen, hstart): (usize, usize) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err("file ends inside the header".into());
            }
            (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12)
        }
        v => return Err(format!("unsupported .npy format version {v}")),
    };
    let hend = hstart.checked_add(hlen).filter(|&e| e <= bytes.len()).ok_or("file ends inside the header")?;
    let header = std::str::from_utf8(&bytes[hstart..hend]).map_err(|_| "header is not text")?;
    let descr = dict_value(header, "descr").ok_or("header has no 'descr'")?;
    let descr = descr.trim().trim_matches(|c| c == '\'' || c == '"').to_string();
    let fortran = dict_value(header, "fortran_order").ok_or("header has no 'fortran_order'")?;
    if fortran.trim().starts_with("True") {
        return Err("Fortran-ordered arrays are not supported; save with C order".into());
    }
    let shape_s = dict_value(header, "shape").ok_or("header has no 'shape'")?;
    let shape_s = shape_s.trim();
    let inner = shape_s
        .strip_prefix('(')
        .and_then(|s| s.find(')').map(|i| &s[..i]))
        .ok_or_else(|| format!("malformed shape {shape_s}"))?;
    let mut shape = Vec::new();
    for tok in inner.split(',').map(str::trim).filter(|t| !t.is_empty()) {
        shape.push(tok.parse::<usize>().map_err(|_| format!("malformed shape ({inner})"))?);
    }
    let count = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).ok_or("shape overflows")?;

    let (endian, kind) = descr.split_at(1.min(descr.len()));
    let little = match endian {
        "<" | "|" | "=" => true,
        ">" => false,
        _ => return Err(format!("unsupported dtype '{descr}'")),
    };
    let size = match kind {
        "f4" | "i4" | "u4" => 4,
        "f8" | "i8" | "u8" => 8,
        "f2" | "i2" | "u2" => 2,
        "i1" | "u1" | "b1" => 1,
        _ => return Err(format!("unsupported dtype '{descr}'")),
    };
    let body = &bytes[hend..];
    let need = count.checked_mul(size).ok_or("shape overflows")?;
    if body.len() < need {
        return Err(format!(
            "header declares {count} elements of {descr} but the file ends after {}",
            body.len() / size
        ));
    }
    let mut data = Vec::with_capacity(count);
    for c in body[..need].chunks_exact(size) {
        let mut b = [0u8; 8];
        b[..size].copy_from_slice(c);
        if !little {
            b[..size].reverse();
        }
        let v = match kind {
            "f4" => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
            "f8" => f64::from_le_bytes(b) as f32,
            "f2" => f16_to_f32(u16::from_le_bytes([b[0], b[1]])),
            "i4" => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
            "u4" => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
            "i8" => i64::from_le_bytes(b) as f32,
            "u8" => u64::from_le_bytes(b) as f32,
            "i2" => i16::from_le_bytes([b[0], b[1]]) as f32,
            "u2" => u16::from_le_bytes([b[0], b[1]]) as f32,
            "i1" => b[0] as i8 as f32,
            _ => b[0] as f32,
        };
        data.push(v);
    }
    Ok(NpyArray { shape, data })
}

/// IEEE binary16 to binary32 (subnormals, infinities and NaN included).
fn f16_to_f32(h: u16) -> f32 {
    let sign = if h & 0x8000 != 0 { -1.0f32 } else { 1.0 };
    let exp = ((h >> 10) & 0x1f) as i32;
    let frac = (h & 0x3ff) as f32;
    match exp {
        0 => sign * frac * 2f32.powi(-24),
        31 => {
            if frac == 0.0 {
                sign * f32::INFINITY
            } else {
                f32::NAN
            }
        }
        e => sign * (1.0 + frac / 1024.0) * 2f32.powi(e - 15),
    }
}

/// The text after `'key':` up to the next top-level comma (parentheses are kept together).
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let pat1 = format!("'{key}'");
    let pat2 = format!("\"{key}\"");
    let start = header.find(&pat1).map(|i| i + pat1.len()).or_else(|| header.find(&pat2).map(|i| i + pat2.len()))?;
    let rest = header[start..].trim_start().strip_prefix(':')?;
    let mut depth = 0i32;
    for (i, ch) in rest.char_indices() {
        match ch {
            '(' => depth += 1,
            ')' => depth -= 1,
            ',' | '}' if depth == 0 => return Some(&rest[..i]),
            _ => {}
        }
    }
    Some(rest)
}

/// Writes a little-endian float32 C-order `.npy` (v1). Used by tests and fixtures.
pub fn write_npy_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), EvalError> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_s = if dims.len() == 1 { format!("({},)", dims[0]) } else { format!("({})", dims.join(", ")) };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_s}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * 4);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, out).map_err(|e| EvalError::io(path, e))
}
