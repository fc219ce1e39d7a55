//! Point-cloud readers: PLY (`ascii`, `binary_little_endian`, `binary_big_endian`) and PCD
//! (`ascii`, `binary`, `binary_compressed`), plus a binary PLY writer.
//!
//! Only positions are read (`x`, `y`, `z` of the `vertex` element, or the `x y z` PCD fields);
//! other properties and elements (colours, normals, faces with list properties) are skipped.
//! The format is recognised from the content (`ply` magic, else a PCD header), not the extension.
//! Non-finite points are returned as they are: the caller decides whether they are an error.

use crate::error::{read_bytes, EvalError};
use std::path::Path;

/// A scalar type of a PLY property or PCD field.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl Scalar {
    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::I64 | Scalar::U64 | Scalar::F64 => 8,
        }
    }
    fn from_ply(name: &str) -> Option<Self> {
        Some(match name {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }
    fn from_pcd(ty: &str, size: usize) -> Option<Self> {
        Some(match (ty, size) {
            ("I", 1) => Scalar::I8,
            ("U", 1) => Scalar::U8,
            ("I", 2) => Scalar::I16,
            ("U", 2) => Scalar::U16,
            ("I", 4) => Scalar::I32,
            ("U", 4) => Scalar::U32,
            ("I", 8) => Scalar::I64,
            ("U", 8) => Scalar::U64,
            ("F", 4) => Scalar::F32,
            ("F", 8) => Scalar::F64,
            _ => return None,
        })
    }
    /// Decodes one value from exactly `self.size()` bytes.
    fn decode(self, b: &[u8], little: bool) -> f64 {
        let mut a = [0u8; 8];
        a[..b.len()].copy_from_slice(b);
        if !little {
            a[..b.len()].reverse();
        }
        match self {
            Scalar::I8 => a[0] as i8 as f64,
            Scalar::U8 => a[0] as f64,
            Scalar::I16 => i16::from_le_bytes([a[0], a[1]]) as f64,
            Scalar::U16 => u16::from_le_bytes([a[0], a[1]]) as f64,
            Scalar::I32 => i32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            Scalar::U32 => u32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            Scalar::F32 => f32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            Scalar::I64 => i64::from_le_bytes(a) as f64,
            Scalar::U64 => u64::from_le_bytes(a) as f64,
            Scalar::F64 => f64::from_le_bytes(a),
        }
    }
}

/// Reads the points of a PLY or PCD file.
pub fn read_cloud(path: &Path) -> Result<Vec<[f64; 3]>, EvalError> {
    let bytes = read_bytes(path)?;
    parse_cloud(&bytes).map_err(|m| EvalError::format(path, m))
}

/// Parses PLY or PCD bytes; the error is a message without the file name.
pub fn parse_cloud(bytes: &[u8]) -> Result<Vec<[f64; 3]>, String> {
    if bytes.starts_with(b"ply\n") || bytes.starts_with(b"ply\r\n") {
        parse_ply(bytes)
    } else if looks_like_pcd(bytes) {
        parse_pcd(bytes)
    } else {
        Err("not a PLY or PCD point cloud (no 'ply' magic and no PCD header)".into())
    }
}

fn looks_like_pcd(bytes: &[u8]) -> bool {
    let head = &bytes[..bytes.len().min(4096)];
    let text = String::from_utf8_lossy(head);
    text.lines().map(str::trim).find(|l| !l.is_empty() && !l.starts_with('#')).is_some_and(|l| {
        let k = l.split_whitespace().next().unwrap_or("");
        matches!(k, "VERSION" | "FIELDS" | "SIZE" | "TYPE" | "COUNT" | "WIDTH" | "HEIGHT" | "VIEWPOINT" | "POINTS" | "DATA")
    })
}

/// Splits off header lines up to and including the line for which `is_last` holds;
/// returns the lines and the offset of the first byte after that line.
fn header_lines(bytes: &[u8], is_last: impl Fn(&str) -> bool, what: &str) -> Result<(Vec<String>, usize), String> {
    let mut lines = Vec::new();
    let mut pos = 0usize;
    while pos < bytes.len() {
        let end = bytes[pos..].iter().position(|&b| b == b'\n').map(|i| pos + i);
        let (line_end, next) = match end {
            Some(e) => (e, e + 1),
            None => (bytes.len(), bytes.len()),
        };
        let line = String::from_utf8_lossy(&bytes[pos..line_end]).trim_end_matches('\r').to_string();
        pos = next;
        let last = is_last(line.trim());
        lines.push(line);
        if last {
            return Ok((lines, pos));
        }
        if lines.len() > 10_000 {
            break;
        }
    }
    Err(format!("header has no {what} line"))
}

struct PlyProp {
    name: String,
    /// `Some((count_type, item_type))` for list properties.
    list: Option<(Scalar, Scalar)>,
    ty: Scalar,
}

struct PlyElement {
    name: String,
    count: usize,
    props: Vec<PlyProp>,
}

fn parse_ply(bytes: &[u8]) -> Result<Vec<[f64; 3]>, String> {
    let (lines, body_start) = header_lines(bytes, |l| l == "end_header", "'end_header'")?;
    let mut format: Option<&str> = None;
    let mut elements: Vec<PlyElement> = Vec::new();
    for (ln, line) in lines.iter().enumerate().skip(1) {
        let toks: Vec<&str> = line.split_whitespace().collect();
        match toks.first().copied() {
            None | Some("comment") | Some("obj_info") | Some("end_header") => {}
            Some("format") => {
                let f = toks.get(1).copied().ok_or("header 'format' line has no format")?;
                format = Some(match f {
                    "ascii" => "ascii",
                    "binary_little_endian" => "le",
                    "binary_big_endian" => "be",
                    other => return Err(format!("unknown PLY format '{other}'")),
                });
            }
            Some("element") => {
                if toks.len() < 3 {
                    return Err(format!("header line {}: malformed element line '{line}'", ln + 1));
                }
                let count = toks[2]
                    .parse::<usize>()
                    .map_err(|_| format!("header line {}: element count '{}' is not a number", ln + 1, toks[2]))?;
                elements.push(PlyElement { name: toks[1].to_string(), count, props: Vec::new() });
            }
            Some("property") => {
                let el = elements
                    .last_mut()
                    .ok_or_else(|| format!("header line {}: property before any element", ln + 1))?;
                let bad = || format!("header line {}: malformed property line '{line}'", ln + 1);
                let ty_of = |t: &str| Scalar::from_ply(t).ok_or_else(|| format!("header line {}: unknown property type '{t}'", ln + 1));
                if toks.get(1) == Some(&"list") {
                    if toks.len() < 5 {
                        return Err(bad());
                    }
                    let ct = ty_of(toks[2])?;
                    let it = ty_of(toks[3])?;
                    el.props.push(PlyProp { name: toks[4].to_string(), list: Some((ct, it)), ty: it });
                } else {
                    if toks.len() < 3 {
                        return Err(bad());
                    }
                    el.props.push(PlyProp { name: toks[2].to_string(), list: None, ty: ty_of(toks[1])? });
                }
            }
            Some(other) => return Err(format!("header line {}: unknown keyword '{other}'", ln + 1)),
        }
    }
    let format = format.ok_or("header has no 'format' line")?;
    let vi = elements.iter().position(|e| e.name == "vertex").ok_or("header declares no 'vertex' element")?;
    let find = |n: &str| elements[vi].props.iter().position(|p| p.name == n && p.list.is_none());
    let (ix, iy, iz) = match (find("x"), find("y"), find("z")) {
        (Some(a), Some(b), Some(c)) => (a, b, c),
        _ => return Err("vertex element lacks scalar x, y and z properties".into()),
    };
    let body = &bytes[body_start..];
    if format == "ascii" {
        let text = String::from_utf8_lossy(body);
        let mut toks = text.split_whitespace();
        // Elements before the vertex element: skip their values (lists need their counts).
        for el in &elements[..vi] {
            for r in 0..el.count {
                for p in &el.props {
                    let n = match p.list {
                        Some(_) => toks
                            .next()
                            .and_then(|t| t.parse::<f64>().ok())
                            .ok_or_else(|| format!("element '{}' row {r}: missing or bad list count", el.name))?
                            as usize,
                        None => 1,
                    };
                    for _ in 0..n {
                        toks.next().ok_or_else(|| format!("header declares {} '{}' rows but the file ends after {r}", el.count, el.name))?;
                    }
                }
            }
        }
        let el = &elements[vi];
        // Each value takes at least two bytes ("0 "): never reserve more than the file can hold.
        let mut pts = Vec::with_capacity(el.count.min(body.len() / (2 * el.props.len()).max(1)));
        let mut vals = vec![0f64; el.props.len()];
        for r in 0..el.count {
            for (k, p) in el.props.iter().enumerate() {
                let t = toks
                    .next()
                    .ok_or_else(|| format!("header declares {} vertices but the file ends after {r}", el.count))?;
                let n = match p.list {
                    Some(_) => t.parse::<f64>().map_err(|_| format!("vertex {r}: bad list count '{t}'"))? as usize,
                    None => {
                        vals[k] = parse_ascii_number(t).ok_or_else(|| format!("vertex {r}: '{t}' is not a number"))?;
                        0
                    }
                };
                for _ in 0..n {
                    toks.next().ok_or_else(|| format!("header declares {} vertices but the file ends after {r}", el.count))?;
                }
            }
            pts.push([vals[ix], vals[iy], vals[iz]]);
        }
        Ok(pts)
    } else {
        let little = format == "le";
        let mut pos = 0usize;
        for el in &elements[..vi] {
            for r in 0..el.count {
                for p in &el.props {
                    pos = skip_binary_prop(body, pos, p, little)
                        .ok_or_else(|| format!("header declares {} '{}' rows but the file ends after {r}", el.count, el.name))?;
                }
            }
        }
        let el = &elements[vi];
        let fixed: Option<Vec<usize>> = if el.props.iter().all(|p| p.list.is_none()) {
            let mut offs = Vec::new();
            let mut o = 0;
            for p in &el.props {
                offs.push(o);
                o += p.ty.size();
            }
            offs.push(o);
            Some(offs)
        } else {
            None
        };
        let min_rec: usize = el.props.iter().map(|p| p.list.map_or(p.ty.size(), |(c, _)| c.size())).sum();
        let mut pts = Vec::with_capacity(el.count.min(body.len() / min_rec.max(1)));
        if let Some(offs) = fixed {
            // Fast path: fixed-size records.
            let stride = *offs.last().unwrap_or(&0);
            let avail = (body.len() - pos.min(body.len())) / stride.max(1);
            if avail < el.count {
                return Err(format!("header declares {} vertices but the file ends after {avail}", el.count));
            }
            for r in 0..el.count {
                let rec = &body[pos + r * stride..pos + (r + 1) * stride];
                let get = |k: usize| el.props[k].ty.decode(&rec[offs[k]..offs[k] + el.props[k].ty.size()], little);
                pts.push([get(ix), get(iy), get(iz)]);
            }
        } else {
            let mut vals = vec![0f64; el.props.len()];
            for r in 0..el.count {
                for (k, p) in el.props.iter().enumerate() {
                    if p.list.is_none() {
                        let s = p.ty.size();
                        let b = body
                            .get(pos..pos + s)
                            .ok_or_else(|| format!("header declares {} vertices but the file ends after {r}", el.count))?;
                        vals[k] = p.ty.decode(b, little);
                        pos += s;
                    } else {
                        pos = skip_binary_prop(body, pos, p, little)
                            .ok_or_else(|| format!("header declares {} vertices but the file ends after {r}", el.count))?;
                    }
                }
                pts.push([vals[ix], vals[iy], vals[iz]]);
            }
        }
        Ok(pts)
    }
}

fn parse_ascii_number(t: &str) -> Option<f64> {
    match t.to_ascii_lowercase().as_str() {
        "nan" | "-nan" | "+nan" => Some(f64::NAN),
        _ => t.parse::<f64>().ok(),
    }
}

fn skip_binary_prop(body: &[u8], pos: usize, p: &PlyProp, little: bool) -> Option<usize> {
    match p.list {
        None => {
            let e = pos + p.ty.size();
            (e <= body.len()).then_some(e)
        }
        Some((ct, it)) => {
            let c = ct.decode(body.get(pos..pos + ct.size())?, little);
            if !(c >= 0.0) {
                return None;
            }
            let e = pos + ct.size() + c as usize * it.size();
            (e <= body.len()).then_some(e)
        }
    }
}

struct PcdField {
    name: String,
    ty: Scalar,
    count: usize,
}

fn parse_pcd(bytes: &[u8]) -> Result<Vec<[f64; 3]>, String> {
    let (lines, body_start) = header_lines(bytes, |l| l.starts_with("DATA"), "'DATA'")?;
    let mut names: Vec<String> = Vec::new();
    let mut sizes: Vec<usize> = Vec::new();
    let mut types: Vec<String> = Vec::new();
    let mut counts: Vec<usize> = Vec::new();
    let mut width: Option<usize> = None;
    let mut height: usize = 1;
    let mut points: Option<usize> = None;
    let mut data = String::new();
    for line in &lines {
        let toks: Vec<&str> = line.split_whitespace().collect();
        let Some(&key) = toks.first() else { continue };
        let rest = &toks[1..];
        let nums = |what: &str| -> Result<Vec<usize>, String> {
            rest.iter().map(|t| t.parse::<usize>().map_err(|_| format!("{what} value '{t}' is not a number"))).collect()
        };
        match key {
            k if k.starts_with('#') => {}
            "VERSION" | "VIEWPOINT" => {}
            "FIELDS" | "COLUMNS" => names = rest.iter().map(|s| s.to_string()).collect(),
            "SIZE" => sizes = nums("SIZE")?,
            "TYPE" => types = rest.iter().map(|s| s.to_string()).collect(),
            "COUNT" => counts = nums("COUNT")?,
            "WIDTH" => width = nums("WIDTH")?.first().copied(),
            "HEIGHT" => height = nums("HEIGHT")?.first().copied().unwrap_or(1),
            "POINTS" => points = nums("POINTS")?.first().copied(),
            "DATA" => data = rest.first().map(|s| s.to_string()).unwrap_or_default(),
            other => return Err(format!("unknown PCD header keyword '{other}'")),
        }
    }
    if names.is_empty() {
        return Err("PCD header has no FIELDS".into());
    }
    if counts.is_empty() {
        counts = vec![1; names.len()];
    }
    if sizes.len() != names.len() || types.len() != names.len() || counts.len() != names.len() {
        return Err(format!(
            "PCD header lists {} FIELDS but {} SIZE, {} TYPE and {} COUNT entries",
            names.len(),
            sizes.len(),
            types.len(),
            counts.len()
        ));
    }
    let mut fields = Vec::new();
    for i in 0..names.len() {
        let ty = Scalar::from_pcd(&types[i], sizes[i])
            .ok_or_else(|| format!("field '{}' has unsupported TYPE {} SIZE {}", names[i], types[i], sizes[i]))?;
        fields.push(PcdField { name: names[i].clone(), ty, count: counts[i] });
    }
    let n = match (points, width) {
        (Some(p), _) => p,
        (None, Some(w)) => w * height,
        (None, None) => return Err("PCD header has neither POINTS nor WIDTH".into()),
    };
    let fpos = |nm: &str| fields.iter().position(|f| f.name == nm);
    let (ix, iy, iz) = match (fpos("x"), fpos("y"), fpos("z")) {
        (Some(a), Some(b), Some(c)) => (a, b, c),
        _ => return Err("PCD FIELDS lack x, y and z".into()),
    };
    // Offsets of each field within a packed record.
    let mut offs = Vec::with_capacity(fields.len() + 1);
    let mut o = 0usize;
    for f in &fields {
        offs.push(o);
        o += f.ty.size() * f.count;
    }
    let rec = o;
    let body = &bytes[body_start..];
    let mut pts = Vec::with_capacity(n.min(body.len() / rec.max(1)));
    match data.as_str() {
        "ascii" => {
            let text = String::from_utf8_lossy(body);
            let per: usize = fields.iter().map(|f| f.count).sum();
            let col = |k: usize| fields[..k].iter().map(|f| f.count).sum::<usize>();
            let (cx, cy, cz) = (col(ix), col(iy), col(iz));
            let mut got = 0usize;
            for line in text.lines() {
                let t: Vec<&str> = line.split_whitespace().collect();
                if t.is_empty() {
                    continue;
                }
                if got == n {
                    break;
                }
                if t.len() < per {
                    return Err(format!("data line for point {got} has {} values, FIELDS/COUNT need {per}", t.len()));
                }
                let v = |c: usize| parse_ascii_number(t[c]).ok_or_else(|| format!("point {got}: '{}' is not a number", t[c]));
                pts.push([v(cx)?, v(cy)?, v(cz)?]);
                got += 1;
            }
            if got < n {
                return Err(format!("header declares {n} points but the file ends after {got}"));
            }
        }
        "binary" => {
            let avail = body.len() / rec.max(1);
            if avail < n {
                return Err(format!("header declares {n} points but the file ends after {avail}"));
            }
            for r in 0..n {
                let b = &body[r * rec..(r + 1) * rec];
                let g = |k: usize| fields[k].ty.decode(&b[offs[k]..offs[k] + fields[k].ty.size()], true);
                pts.push([g(ix), g(iy), g(iz)]);
            }
        }
        "binary_compressed" => {
            if body.len() < 8 {
                return Err("binary_compressed data ends before its 8-byte size header".into());
            }
            let csize = u32::from_le_bytes([body[0], body[1], body[2], body[3]]) as usize;
            let usize_ = u32::from_le_bytes([body[4], body[5], body[6], body[7]]) as usize;
            if body.len() - 8 < csize {
                return Err(format!(
                    "binary_compressed header declares {csize} compressed bytes but the file ends after {}",
                    body.len() - 8
                ));
            }
            let need = rec.checked_mul(n).ok_or("POINTS overflows")?;
            if usize_ != need {
                return Err(format!(
                    "binary_compressed data declares {usize_} uncompressed bytes but {n} points of {rec} bytes need {need}"
                ));
            }
            // LZF expands at most ~88x (3 input bytes for 264 output bytes): a larger
            // declared size is corrupt, and must not be allocated.
            if usize_ > csize.saturating_mul(90).saturating_add(64) {
                return Err(format!(
                    "binary_compressed data declares {usize_} uncompressed bytes from only {csize} compressed bytes"
                ));
            }
            let raw = crate::lzf::decompress(&body[8..8 + csize], usize_)?;
            // PCL stores compressed data field by field (structure of arrays): all the
            // points' x, then all y, ... each block `n * size * count` bytes long.
            let block = |k: usize| offs[k] * n;
            for r in 0..n {
                let g = |k: usize| {
                    let s = fields[k].ty.size();
                    let at = block(k) + r * s * fields[k].count;
                    fields[k].ty.decode(&raw[at..at + s], true)
                };
                pts.push([g(ix), g(iy), g(iz)]);
            }
        }
        other => return Err(format!("unknown PCD DATA type '{other}'")),
    }
    Ok(pts)
}

/// Writes `points` as a binary little-endian PLY with float `x y z` (and, if given,
/// uchar `red green blue`), the layout `ivggt run` uses for `cloud.ply`.
pub fn write_ply_binary(path: &Path, points: &[[f64; 3]], colors: Option<&[[u8; 3]]>) -> Result<(), EvalError> {
    let mut out = Vec::with_capacity(200 + points.len() * 15);
    out.extend_from_slice(b"ply\nformat binary_little_endian 1.0\n");
    out.extend_from_slice(format!("element vertex {}\n", points.len()).as_bytes());
    out.extend_from_slice(b"property float x\nproperty float y\nproperty float z\n");
    if colors.is_some() {
        out.extend_from_slice(b"property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    out.extend_from_slice(b"end_header\n");
    for (i, p) in points.iter().enumerate() {
        for c in p {
            out.extend_from_slice(&(*c as f32).to_le_bytes());
        }
        if let Some(cs) = colors {
            out.extend_from_slice(&cs.get(i).copied().unwrap_or([0, 0, 0]));
        }
    }
    std::fs::write(path, out).map_err(|e| EvalError::io(path, e))
}
