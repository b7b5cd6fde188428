//! What the encoder tests share: a seeded generator and frames of noise.

/// A 64-bit LCG: deterministic test values, no dependency.
pub struct Rng(pub u64);

impl Rng {
    /// Uniform in [0, 1).
    pub fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64) / ((1u64 << 53) as f64)
    }

    /// Uniform in [-1, 1).
    pub fn sym(&mut self) -> f64 {
        2.0 * self.next() - 1.0
    }
}

/// `n` RGB frames `h x w` of uniform noise.
pub fn frames(n: usize, h: usize, w: usize, seed: u64) -> Vec<u8> {
    let mut r = Rng(seed);
    (0..n * h * w * 3)
        .map(|_| (r.next() * 256.0) as u8)
        .collect()
}

/// A state dict: (name, shape, values).
pub type Tensors = Vec<(String, Vec<usize>, Vec<f32>)>;
