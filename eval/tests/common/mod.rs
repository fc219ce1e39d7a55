//! Shared test helpers: a seeded RNG, synthetic scenes, brute-force references and
//! independent writers for the file formats (so readers are checked against a second
//! implementation, not against themselves).
#![allow(dead_code)]

use ivggt_eval::align::Sim3;
use nalgebra::{Matrix3, Rotation3, Vector3};
use std::path::{Path, PathBuf};

/// SplitMix64 with Box–Muller normals.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed)
    }
    pub fn u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn f(&mut self) -> f64 {
        (self.u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    pub fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.f()
    }
    pub fn normal(&mut self) -> f64 {
        let u1 = self.f().max(1e-300);
        let u2 = self.f();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// A fresh, empty temporary folder for one test.
pub fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ivggt-eval-test-{}-{}", name, std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The similarity with rotation `angle_deg` about `axis`.
pub fn sim3(scale: f64, axis: [f64; 3], angle_deg: f64, t: [f64; 3]) -> Sim3 {
    let r = Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(Vector3::from(axis)), angle_deg.to_radians());
    let m = r.matrix();
    Sim3 {
        scale,
        rotation: [[m[(0, 0)], m[(0, 1)], m[(0, 2)]], [m[(1, 0)], m[(1, 1)], m[(1, 2)]], [m[(2, 0)], m[(2, 1)], m[(2, 2)]]],
        translation: t,
    }
}

pub fn mat(r: &[[f64; 3]; 3]) -> Matrix3<f64> {
    Matrix3::new(r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2], r[2][0], r[2][1], r[2][2])
}

/// Angle in degrees between two rotations.
pub fn rot_diff_deg(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> f64 {
    // atan2(sin, cos) keeps full precision for small angles, unlike acos near 1.
    let d = mat(a).transpose() * mat(b);
    let s = ((d[(2, 1)] - d[(1, 2)]).powi(2) + (d[(0, 2)] - d[(2, 0)]).powi(2) + (d[(1, 0)] - d[(0, 1)]).powi(2)).sqrt() / 2.0;
    s.atan2((d.trace() - 1.0) / 2.0).to_degrees()
}

/// Room dimensions used by the synthetic scenes (metres).
pub const ROOM: [f64; 3] = [4.0, 3.0, 2.5];
/// A box standing in one corner, so that the room has no symmetry ICP could lock onto.
pub const FURNITURE: ([f64; 3], [f64; 3]) = ([0.3, 0.4, 0.0], [1.5, 1.2, 0.8]);

/// Points on the inside of the room box and on the outside of the corner box, on a regular grid
/// of spacing `h` (grid jittered by `offset` in (0, 1) cells so two samplings can differ).
pub fn room(h: f64, offset: f64) -> Vec<[f64; 3]> {
    let mut pts = Vec::new();
    let mut face = |origin: [f64; 3], u: [f64; 3], v: [f64; 3], lu: f64, lv: f64| {
        let nu = (lu / h).floor() as usize;
        let nv = (lv / h).floor() as usize;
        for i in 0..nu {
            for j in 0..nv {
                let a = (i as f64 + offset) * h;
                let b = (j as f64 + offset) * h;
                if a > lu || b > lv {
                    continue;
                }
                pts.push([0, 1, 2].map(|k| origin[k] + a * u[k] + b * v[k]));
            }
        }
    };
    let [x, y, z] = ROOM;
    let ex = [1.0, 0.0, 0.0];
    let ey = [0.0, 1.0, 0.0];
    let ez = [0.0, 0.0, 1.0];
    face([0.0, 0.0, 0.0], ex, ey, x, y); // floor
    face([0.0, 0.0, z], ex, ey, x, y); // ceiling
    face([0.0, 0.0, 0.0], ex, ez, x, z); // wall y = 0
    face([0.0, y, 0.0], ex, ez, x, z); // wall y = Y
    face([0.0, 0.0, 0.0], ey, ez, y, z); // wall x = 0
    face([x, 0.0, 0.0], ey, ez, y, z); // wall x = X
    let (lo, hi) = FURNITURE;
    let d = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
    face([lo[0], lo[1], hi[2]], ex, ey, d[0], d[1]); // top
    face([lo[0], lo[1], lo[2]], ex, ez, d[0], d[2]);
    face([lo[0], hi[1], lo[2]], ex, ez, d[0], d[2]);
    face([lo[0], lo[1], lo[2]], ey, ez, d[1], d[2]);
    face([hi[0], lo[1], lo[2]], ey, ez, d[1], d[2]);
    pts
}

/// A regular grid on the plane through `origin` spanned by unit `u`, `v`.
pub fn plane(origin: [f64; 3], u: [f64; 3], v: [f64; 3], n: usize, h: f64) -> Vec<[f64; 3]> {
    let mut pts = Vec::new();
    for i in 0..n {
        for j in 0..n {
            let (a, b) = (i as f64 * h, j as f64 * h);
            pts.push([0, 1, 2].map(|k| origin[k] + a * u[k] + b * v[k]));
        }
    }
    pts
}

pub fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
}

/// O(N·M) nearest neighbour: (index, distance).
pub fn brute_nn(set: &[[f64; 3]], q: &[f64; 3]) -> (usize, f64) {
    let mut best = (0, f64::INFINITY);
    for (i, p) in set.iter().enumerate() {
        let d = dist(p, q);
        if d < best.1 {
            best = (i, d);
        }
    }
    best
}

/// Median by full sort (numpy convention).
pub fn sorted_median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        (s[n / 2 - 1] + s[n / 2]) / 2.0
    }
}

pub fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

// ----- independent writers -----

/// PLY with float x y z and a uchar colour, optionally followed by a face element with lists.
pub fn ply_bytes(points: &[[f64; 3]], format: &str, declared: Option<usize>) -> Vec<u8> {
    let n = declared.unwrap_or(points.len());
    let mut out = format!(
        "ply\nformat {format} 1.0\ncomment test fixture\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
    )
    .into_bytes();
    match format {
        "ascii" => {
            for p in points {
                out.extend_from_slice(format!("{} {} {} 10 20 30\n", p[0] as f32, p[1] as f32, p[2] as f32).as_bytes());
            }
            if declared.is_none() {
                out.extend_from_slice(b"3 0 1 2\n");
            }
        }
        _ => {
            let be = format == "binary_big_endian";
            for p in points {
                for c in p {
                    let b = if be { (*c as f32).to_be_bytes() } else { (*c as f32).to_le_bytes() };
                    out.extend_from_slice(&b);
                }
                out.extend_from_slice(&[10, 20, 30]);
            }
            if declared.is_none() {
                out.push(3);
                for i in 0..3i32 {
                    out.extend_from_slice(&if be { i.to_be_bytes() } else { i.to_le_bytes() });
                }
            }
        }
    }
    out
}

/// A greedy LZF compressor (brute-force match search over the last 1 KiB), independent of
/// the reader's decompressor; emits both literal runs and back-references.
pub fn lzf_compress(input: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut lit: Vec<u8> = Vec::new();
    let flush = |lit: &mut Vec<u8>, out: &mut Vec<u8>| {
        for chunk in lit.chunks(32) {
            out.push((chunk.len() - 1) as u8);
            out.extend_from_slice(chunk);
        }
        lit.clear();
    };
    let mut i = 0;
    while i < input.len() {
        let mut best_len = 0;
        let mut best_off = 0;
        let start = i.saturating_sub(1024); // a small window keeps the brute-force search quick
        for j in start..i {
            let mut l = 0;
            while i + l < input.len() && l < 264 && input[j + l] == input[i + l] {
                l += 1;
            }
            if l > best_len {
                best_len = l;
                best_off = i - j;
            }
        }
        if best_len >= 3 {
            flush(&mut lit, &mut out);
            let len = best_len - 2;
            let off = best_off - 1;
            if len < 7 {
                out.push(((len << 5) | (off >> 8)) as u8);
            } else {
                out.push(((7 << 5) | (off >> 8)) as u8);
                out.push((len - 7) as u8);
            }
            out.push((off & 0xff) as u8);
            i += best_len;
        } else {
            lit.push(input[i]);
            i += 1;
        }
    }
    flush(&mut lit, &mut out);
    out
}

/// PCD with fields x y z (F4) and an rgb-like U4 field in between, in the given DATA mode.
pub fn pcd_bytes(points: &[[f64; 3]], data: &str) -> Vec<u8> {
    let n = points.len();
    let mut out = format!(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y rgb z\nSIZE 4 4 4 4\nTYPE F F U F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    )
    .into_bytes();
    let rgb = |i: usize| (i as u32).wrapping_mul(2654435761);
    match data {
        "ascii" => {
            for (i, p) in points.iter().enumerate() {
                out.extend_from_slice(format!("{} {} {} {}\n", p[0] as f32, p[1] as f32, rgb(i), p[2] as f32).as_bytes());
            }
        }
        "binary" => {
            for (i, p) in points.iter().enumerate() {
                out.extend_from_slice(&(p[0] as f32).to_le_bytes());
                out.extend_from_slice(&(p[1] as f32).to_le_bytes());
                out.extend_from_slice(&rgb(i).to_le_bytes());
                out.extend_from_slice(&(p[2] as f32).to_le_bytes());
            }
        }
        "binary_compressed" => {
            let mut raw = Vec::new();
            for p in points {
                raw.extend_from_slice(&(p[0] as f32).to_le_bytes());
            }
            for p in points {
                raw.extend_from_slice(&(p[1] as f32).to_le_bytes());
            }
            for i in 0..n {
                raw.extend_from_slice(&rgb(i).to_le_bytes());
            }
            for p in points {
                raw.extend_from_slice(&(p[2] as f32).to_le_bytes());
            }
            let c = lzf_compress(&raw);
            out.extend_from_slice(&(c.len() as u32).to_le_bytes());
            out.extend_from_slice(&(raw.len() as u32).to_le_bytes());
            out.extend_from_slice(&c);
        }
        _ => unreachable!(),
    }
    out
}

pub fn write(path: &Path, bytes: &[u8]) {
    std::fs::write(path, bytes).unwrap();
}

/// Rounds to f32 like the fixtures do.
pub fn f32ify(p: &[[f64; 3]]) -> Vec<[f64; 3]> {
    p.iter().map(|q| q.map(|c| c as f32 as f64)).collect()
}

/// The box corner: a 2 × 2 m floor (z = 0) and two 2 × 1.5 m walls (y = 0 and x = 0)
/// meeting at the origin, `n` points spread uniformly by area (seeded). No proper rotation maps
/// it onto itself (the floor is larger than the walls), so its alignment is unique.
pub fn box_corner(n: usize, seed: u64) -> Vec<[f64; 3]> {
    let mut rng = Rng::new(seed);
    // Areas 4, 3, 3 m².
    (0..n)
        .map(|_| {
            let a = rng.range(0.0, 2.0);
            match rng.range(0.0, 10.0) {
                x if x < 4.0 => [a, rng.range(0.0, 2.0), 0.0],
                x if x < 7.0 => [a, 0.0, rng.range(0.0, 1.5)],
                _ => [0.0, a, rng.range(0.0, 1.5)],
            }
        })
        .collect()
}

/// A uniformly random unit axis (seeded).
pub fn random_axis(rng: &mut Rng) -> [f64; 3] {
    loop {
        let v = [rng.normal(), rng.normal(), rng.normal()];
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        if n > 1e-3 {
            return v.map(|c| c / n);
        }
    }
}

/// `truth⁻¹(p + noise)` for each ground-truth point: a prediction that `truth` maps back onto
/// the ground truth up to isotropic Gaussian noise of `sigma` (ground-truth units).
pub fn predict(gt: &[[f64; 3]], truth: &Sim3, sigma: f64, rng: &mut Rng) -> Vec<[f64; 3]> {
    let inv = truth.inverse();
    gt.iter().map(|p| inv.apply(&p.map(|c| c + sigma * rng.normal()))).collect()
}
