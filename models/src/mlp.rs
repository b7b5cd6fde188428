//! Hand-written dense MLP kernels in f64 for the tiny networks of stage 1: batched forward with
//! a cache, reverse-mode gradients (VJP) and forward-mode directional derivatives (JVP) with
//! respect to the flat parameter vector. Layer l stores W_l (out x in, row-major), then b_l.

use crate::rng::Rng;
use serde::{Deserialize, Serialize};

/// Hidden-layer nonlinearity (the output layer is linear).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    Tanh,
    Relu,
}

impl Activation {
    /// The activation over a layer's outputs in place (one pass, so the tanh loop vectorizes).
    #[inline(always)]
    fn apply_all(self, z: &mut [f64]) {
        match self {
            Activation::Tanh => z.iter_mut().for_each(|v| *v = tanh(*v)),
            Activation::Relu => z.iter_mut().for_each(|v| *v = v.max(0.0)),
        }
    }
    /// Derivative expressed through the activation's output h.
    fn deriv_from_output(self, h: f64) -> f64 {
        match self {
            Activation::Tanh => 1.0 - h * h,
            Activation::Relu => (h > 0.0) as u8 as f64,
        }
    }
}

/// tanh, branch-free so that a layer's loop vectorizes (libm's `tanh`, one call per unit, was a fifth of a cheap
/// expert's time): tanh|x| = (1 - e) / (1 + e) with e = exp(-2|x|), |x| capped at 20 (tanh 20 rounds to 1).
/// Absolute error below 1e-15 against libm (relative near 0, where 1 - e cancels: the network only ever adds
/// these values to others); NaN stays NaN.
#[inline(always)]
fn tanh(x: f64) -> f64 {
    let a = x.abs();
    let a = if a > 20.0 { 20.0 } else { a };
    let e = exp_nonpositive(-2.0 * a);
    ((1.0 - e) / (1.0 + e)).copysign(x)
}

/// e^y for y in [-40, 0] (and NaN): Cody-Waite reduction y = k ln2 + r, |r| <= ln2 / 2, a degree-13 Taylor
/// polynomial for e^r (remainder below 5e-18), and 2^k put in the exponent bits; integer-free rounding (the
/// 1.5 * 2^52 trick), so it vectorizes with AVX2.
#[inline(always)]
fn exp_nonpositive(y: f64) -> f64 {
    const LN2_HI: f64 = 6.931_471_803_691_238_164_9e-1;
    const LN2_LO: f64 = 1.908_214_929_270_587_700_02e-10;
    const INV_LN2: f64 = std::f64::consts::LOG2_E;
    const ROUND: f64 = 6_755_399_441_055_744.0; // 1.5 * 2^52
    let m = y * INV_LN2 + ROUND;
    let kf = m - ROUND;
    let k = (m.to_bits() as i64).wrapping_sub(ROUND.to_bits() as i64);
    let r = (y - kf * LN2_HI) - kf * LN2_LO;
    // 1/13!, ..., 1/2!, 1, 1
    const C: [f64; 14] = [
        1.0 / 6_227_020_800.0,
        1.0 / 479_001_600.0,
        1.0 / 39_916_800.0,
        1.0 / 3_628_800.0,
        1.0 / 362_880.0,
        1.0 / 40_320.0,
        1.0 / 5_040.0,
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ];
    let mut p = C[0];
    for c in &C[1..] {
        p = p * r + c;
    }
    let scale = f64::from_bits((k.wrapping_add(1023) as u64) << 52);
    p * scale
}

/// A fully connected network with a flat parameter vector.
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    sizes: Vec<usize>,
    act: Activation,
    /// All weights and biases, layer by layer (W then b).
    pub params: Vec<f64>,
}

/// Activations of one forward pass: one buffer per layer (post-nonlinearity for hidden layers,
/// the linear output for the last).
#[derive(Clone, Debug)]
pub struct Cache {
    pub n: usize,
    pub layers: Vec<Vec<f64>>,
}

impl Cache {
    /// The network output (n x out).
    pub fn output(&self) -> &[f64] {
        self.layers.last().map_or(&[], |v| v.as_slice())
    }
}

#[inline(always)]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    let (ca, ra) = a.as_chunks::<8>();
    let (cb, rb) = b.as_chunks::<8>();
    for (x, y) in ca.iter().zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

/// Whether the AVX2 copies of the kernels can run here (checked once, cached by std).
#[inline]
fn avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[inline(always)]
fn axpy(alpha: f64, x: &[f64], y: &mut [f64]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += alpha * xi;
    }
}

impl Mlp {
    /// PyTorch-default initialisation (U(+-1/sqrt(fan_in)) for weights and biases), then the
    /// last layer's weights and biases multiplied by `last_scale` (mjrl uses 0.01).
    pub fn new(sizes: &[usize], act: Activation, last_scale: f64, rng: &mut Rng) -> Mlp {
        assert!(sizes.len() >= 2, "an MLP needs input and output sizes");
        let mut params = Vec::new();
        let layers = sizes.len() - 1;
        for l in 0..layers {
            let (i, o) = (sizes[l], sizes[l + 1]);
            let bound = 1.0 / (i as f64).sqrt();
            let scale = if l + 1 == layers { last_scale } else { 1.0 };
            for _ in 0..(o * i + o) {
                params.push(rng.range(-bound, bound) * scale);
            }
        }
        Mlp {
            sizes: sizes.to_vec(),
            act,
            params,
        }
    }

    /// Build from sizes and an existing parameter vector.
    pub fn from_params(sizes: &[usize], act: Activation, params: Vec<f64>) -> Option<Mlp> {
        let m = Mlp {
            sizes: sizes.to_vec(),
            act,
            params: Vec::new(),
        };
        (sizes.len() >= 2 && m.param_count() == params.len()).then_some(Mlp { params, ..m })
    }

    pub fn sizes(&self) -> &[usize] {
        &self.sizes
    }
    pub fn activation(&self) -> Activation {
        self.act
    }
    pub fn input_dim(&self) -> usize {
        self.sizes[0]
    }
    pub fn output_dim(&self) -> usize {
        *self.sizes.last().expect("sizes")
    }
    pub fn layer_count(&self) -> usize {
        self.sizes.len() - 1
    }

    pub fn param_count(&self) -> usize {
        self.sizes.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
    }

    /// Offset of layer l's weights; its biases follow at offset + out * in.
    pub fn layer_offset(&self, l: usize) -> usize {
        self.sizes[..l + 1]
            .windows(2)
            .map(|w| w[0] * w[1] + w[1])
            .sum()
    }

    fn wb<'a>(&self, p: &'a [f64], l: usize) -> (&'a [f64], &'a [f64]) {
        let (i, o) = (self.sizes[l], self.sizes[l + 1]);
        let off = self.layer_offset(l);
        (&p[off..off + o * i], &p[off + o * i..off + o * i + o])
    }

    /// Forward pass over `n` rows of `x` (n x input_dim).
    pub fn forward(&self, x: &[f64], n: usize) -> Cache {
        #[cfg(target_arch = "x86_64")]
        if avx2() {
            // SAFETY: the CPU supports AVX2 (checked above).
            return unsafe { self.forward_avx2(x, n) };
        }
        self.forward_impl(x, n)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn forward_avx2(&self, x: &[f64], n: usize) -> Cache {
        self.forward_impl(x, n)
    }

    #[inline(always)]
    fn forward_impl(&self, x: &[f64], n: usize) -> Cache {
        debug_assert_eq!(x.len(), n * self.input_dim());
        let mut layers: Vec<Vec<f64>> = Vec::with_capacity(self.layer_count());
        for l in 0..self.layer_count() {
            let (i, o) = (self.sizes[l], self.sizes[l + 1]);
            let (w, b) = self.wb(&self.params, l);
            let input: &[f64] = if l == 0 { x } else { &layers[l - 1] };
            let mut y = vec![0.0; n * o];
            let hidden = l + 1 < self.layer_count();
            for r in 0..n {
                let xr = &input[r * i..(r + 1) * i];
                let yr = &mut y[r * o..(r + 1) * o];
                for k in 0..o {
                    yr[k] = b[k] + dot(&w[k * i..(k + 1) * i], xr);
                }
                if hidden {
                    self.act.apply_all(yr);
                }
            }
            layers.push(y);
        }
        Cache { n, layers }
    }

    /// Outputs only.
    pub fn predict(&self, x: &[f64], n: usize) -> Vec<f64> {
        self.forward(x, n).layers.pop().unwrap_or_default()
    }

    /// Reverse mode: accumulate d(sum_r grad_out[r] . out[r]) / d params into `grad`.
    pub fn backward(&self, x: &[f64], cache: &Cache, grad_out: &[f64], grad: &mut [f64]) {
        #[cfg(target_arch = "x86_64")]
        if avx2() {
            // SAFETY: the CPU supports AVX2 (checked above).
            return unsafe { self.backward_avx2(x, cache, grad_out, grad) };
        }
        self.backward_impl(x, cache, grad_out, grad)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn backward_avx2(&self, x: &[f64], cache: &Cache, grad_out: &[f64], grad: &mut [f64]) {
        self.backward_impl(x, cache, grad_out, grad)
    }

    #[inline(always)]
    fn backward_impl(&self, x: &[f64], cache: &Cache, grad_out: &[f64], grad: &mut [f64]) {
        let n = cache.n;
        let layers = self.layer_count();
        let mut delta = grad_out.to_vec();
        for l in (0..layers).rev() {
            let (i, o) = (self.sizes[l], self.sizes[l + 1]);
            let off = self.layer_offset(l);
            let input: &[f64] = if l == 0 { x } else { &cache.layers[l - 1] };
            {
                let (gw, gb) = grad[off..off + o * i + o].split_at_mut(o * i);
                for r in 0..n {
                    let dr = &delta[r * o..(r + 1) * o];
                    let xr = &input[r * i..(r + 1) * i];
                    for k in 0..o {
                        let d = dr[k];
                        if d != 0.0 {
                            axpy(d, xr, &mut gw[k * i..(k + 1) * i]);
                            gb[k] += d;
                        }
                    }
                }
            }
            if l > 0 {
                let (w, _) = self.wb(&self.params, l);
                let h = &cache.layers[l - 1];
                let mut prev = vec![0.0; n * i];
                for r in 0..n {
                    let dr = &delta[r * o..(r + 1) * o];
                    let pr = &mut prev[r * i..(r + 1) * i];
                    for k in 0..o {
                        if dr[k] != 0.0 {
                            axpy(dr[k], &w[k * i..(k + 1) * i], pr);
                        }
                    }
                    let hr = &h[r * i..(r + 1) * i];
                    for j in 0..i {
                        pr[j] *= self.act.deriv_from_output(hr[j]);
                    }
                }
                delta = prev;
            }
        }
    }

    /// Forward mode: the output's directional derivative along parameter direction `v`
    /// (n x output_dim), at the point the cache was computed.
    pub fn jvp(&self, x: &[f64], cache: &Cache, v: &[f64]) -> Vec<f64> {
        #[cfg(target_arch = "x86_64")]
        if avx2() {
            // SAFETY: the CPU supports AVX2 (checked above).
            return unsafe { self.jvp_avx2(x, cache, v) };
        }
        self.jvp_impl(x, cache, v)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn jvp_avx2(&self, x: &[f64], cache: &Cache, v: &[f64]) -> Vec<f64> {
        self.jvp_impl(x, cache, v)
    }

    #[inline(always)]
    fn jvp_impl(&self, x: &[f64], cache: &Cache, v: &[f64]) -> Vec<f64> {
        let n = cache.n;
        let layers = self.layer_count();
        let mut tangent: Vec<f64> = Vec::new();
        for l in 0..layers {
            let (i, o) = (self.sizes[l], self.sizes[l + 1]);
            let (w, _) = self.wb(&self.params, l);
            let (dw, db) = self.wb(v, l);
            let input: &[f64] = if l == 0 { x } else { &cache.layers[l - 1] };
            let mut out = vec![0.0; n * o];
            let hidden = l + 1 < layers;
            for r in 0..n {
                let xr = &input[r * i..(r + 1) * i];
                let tr = if l == 0 {
                    None
                } else {
                    Some(&tangent[r * i..(r + 1) * i])
                };
                for k in 0..o {
                    let mut z = db[k] + dot(&dw[k * i..(k + 1) * i], xr);
                    if let Some(tr) = tr {
                        z += dot(&w[k * i..(k + 1) * i], tr);
                    }
                    out[r * o + k] = if hidden {
                        z * self.act.deriv_from_output(cache.layers[l][r * o + k])
                    } else {
                        z
                    };
                }
            }
            tangent = out;
        }
        tangent
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tanh_matches_libm_to_1e15_and_keeps_nan() {
        let mut worst = 0f64;
        for i in -400_000..=400_000 {
            let x = i as f64 * 1e-4; // [-40, 40] in steps of 1e-4
            worst = worst.max((tanh(x) - x.tanh()).abs());
        }
        for x in [
            1e-300, 1e-12, 1e-6, 0.1, 0.5, 0.9, 19.999, 20.0, 700.0, 1e300,
        ] {
            for x in [x, -x] {
                worst = worst.max((tanh(x) - x.tanh()).abs());
                assert!(tanh(x).abs() <= 1.0);
            }
        }
        assert!(worst < 1e-15, "max |error| {worst:e}");
        assert!(tanh(f64::NAN).is_nan());
        assert_eq!(tanh(f64::INFINITY), 1.0);
        assert_eq!(tanh(f64::NEG_INFINITY), -1.0);
        assert_eq!(tanh(0.0).to_bits(), 0f64.to_bits());
        assert_eq!(tanh(-0.0).to_bits(), (-0f64).to_bits());
    }

    fn finite_diff_check(act: Activation) {
        let mut rng = Rng::new(7);
        let mut m = Mlp::new(&[5, 7, 6, 3], act, 1.0, &mut rng);
        let n = 4;
        let x: Vec<f64> = (0..n * 5).map(|_| rng.range(-1.0, 1.0)).collect();
        let gout: Vec<f64> = (0..n * 3).map(|_| rng.range(-1.0, 1.0)).collect();
        let f = |m: &Mlp| -> f64 { m.predict(&x, n).iter().zip(&gout).map(|(a, b)| a * b).sum() };
        let cache = m.forward(&x, n);
        let mut g = vec![0.0; m.param_count()];
        m.backward(&x, &cache, &gout, &mut g);
        let v: Vec<f64> = (0..m.param_count()).map(|_| rng.range(-1.0, 1.0)).collect();
        let jv = m.jvp(&x, &cache, &v);
        let directional: f64 = jv.iter().zip(&gout).map(|(a, b)| a * b).sum();
        let gv: f64 = g.iter().zip(&v).map(|(a, b)| a * b).sum();
        let eps = 1e-6;
        let base = m.params.clone();
        m.params = base.iter().zip(&v).map(|(p, d)| p + eps * d).collect();
        let up = f(&m);
        m.params = base.iter().zip(&v).map(|(p, d)| p - eps * d).collect();
        let down = f(&m);
        let fd = (up - down) / (2.0 * eps);
        assert!(
            (fd - gv).abs() < 1e-6 * (1.0 + fd.abs()),
            "vjp {fd} vs {gv}"
        );
        assert!(
            (fd - directional).abs() < 1e-6 * (1.0 + fd.abs()),
            "jvp {fd} vs {directional}"
        );
    }

    #[test]
    fn gradients_match_finite_differences() {
        finite_diff_check(Activation::Tanh);
        finite_diff_check(Activation::Relu);
    }

    #[test]
    fn last_layer_is_scaled() {
        let mut rng = Rng::new(1);
        let m = Mlp::new(&[4, 8, 2], Activation::Tanh, 0.01, &mut rng);
        let off = m.layer_offset(1);
        assert!(
            m.params[off..]
                .iter()
                .all(|p| p.abs() <= 0.01 / 8f64.sqrt() + 1e-12)
        );
        assert_eq!(m.param_count(), 4 * 8 + 8 + 8 * 2 + 2);
    }
}
