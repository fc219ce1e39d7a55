//! Binary little-endian PLY point clouds: `x y z` (float) and `red green blue` (uchar).

use crate::atomic::write_atomic;
use crate::error::{Error, Result};
use std::io::Write;
use std::path::Path;

pub fn header(n: usize) -> String {
    format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by ivggt\nelement vertex {n}\n\
         property float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
}

/// Writes the points `(xyz, rgb)` produced by `points` (exactly `n` of them), atomically.
pub fn write(
    path: &Path,
    n: usize,
    points: impl Iterator<Item = ([f32; 3], [u8; 3])>,
) -> Result<()> {
    write_atomic(path, |w| {
        w.write_all(header(n).as_bytes())?;
        let mut k = 0;
        for (p, c) in points {
            for v in p {
                w.write_all(&v.to_le_bytes())?;
            }
            w.write_all(&c)?;
            k += 1;
        }
        if k != n {
            return Err(std::io::Error::other(format!(
                "{k} points written, {n} announced"
            )));
        }
        Ok(())
    })
}

/// Reads a PLY written by [`write`]: the points and colours.
pub fn read(path: &Path) -> Result<Vec<([f32; 3], [u8; 3])>> {
    let b = std::fs::read(path).map_err(|e| Error::io("cannot read", path, e))?;
    let bad = |m: &str| Error::new(format!("{}: not an ivggt PLY: {m}", path.display()));
    let end = b
        .windows(11)
        .position(|w| w == b"end_header\n")
        .ok_or_else(|| bad("no end_header"))?
        + 11;
    let h = std::str::from_utf8(&b[..end]).map_err(|_| bad("header"))?;
    let n: usize = h
        .lines()
        .find_map(|l| l.strip_prefix("element vertex "))
        .and_then(|v| v.trim().parse().ok())
        .ok_or_else(|| bad("no vertex count"))?;
    if h != header(n) {
        return Err(bad("unexpected header"));
    }
    let body = &b[end..];
    if body.len() != n * 15 {
        return Err(bad("body length does not match the vertex count"));
    }
    Ok(body
        .chunks_exact(15)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
            ([f(0), f(4), f(8)], [c[12], c[13], c[14]])
        })
        .collect())
}
