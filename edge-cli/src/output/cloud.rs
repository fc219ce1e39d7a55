//! The running point cloud of `cloud.ply`, bounded however long the stream: points are merged
//! into voxels (mean position, mean colour), held in a fixed-capacity hash grid allocated once.
//! When the grid is full the voxel size doubles and the voxels are merged in place, so memory
//! stays at `capacity` voxels and the cloud gets coarser instead of bigger.

/// One voxel: its integer coordinates, the running mean of its points, and its colour sums.
#[derive(Debug, Clone, Copy, Default)]
struct Voxel {
    key: [i32; 3],
    mean: [f32; 3],
    rgb: [u32; 3],
    count: u32,
}

const EMPTY: u32 = u32::MAX;

pub struct VoxelCloud {
    /// Dense voxels, `voxels[..len]`.
    voxels: Vec<Voxel>,
    /// Open-addressing index into `voxels` (power of two, at least twice the capacity).
    index: Vec<u32>,
    len: usize,
    voxel: f32,
    coarsenings: u32,
}

fn hash(k: [i32; 3]) -> u64 {
    let mut h = (k[0] as u32 as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    h ^= (k[1] as u32 as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    h ^= (k[2] as u32 as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^ (h >> 29)
}

impl VoxelCloud {
    /// A cloud of at most `capacity` voxels (>= 16), starting at voxel size `voxel` (0 = chosen
    /// from the first points added).
    pub fn new(capacity: usize, voxel: f32) -> Self {
        let capacity = capacity.max(16);
        VoxelCloud {
            voxels: vec![Voxel::default(); capacity],
            index: vec![EMPTY; (2 * capacity).next_power_of_two()],
            len: 0,
            voxel,
            coarsenings: 0,
        }
    }

    /// Bytes this cloud holds (fixed at creation).
    pub fn bytes(&self) -> usize {
        self.voxels.len() * std::mem::size_of::<Voxel>() + self.index.len() * 4
    }
    /// Bytes a cloud of `capacity` voxels holds (as [`Self::bytes`], without making one).
    pub fn bytes_for(capacity: usize) -> usize {
        let capacity = capacity.max(16);
        capacity * std::mem::size_of::<Voxel>() + (2 * capacity).next_power_of_two() * 4
    }
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    pub fn capacity(&self) -> usize {
        self.voxels.len()
    }
    pub fn voxel_size(&self) -> f32 {
        self.voxel
    }
    pub fn coarsenings(&self) -> u32 {
        self.coarsenings
    }

    /// Sets the voxel size from the extent of a first batch of points if none is set yet:
    /// a thousandth of its bounding-box diagonal.
    pub fn seed_voxel(&mut self, points: impl Iterator<Item = [f32; 3]>) {
        if self.voxel > 0.0 {
            return;
        }
        let (mut lo, mut hi) = ([f32::MAX; 3], [f32::MIN; 3]);
        let mut any = false;
        for p in points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
            any = true;
        }
        if any {
            let d = ((hi[0] - lo[0]).powi(2) + (hi[1] - lo[1]).powi(2) + (hi[2] - lo[2]).powi(2))
                .sqrt();
            if d.is_finite() && d > 0.0 {
                self.voxel = (d / 1000.0).max(1e-6);
            }
        }
    }

    fn key_of(&self, p: [f32; 3]) -> Option<[i32; 3]> {
        let mut k = [0i32; 3];
        for a in 0..3 {
            let v = (p[a] / self.voxel).floor();
            if !(v > i32::MIN as f32 && v < i32::MAX as f32) {
                return None;
            }
            k[a] = v as i32;
        }
        Some(k)
    }

    /// The index slot of `key`: either the one holding it or the empty one where it goes.
    fn slot(&self, key: [i32; 3]) -> usize {
        let mask = self.index.len() - 1;
        let mut s = hash(key) as usize & mask;
        loop {
            let i = self.index[s];
            if i == EMPTY || self.voxels[i as usize].key == key {
                return s;
            }
            s = (s + 1) & mask;
        }
    }

    /// Adds one point with its colour (non-finite points are ignored).
    pub fn add(&mut self, p: [f32; 3], rgb: [u8; 3]) {
        if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
            return;
        }
        if self.voxel <= 0.0 {
            self.voxel = 1e-3;
        }
        let Some(mut key) = self.key_of(p) else {
            return;
        };
        let mut s = self.slot(key);
        if self.index[s] == EMPTY && self.len == self.voxels.len() {
            // Full: coarsen until a quarter of the capacity is free again.
            while self.len > self.voxels.len() * 3 / 4 {
                self.coarsen();
            }
            let Some(k) = self.key_of(p) else { return };
            key = k;
            s = self.slot(key);
        }
        let i = if self.index[s] == EMPTY {
            let i = self.len;
            self.voxels[i] = Voxel {
                key,
                ..Voxel::default()
            };
            self.index[s] = i as u32;
            self.len += 1;
            i
        } else {
            self.index[s] as usize
        };
        let v = &mut self.voxels[i];
        v.count = v.count.saturating_add(1);
        let inv = 1.0 / v.count as f32;
        for a in 0..3 {
            v.mean[a] += (p[a] - v.mean[a]) * inv;
            v.rgb[a] = v.rgb[a].saturating_add(rgb[a] as u32);
        }
    }

    /// Doubles the voxel size and merges voxels that now share coordinates, in place.
    pub fn coarsen(&mut self) {
        self.voxel *= 2.0;
        self.coarsenings += 1;
        self.index.fill(EMPTY);
        let n = self.len;
        self.len = 0;
        for j in 0..n {
            let mut v = self.voxels[j];
            // The coarse voxel of a fine one is its key halved (floor division).
            v.key = [
                v.key[0].div_euclid(2),
                v.key[1].div_euclid(2),
                v.key[2].div_euclid(2),
            ];
            let s = self.slot(v.key);
            if self.index[s] == EMPTY {
                // j >= len: moving down never overwrites an unread voxel.
                let i = self.len;
                self.voxels[i] = v;
                self.index[s] = i as u32;
                self.len += 1;
            } else {
                let t = &mut self.voxels[self.index[s] as usize];
                let total = t.count as f64 + v.count as f64;
                for a in 0..3 {
                    t.mean[a] = ((t.mean[a] as f64 * t.count as f64
                        + v.mean[a] as f64 * v.count as f64)
                        / total) as f32;
                    t.rgb[a] = t.rgb[a].saturating_add(v.rgb[a]);
                }
                t.count = t.count.saturating_add(v.count);
            }
        }
    }

    /// Every voxel as (mean position, mean colour).
    pub fn points(&self) -> impl Iterator<Item = ([f32; 3], [u8; 3])> + '_ {
        self.voxels[..self.len].iter().map(|v| {
            let c = v.count.max(1);
            let rgb = [
                (v.rgb[0] / c).min(255) as u8,
                (v.rgb[1] / c).min(255) as u8,
                (v.rgb[2] / c).min(255) as u8,
            ];
            (v.mean, rgb)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merges_and_stays_bounded() {
        let mut c = VoxelCloud::new(1000, 0.01);
        let cap_bytes = c.bytes();
        // The same point twice is one voxel.
        c.add([0.005, 0.005, 0.005], [10, 20, 30]);
        c.add([0.005, 0.005, 0.005], [30, 40, 50]);
        assert_eq!(c.len(), 1);
        let (p, rgb) = c.points().next().unwrap();
        assert_eq!(rgb, [20, 30, 40]);
        assert!((p[0] - 0.005).abs() < 1e-7);
        // An endless stream of distinct points never exceeds the capacity.
        let mut s = 1u64;
        for _ in 0..200_000 {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let f = |x: u64| (x >> 40) as f32 / (1u64 << 24) as f32;
            c.add(
                [f(s), f(s.rotate_left(21)), f(s.rotate_left(42))],
                [1, 2, 3],
            );
            assert!(c.len() <= c.capacity());
        }
        assert!(c.coarsenings() > 0);
        assert_eq!(c.bytes(), cap_bytes);
        // Counts are conserved by coarsening.
        let total: u64 = c.voxels[..c.len].iter().map(|v| v.count as u64).sum();
        assert_eq!(total, 200_002);
        assert!(c
            .points()
            .all(|(p, _)| p.iter().all(|v| (-0.01..=1.01).contains(v))));
        c.add([f32::NAN, 0.0, 0.0], [0; 3]);
        c.add([1e30, 0.0, 0.0], [0; 3]);
        assert_eq!(
            c.voxels[..c.len]
                .iter()
                .map(|v| v.count as u64)
                .sum::<u64>(),
            200_002
        );
    }
}
