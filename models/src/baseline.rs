//! mjrl's `MLPBaseline`: a ReLU MLP value function on clip(obs, +-10) / 10 and t / 1000 to the
//! powers 1..4, fitted to discounted returns by Adam (minibatches, a few epochs) after each
//! policy update.

use crate::adam::Adam;
use crate::mlp::{Activation, Mlp};
use crate::rng::Rng;

/// The value baseline.
#[derive(Clone, Debug)]
pub struct Baseline {
    mlp: Mlp,
    adam: Adam,
    batch: usize,
    epochs: usize,
}

impl Baseline {
    pub fn new(
        obs_dim: usize,
        hidden: &[usize],
        lr: f64,
        batch: usize,
        epochs: usize,
        rng: &mut Rng,
    ) -> Baseline {
        let mut sizes = vec![obs_dim + 4];
        sizes.extend_from_slice(hidden);
        sizes.push(1);
        let mlp = Mlp::new(&sizes, Activation::Relu, 1.0, rng);
        let adam = Adam::new(mlp.param_count(), lr);
        Baseline {
            mlp,
            adam,
            batch: batch.max(1),
            epochs,
        }
    }

    /// Features of n rows: obs (n x d) and their time steps.
    pub fn features(obs: &[f64], t: &[usize], d: usize) -> Vec<f64> {
        let mut f = Vec::with_capacity(t.len() * (d + 4));
        for (r, &ti) in t.iter().enumerate() {
            f.extend(
                obs[r * d..(r + 1) * d]
                    .iter()
                    .map(|o| o.clamp(-10.0, 10.0) / 10.0),
            );
            let a = ti as f64 / 1000.0;
            f.extend_from_slice(&[a, a * a, a * a * a, a * a * a * a]);
        }
        f
    }

    pub fn predict(&self, feats: &[f64]) -> Vec<f64> {
        let n = feats.len() / self.mlp.input_dim();
        self.mlp.predict(feats, n)
    }

    /// Fit to targets; returns the mean squared error before fitting.
    pub fn fit(&mut self, feats: &[f64], targets: &[f64], rng: &mut Rng) -> f64 {
        let d = self.mlp.input_dim();
        let n = targets.len();
        let pred = self.predict(feats);
        let before = pred
            .iter()
            .zip(targets)
            .map(|(p, y)| (p - y).powi(2))
            .sum::<f64>()
            / n.max(1) as f64;
        let mut order: Vec<usize> = (0..n).collect();
        let mut xb = Vec::with_capacity(self.batch * d);
        let mut grad = vec![0.0; self.mlp.param_count()];
        for _ in 0..self.epochs {
            rng.shuffle(&mut order);
            for idx in order.chunks(self.batch) {
                xb.clear();
                for &i in idx {
                    xb.extend_from_slice(&feats[i * d..(i + 1) * d]);
                }
                let cache = self.mlp.forward(&xb, idx.len());
                let out = cache.output();
                let scale = 2.0 / idx.len() as f64;
                let gout: Vec<f64> = idx
                    .iter()
                    .enumerate()
                    .map(|(r, &i)| scale * (out[r] - targets[i]))
                    .collect();
                grad.iter_mut().for_each(|g| *g = 0.0);
                self.mlp.backward(&xb, &cache, &gout, &mut grad);
                self.adam.step(&mut self.mlp.params, &grad);
            }
        }
        before
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learns_a_time_dependent_return() {
        let mut rng = Rng::new(4);
        let mut b = Baseline::new(2, &[32, 32], 1e-3, 64, 1, &mut rng);
        let n = 512;
        let obs: Vec<f64> = (0..n * 2).map(|_| rng.range(-5.0, 5.0)).collect();
        let t: Vec<usize> = (0..n).map(|i| i % 50).collect();
        let y: Vec<f64> = (0..n)
            .map(|i| obs[2 * i] * 0.3 - (t[i] as f64) * 0.02)
            .collect();
        let f = Baseline::features(&obs, &t, 2);
        let first = b.fit(&f, &y, &mut rng);
        for _ in 0..200 {
            b.fit(&f, &y, &mut rng);
        }
        let last = b.fit(&f, &y, &mut rng);
        assert!(last < 0.1 * first, "{first} -> {last}");
    }
}
