//! NumPy `.npy` files (format 1.0, little-endian float32, C order): the per-frame maps.

use crate::atomic::write_atomic;
use crate::error::{Error, Result};
use std::io::Write;
use std::path::Path;

/// The header of a `<f4` array of `shape`, padded so the data starts at a multiple of 64.
pub fn header(shape: &[usize]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_s = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_s}, }}");
    let unpadded = 10 + dict.len() + 1;
    dict.push_str(&" ".repeat(unpadded.next_multiple_of(64) - unpadded));
    dict.push('\n');
    let mut h = Vec::with_capacity(10 + dict.len());
    h.extend_from_slice(b"\x93NUMPY\x01\x00");
    h.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    h.extend_from_slice(dict.as_bytes());
    h
}

/// Writes `data` as a float32 array of `shape`, atomically.
pub fn write_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<()> {
    debug_assert_eq!(shape.iter().product::<usize>(), data.len());
    write_atomic(path, |w| {
        w.write_all(&header(shape))?;
        if cfg!(target_endian = "little") {
            w.write_all(bytemuck::cast_slice(data))
        } else {
            for v in data {
                w.write_all(&v.to_le_bytes())?;
            }
            Ok(())
        }
    })
}

/// Reads a float32 `.npy` written by [`write_f32`] (or by NumPy): shape and values.
pub fn read_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    let b = std::fs::read(path).map_err(|e| Error::io("cannot read", path, e))?;
    let (shape, data) = parse_f32(&b, path)?;
    Ok((
        shape,
        data.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
    ))
}

/// Value `i` of the little-endian float32 data [`parse_f32`] returns.
pub fn f32_at(data: &[u8], i: usize) -> f32 {
    f32::from_le_bytes(data[4 * i..4 * i + 4].try_into().unwrap_or([0; 4]))
}

/// The shape and the data bytes (checked to match the shape) of a float32 `.npy` file's bytes
/// `b`, read from `path` (named in errors).
pub fn parse_f32<'a>(b: &'a [u8], path: &Path) -> Result<(Vec<usize>, &'a [u8])> {
    let bad = |m: &str| Error::new(format!("{}: not a float32 .npy file: {m}", path.display()));
    if b.len() < 10 || &b[..6] != b"\x93NUMPY" {
        return Err(bad("no magic"));
    }
    let (hl, off) = match b[6] {
        1 => (u16::from_le_bytes([b[8], b[9]]) as usize, 10),
        2 | 3 if b.len() >= 12 => (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12),
        _ => return Err(bad("unknown version")),
    };
    let h = std::str::from_utf8(b.get(off..off + hl).ok_or_else(|| bad("short header"))?)
        .map_err(|_| bad("header"))?;
    if !h.contains("'descr': '<f4'") || !h.contains("'fortran_order': False") {
        return Err(bad("not little-endian float32 in C order"));
    }
    let s = h.find("'shape': (").ok_or_else(|| bad("no shape"))? + 10;
    let e = s + h[s..].find(')').ok_or_else(|| bad("shape"))?;
    let shape: Vec<usize> = h[s..e]
        .split(',')
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .map(|t| t.parse().map_err(|_| bad("shape")))
        .collect::<Result<_>>()?;
    let data = &b[off + hl..];
    let n: usize = shape.iter().product();
    if data.len() != n * 4 {
        return Err(bad("data length does not match the shape"));
    }
    Ok((shape, data))
}

#[cfg(test)]
mod tests {
    #[test]
    fn header_aligned() {
        for s in [&[3usize][..], &[56, 84], &[56, 84, 3], &[123456, 7890, 3]] {
            let h = super::header(s);
            assert_eq!(h.len() % 64, 0);
            assert_eq!(*h.last().unwrap(), b'\n');
        }
        assert!(String::from_utf8_lossy(&super::header(&[5])).contains("'shape': (5,)"));
    }

    #[test]
    fn round_trip() {
        let dir = std::env::temp_dir().join(format!("ivggt-npy-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.npy");
        let v: Vec<f32> = (0..24).map(|i| i as f32 * 0.5 - 3.0).collect();
        super::write_f32(&p, &[2, 4, 3], &v).unwrap();
        assert_eq!(super::read_f32(&p).unwrap(), (vec![2, 4, 3], v));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
