//! A synthetic textured room seen from a moving camera, rendered by CPU ray casting: six
//! textured walls, a table and a ball, Lambert shading from a ceiling light, 2x2 supersampling.
//! Deterministic (no randomness), so the demo's frames are the same on every machine.

type V3 = [f32; 3];

fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn mul(a: V3, s: f32) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn dot(a: V3, b: V3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn norm(a: V3) -> V3 {
    mul(a, 1.0 / dot(a, a).sqrt())
}

/// Room half-extents (x right, y down, z forward, metres).
const ROOM: V3 = [3.0, 1.5, 4.0];
const BALL_C: V3 = [0.9, 0.9, 1.6];
const BALL_R: f32 = 0.6;
const TABLE_LO: V3 = [-2.2, 0.6, 0.4];
const TABLE_HI: V3 = [-0.9, 1.5, 2.0];
const LIGHT: V3 = [0.0, -1.3, 0.5];

/// The camera of frame `i` of `n`: centre and rotation (rows: right, down, forward in world).
pub fn camera(i: u64, n: u64) -> (V3, [V3; 3]) {
    let t = if n > 1 {
        i as f32 / (n - 1) as f32
    } else {
        0.0
    };
    let c = [
        -0.8 + 1.6 * t,
        -0.1 + 0.15 * (t * 6.0).sin(),
        -2.6 + 0.8 * t,
    ];
    let yaw = -0.35 + 0.7 * t;
    let pitch = 0.12f32;
    let fwd = norm([
        yaw.sin() * pitch.cos(),
        pitch.sin(),
        yaw.cos() * pitch.cos(),
    ]);
    let right = norm([fwd[2], 0.0, -fwd[0]]);
    let down = [
        fwd[1] * right[2] - fwd[2] * right[1],
        fwd[2] * right[0] - fwd[0] * right[2],
        fwd[0] * right[1] - fwd[1] * right[0],
    ];
    (c, [right, down, fwd])
}

fn checker(u: f32, v: f32, s: f32) -> bool {
    ((u / s).floor() as i64 + (v / s).floor() as i64).rem_euclid(2) == 0
}

/// Albedo of a surface point: which surface, and its texture coordinates.
fn shade_wall(axis: usize, sign: f32, p: V3) -> V3 {
    let (u, v) = match axis {
        0 => (p[2], p[1]),
        1 => (p[0], p[2]),
        _ => (p[0], p[1]),
    };
    match (axis, sign > 0.0) {
        // Floor: wooden planks.
        (1, true) => {
            let plank = (u / 0.4).floor();
            let grain = 0.5 + 0.5 * (v * 9.0 + plank * 1.7 + (v * 1.3 + plank).sin() * 2.0).sin();
            let base = if plank as i64 % 2 == 0 {
                [0.55, 0.36, 0.2]
            } else {
                [0.47, 0.3, 0.16]
            };
            mul(base, 0.8 + 0.25 * grain)
        }
        // Ceiling: tiles with grout.
        (1, false) => {
            let gu = (u / 0.6).fract().abs();
            let gv = (v / 0.6).fract().abs();
            if gu < 0.05 || gv < 0.05 {
                [0.45, 0.45, 0.45]
            } else {
                [0.88, 0.88, 0.85]
            }
        }
        // Walls: hue per wall, stripes, checker posters.
        _ => {
            let base = match (axis, sign > 0.0) {
                (0, true) => [0.75, 0.35, 0.3],
                (0, false) => [0.3, 0.55, 0.75],
                (2, true) => [0.4, 0.7, 0.4],
                _ => [0.8, 0.75, 0.45],
            };
            let stripe = 0.85 + 0.15 * (u * 7.0).sin();
            let poster = (u - 0.7 * sign).abs() < 0.8 && (v + 0.2).abs() < 0.5;
            if poster {
                if checker(u, v, 0.16) {
                    [0.1, 0.1, 0.15]
                } else {
                    [0.95, 0.95, 0.9]
                }
            } else {
                mul(base, stripe)
            }
        }
    }
}

/// The colour seen along one ray.
fn trace(o: V3, d: V3) -> V3 {
    // Room: the exit face from inside.
    let mut best = f32::INFINITY;
    let mut n = [0.0; 3];
    let mut albedo = [0.0; 3];
    for a in 0..3 {
        if d[a].abs() > 1e-9 {
            let sign = d[a].signum();
            let t = (sign * ROOM[a] - o[a]) / d[a];
            if t > 0.0 && t < best {
                best = t;
                let p = add(o, mul(d, t));
                n = [0.0; 3];
                n[a] = -sign;
                albedo = shade_wall(a, sign, p);
            }
        }
    }
    // Ball.
    let oc = sub(o, BALL_C);
    let b = dot(oc, d);
    let disc = b * b - (dot(oc, oc) - BALL_R * BALL_R);
    if disc > 0.0 {
        let t = -b - disc.sqrt();
        if t > 0.0 && t < best {
            best = t;
            let p = add(o, mul(d, t));
            n = norm(sub(p, BALL_C));
            let lat = (n[1] * 6.0).floor() as i64;
            let lon = ((n[2].atan2(n[0]) + 3.2) * 3.0).floor() as i64;
            albedo = if (lat + lon).rem_euclid(2) == 0 {
                [0.9, 0.2, 0.15]
            } else {
                [0.95, 0.85, 0.2]
            };
        }
    }
    // Table (a box).
    let (mut t0, mut t1, mut ax) = (0.0f32, f32::INFINITY, 0usize);
    let mut hit = true;
    for a in 0..3 {
        if d[a].abs() < 1e-9 {
            if o[a] < TABLE_LO[a] || o[a] > TABLE_HI[a] {
                hit = false;
            }
            continue;
        }
        let (mut ta, mut tb) = ((TABLE_LO[a] - o[a]) / d[a], (TABLE_HI[a] - o[a]) / d[a]);
        if ta > tb {
            std::mem::swap(&mut ta, &mut tb);
        }
        if ta > t0 {
            t0 = ta;
            ax = a;
        }
        t1 = t1.min(tb);
    }
    if hit && t0 <= t1 && t0 > 0.0 && t0 < best {
        best = t0;
        let p = add(o, mul(d, t0));
        n = [0.0; 3];
        n[ax] = -d[ax].signum();
        let (u, v) = match ax {
            0 => (p[2], p[1]),
            1 => (p[0], p[2]),
            _ => (p[0], p[1]),
        };
        albedo = if checker(u, v, 0.12) {
            [0.25, 0.5, 0.55]
        } else {
            [0.15, 0.3, 0.35]
        };
    }
    let p = add(o, mul(d, best));
    let l = sub(LIGHT, p);
    let dist2 = dot(l, l);
    let lambert = dot(n, norm(l)).max(0.0);
    let light = 0.3 + 0.9 * lambert * (6.0 / (6.0 + dist2));
    mul(albedo, light)
}

/// Renders frame `i` of `n` at `w x h` into RGB8 (HWC), focal length 0.9 w.
pub fn render(i: u64, n: u64, w: usize, h: usize, rgb: &mut [u8]) {
    let (c, r) = camera(i, n);
    let f = 0.9 * w as f32;
    for y in 0..h {
        for x in 0..w {
            let mut acc = [0.0f32; 3];
            for (sx, sy) in [(0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)] {
                let u = (x as f32 + sx - w as f32 / 2.0) / f;
                let v = (y as f32 + sy - h as f32 / 2.0) / f;
                let d = norm(add(add(mul(r[0], u), mul(r[1], v)), r[2]));
                acc = add(acc, trace(c, d));
            }
            let o = (y * w + x) * 3;
            for ch in 0..3 {
                rgb[o + ch] = (acc[ch] * 0.25 * 255.0).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn renders_a_textured_moving_view() {
        let (w, h) = (84, 56);
        let mut a = vec![0u8; w * h * 3];
        let mut b = vec![0u8; w * h * 3];
        super::render(0, 8, w, h, &mut a);
        super::render(7, 8, w, h, &mut b);
        assert_ne!(a, b);
        // Textured: many distinct colours, not saturated to one value.
        let mut colours: Vec<[u8; 3]> = a.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
        colours.sort();
        colours.dedup();
        assert!(colours.len() > 200, "{}", colours.len());
        let mut again = vec![0u8; w * h * 3];
        super::render(0, 8, w, h, &mut again);
        assert_eq!(a, again);
    }
}
