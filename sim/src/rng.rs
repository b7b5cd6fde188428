//! The one deterministic random generator of the workspace (SplitMix64): seeds in, reproducible draws out, no global
//! state, identical on every platform. `cacti-models` (its `Rng`, seed `mix`) and the worker's render job draw from
//! here; experts and shards are reproducible by seed, so no stream below may change.

/// SplitMix64's increment (the golden ratio in 64 bits).
pub const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

/// SplitMix64's output function: a bijective 64-bit mix.
#[inline]
pub fn finalize(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Mixes several words into one seed (order-sensitive): how models derive a seed from (seed, purpose, index).
pub fn mix(words: &[u64]) -> u64 {
    let mut h = GOLDEN;
    for &w in words {
        h = finalize((h ^ w.wrapping_mul(0xBF58_476D_1CE4_E5B9)).wrapping_add(GOLDEN));
    }
    h
}

/// Mixes two words into one (order-sensitive): how the render job derives its episode, scene and noise seeds.
#[inline]
pub fn mix_pair(a: u64, b: u64) -> u64 {
    finalize(a ^ b.wrapping_mul(GOLDEN))
}

/// Box-Muller: two independent standard normals from two uniforms, `u1` in (0, 1].
#[inline]
pub fn box_muller(u1: f64, u2: f64) -> (f64, f64) {
    let r = (-2.0 * u1.ln()).sqrt();
    let th = std::f64::consts::TAU * u2;
    (r * th.cos(), r * th.sin())
}

/// SplitMix64 generator.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        SplitMix64 { state: seed }
    }

    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GOLDEN);
        finalize(self.state)
    }

    /// Uniform in [0, 1).
    #[inline]
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }

    /// Uniform integer in [0, n).
    pub fn below(&mut self, n: u64) -> u64 {
        self.next_u64() % n
    }

    /// Two standard normals from two draws (Box-Muller).
    #[inline]
    pub fn normal_pair(&mut self) -> (f64, f64) {
        let u1 = self.next_f64().max(1e-300);
        let u2 = self.next_f64();
        box_muller(u1, u2)
    }

    /// Standard normal (Box-Muller, the cosine half).
    pub fn normal(&mut self) -> f64 {
        self.normal_pair().0
    }
}

/// Standard normal draws from a seed by iterating [`mix_pair`] (not a SplitMix64 stream): the render job's action
/// noise, kept as it was so shards stay reproducible by seed.
#[derive(Clone, Copy, Debug)]
pub struct MixGauss(pub u64);

impl MixGauss {
    /// Uniform in (0, 1).
    #[inline]
    pub fn unit(&mut self) -> f64 {
        self.0 = mix_pair(self.0, 1);
        ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    /// Standard normal (Box-Muller, the cosine half).
    pub fn next(&mut self) -> f64 {
        let (u, v) = (self.unit(), self.unit());
        box_muller(u, v).0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uniform_stays_in_range_and_repeats() {
        let mut a = SplitMix64::new(7);
        let mut b = SplitMix64::new(7);
        for _ in 0..1000 {
            let x = a.next_f64();
            assert!((0.0..1.0).contains(&x));
            assert_eq!(x, b.next_f64());
        }
    }

    const PIN_U64: [u64; 3] = [
        13679457532755275413,
        2949826092126892291,
        5139283748462763858,
    ];
    const PIN_NORMAL: (u64, u64) = (0x3fda8ac4b546f509, 0x3fe4e2c3bafb6394);
    const PIN_MIX: u64 = 0x2a4b8c117d690de1;
    const PIN_MIX_PAIR: u64 = 0x82cfe8866fac366;
    const PIN_GAUSS: u64 = 0xbff37529064ef95d;

    /// The streams as they were before the copies in models and the render job were folded into this module.
    #[test]
    fn streams_are_pinned() {
        let mut r = SplitMix64::new(42);
        let u: Vec<u64> = (0..3).map(|_| r.next_u64()).collect();
        assert_eq!(u, PIN_U64);
        let n = SplitMix64::new(42).normal_pair();
        assert_eq!((n.0.to_bits(), n.1.to_bits()), PIN_NORMAL);
        assert_eq!(mix(&[1, 2, 3]), PIN_MIX);
        assert_eq!(mix_pair(5, 6), PIN_MIX_PAIR);
        let mut g = MixGauss(9);
        assert_eq!(g.next().to_bits(), PIN_GAUSS);
    }
}
