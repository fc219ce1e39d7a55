//! Nearest-neighbour search over a 3-D point set: a thin wrapper around kiddo's
//! `ImmutableKdTree` (balanced, built once from a slice, tolerant of duplicate points, which
//! voxel grids and depth maps produce in bulk). Queries are O(log N) each; nothing here is O(N²).

use kiddo::immutable::float::kdtree::ImmutableKdTree;
use kiddo::SquaredEuclidean;
use std::num::NonZero;

/// A k-d tree over `points`; results refer to indices into that slice.
pub struct Knn {
    tree: ImmutableKdTree<f64, u64, 3, 32>,
    len: usize,
}

impl Knn {
    /// Builds the tree. `points` must be non-empty and finite (callers validate clouds first).
    pub fn new(points: &[[f64; 3]]) -> Self {
        Knn { tree: ImmutableKdTree::new_from_slice(points), len: points.len() }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Index of the nearest point and the Euclidean distance to it.
    pub fn nearest(&self, q: &[f64; 3]) -> (usize, f64) {
        let n = self.tree.nearest_one::<SquaredEuclidean>(q);
        (n.item as usize, n.distance.max(0.0).sqrt())
    }

    /// The nearest point within `max_dist` (inclusive) and the distance to it, if any. Much
    /// cheaper than [`Knn::nearest`] for queries far from the set (a k-d tree must then visit
    /// many leaves at similar distances), which misaligned ICP hypotheses produce in bulk.
    pub fn nearest_within(&self, q: &[f64; 3], max_dist: f64) -> Option<(usize, f64)> {
        self.tree
            .nearest_n_within::<SquaredEuclidean>(q, max_dist * max_dist, NonZero::<usize>::MIN, true)
            .first()
            .map(|n| (n.item as usize, n.distance.max(0.0).sqrt()))
    }

    /// The `k` nearest points (fewer if the set is smaller), nearest first, with distances.
    /// A query point that belongs to the set is its own first neighbour.
    pub fn k_nearest(&self, q: &[f64; 3], k: usize) -> Vec<(usize, f64)> {
        let k = k.min(self.len);
        let Some(k) = NonZero::new(k) else { return Vec::new() };
        self.tree
            .nearest_n::<SquaredEuclidean>(q, k)
            .into_iter()
            .map(|n| (n.item as usize, n.distance.max(0.0).sqrt()))
            .collect()
    }
}

/// For each query, the distance to and index of its nearest neighbour in `tree`.
pub fn nearest_all(tree: &Knn, queries: &[[f64; 3]]) -> (Vec<f64>, Vec<usize>) {
    let mut d = Vec::with_capacity(queries.len());
    let mut idx = Vec::with_capacity(queries.len());
    for q in queries {
        let (i, dist) = tree.nearest(q);
        d.push(dist);
        idx.push(i);
    }
    (d, idx)
}
