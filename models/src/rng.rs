//! A small seeded generator with uniform and normal draws, and seed mixing, so that every random number in training
//! is a pure function of (seed, purpose, index). The generator and the mix are `cacti_sim::rng`'s (one SplitMix64 in
//! the workspace); this adds the cached second Box-Muller value, float-based indices and shuffles.

use cacti_sim::rng::SplitMix64;
pub use cacti_sim::rng::mix;

/// SplitMix64 (`cacti_sim::rng`): tiny, fast, good enough for initialisation, shuffles and exploration noise.
#[derive(Clone, Debug)]
pub struct Rng {
    inner: SplitMix64,
    spare: Option<f64>,
}

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng {
            inner: SplitMix64::new(seed),
            spare: None,
        }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.inner.next_u64()
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        self.inner.next_f64()
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        self.inner.uniform(lo, hi)
    }

    /// Standard normal (Box-Muller, both values used).
    pub fn normal(&mut self) -> f64 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        let (a, b) = self.inner.normal_pair();
        self.spare = Some(b);
        a
    }

    /// Uniform index below `n` (n > 0).
    pub fn below(&mut self, n: usize) -> usize {
        (self.uniform() * n as f64) as usize % n.max(1)
    }

    /// Fisher-Yates shuffle.
    pub fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            let j = self.below(i + 1);
            v.swap(i, j);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normals_have_unit_moments_and_repeat() {
        let mut r = Rng::new(3);
        let xs: Vec<f64> = (0..20000).map(|_| r.normal()).collect();
        let m = xs.iter().sum::<f64>() / xs.len() as f64;
        let v = xs.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / xs.len() as f64;
        assert!(m.abs() < 0.03 && (v - 1.0).abs() < 0.05, "{m} {v}");
        let mut r2 = Rng::new(3);
        assert_eq!(r2.normal(), xs[0]);
        assert_ne!(mix(&[1, 2]), mix(&[2, 1]));
    }
}
