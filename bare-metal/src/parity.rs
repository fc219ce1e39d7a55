//! The parity check against upstream's outputs: the relative error `|a − r| / (1 + |r|)` of
//! the golden suites, and the bounds the f16 and int8 model files are held to.

/// `|a − r| / (1 + |r|)` over one output, or accumulated over frames (NaN counts as infinite).
#[derive(Clone, Copy, Default)]
pub struct Rel {
    pub max: f64,
    sum: f64,
    count: usize,
}

pub fn rel(ours: &[f32], reference: &[f32]) -> Rel {
    if ours.len() != reference.len() || ours.is_empty() {
        return Rel { max: f64::INFINITY, sum: f64::INFINITY, count: 1 };
    }
    let mut r = Rel { count: ours.len(), ..Rel::default() };
    for (a, b) in ours.iter().zip(reference) {
        let d = (*a as f64 - *b as f64).abs();
        let e = if d.is_nan() { f64::INFINITY } else { d / (1.0 + (*b as f64).abs()) };
        r.max = r.max.max(e);
        r.sum += e;
    }
    r
}

impl Rel {
    pub fn mean(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            self.sum / self.count as f64
        }
    }
    /// Both outputs' elements together (the stream so far).
    pub fn merge(&mut self, other: &Rel) {
        self.max = self.max.max(other.max);
        self.sum += other.sum;
        self.count += other.count;
    }
}

/// (max, mean) bounds: those `tests/quantized_accuracy.rs` holds the converted files to on the
/// same eviction stream (there against the f32 run, which matches upstream to 4e-6), the max
/// over every element of every frame, the mean over the whole stream.
pub const fn bounds(weights: &str) -> (f64, f64) {
    match weights.as_bytes() {
        b"int8" => (2.5e-1, 2e-2),
        _ => (1e-1, 8e-3),
    }
}
