//! The suites' deterministic test data: one xorshift64 generator, so every kernel test draws its
//! inputs the same way (a seed reproduces a failure).

/// xorshift64 from a nonzero seed.
pub struct Rng(pub u64);

impl Rng {
    /// Uniform in [-1, 1), 24 bits of it.
    #[allow(clippy::should_implement_trait)] // not an iterator: an endless f32 stream
    pub fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    /// `n` values in [-amp, amp).
    pub fn vec(&mut self, n: usize, amp: f32) -> Vec<f32> {
        (0..n).map(|_| self.next() * amp).collect()
    }

    /// `n` integers in [-max, max], as f32.
    pub fn ints(&mut self, n: usize, max: i32) -> Vec<f32> {
        (0..n).map(|_| (self.next() * (max as f32 + 0.5)).round()).collect()
    }
}
