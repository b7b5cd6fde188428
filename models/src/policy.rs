//! The Gaussian MLP policy (mjrl's `MLP` policy): a tanh MLP mean on fixed-normalised
//! observations, a state-independent log std with a floor, deterministic and sampled actions,
//! and the pieces NPG needs on a batch: log-likelihood gradients, the Fisher-vector product
//! (exact Gauss-Newton form for a Gaussian) and the KL. Work on a batch is split into fixed
//! chunks run on rayon and reduced in order, so results do not depend on the thread count.

use crate::mlp::{Activation, Cache, Mlp};
use crate::rng::Rng;
use rayon::prelude::*;

/// Rows per parallel chunk (fixed, so reductions are deterministic).
pub const CHUNK: usize = 256;
/// Smallest observation scale used by the fixed normalisation (for near-constant inputs).
pub const MIN_OBS_SCALE: f64 = 0.05;

/// The stage-1 expert policy.
#[derive(Clone, Debug, PartialEq)]
pub struct Policy {
    pub mlp: Mlp,
    pub log_std: Vec<f64>,
    pub min_log_std: f64,
    /// Observation normalisation: x = (obs - in_shift) / in_scale (identity by default).
    pub in_shift: Vec<f64>,
    pub in_scale: Vec<f64>,
}

/// A batch with its forward pass cached, split into chunks.
pub struct Prepared {
    pub n: usize,
    chunks: Vec<PreparedChunk>,
}

struct PreparedChunk {
    start: usize,
    x: Vec<f64>,
    cache: Cache,
}

impl Prepared {
    /// Policy means, n x act_dim, in row order.
    pub fn means(&self) -> Vec<f64> {
        let mut out = Vec::new();
        for c in &self.chunks {
            out.extend_from_slice(c.cache.output());
        }
        out
    }
}

impl Policy {
    /// A fresh policy: `hidden` tanh layers, last layer x `last_scale`, log std `init_log_std`.
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        hidden: &[usize],
        init_log_std: f64,
        min_log_std: f64,
        last_scale: f64,
        rng: &mut Rng,
    ) -> Policy {
        let mut sizes = vec![obs_dim];
        sizes.extend_from_slice(hidden);
        sizes.push(act_dim);
        Policy {
            mlp: Mlp::new(&sizes, Activation::Tanh, last_scale, rng),
            log_std: vec![init_log_std.max(min_log_std); act_dim],
            min_log_std,
            in_shift: vec![0.0; obs_dim],
            in_scale: vec![1.0; obs_dim],
        }
    }

    pub fn obs_dim(&self) -> usize {
        self.mlp.input_dim()
    }
    pub fn act_dim(&self) -> usize {
        self.mlp.output_dim()
    }

    /// Parameters NPG moves: MLP weights then log std.
    pub fn param_count(&self) -> usize {
        self.mlp.param_count() + self.log_std.len()
    }

    pub fn params(&self) -> Vec<f64> {
        let mut p = self.mlp.params.clone();
        p.extend_from_slice(&self.log_std);
        p
    }

    /// Set the flat parameters; log std is clamped at its floor (as mjrl does).
    pub fn set_params(&mut self, p: &[f64]) {
        let m = self.mlp.param_count();
        self.mlp.params.copy_from_slice(&p[..m]);
        for (l, &v) in self.log_std.iter_mut().zip(&p[m..]) {
            *l = v.max(self.min_log_std);
        }
    }

    /// Fix the observation normalisation from data (n x obs_dim): mean and std, floored.
    pub fn fit_normalisation(&mut self, obs: &[f64], n: usize) {
        let d = self.obs_dim();
        if n == 0 {
            return;
        }
        for j in 0..d {
            let m = (0..n).map(|r| obs[r * d + j]).sum::<f64>() / n as f64;
            let v = (0..n).map(|r| (obs[r * d + j] - m).powi(2)).sum::<f64>() / n as f64;
            self.in_shift[j] = m;
            self.in_scale[j] = v.sqrt().max(MIN_OBS_SCALE);
        }
    }

    fn normalise_into(&self, obs: &[f64], out: &mut Vec<f64>) {
        let d = self.obs_dim();
        out.clear();
        out.extend(
            obs.iter()
                .enumerate()
                .map(|(k, &o)| (o - self.in_shift[k % d]) / self.in_scale[k % d]),
        );
    }

    /// Means for n observations (single-threaded; for small rollout batches).
    pub fn mean_batch(&self, obs: &[f64], n: usize) -> Vec<f64> {
        let mut x = Vec::new();
        self.normalise_into(obs, &mut x);
        self.mlp.predict(&x, n)
    }

    /// The deterministic action: the mean.
    pub fn act(&self, obs: &[f64]) -> Vec<f64> {
        self.mean_batch(obs, 1)
    }

    /// Means plus Gaussian noise (one generator per row, so rows are independent of batching).
    pub fn sample_batch(&self, obs: &[f64], n: usize, rngs: &mut [Rng]) -> Vec<f64> {
        let mut a = self.mean_batch(obs, n);
        let k = self.act_dim();
        for (r, rng) in rngs.iter_mut().enumerate().take(n) {
            for j in 0..k {
                a[r * k + j] += self.log_std[j].exp() * rng.normal();
            }
        }
        a
    }

    /// Normalise and run the forward pass over a batch, in parallel chunks.
    pub fn prepare(&self, obs: &[f64], n: usize) -> Prepared {
        let d = self.obs_dim();
        let chunks = (0..n.div_ceil(CHUNK))
            .into_par_iter()
            .map(|c| {
                let start = c * CHUNK;
                let m = CHUNK.min(n - start);
                let mut x = Vec::new();
                self.normalise_into(&obs[start * d..(start + m) * d], &mut x);
                let cache = self.mlp.forward(&x, m);
                PreparedChunk { start, x, cache }
            })
            .collect();
        Prepared { n, chunks }
    }

    /// Sum over chunks of a per-chunk gradient, in chunk order.
    fn reduce<F>(&self, prep: &Prepared, f: F) -> Vec<f64>
    where
        F: Fn(&PreparedChunk, &mut [f64]) + Sync,
    {
        let parts: Vec<Vec<f64>> = prep
            .chunks
            .par_iter()
            .map(|c| {
                let mut g = vec![0.0; self.param_count()];
                f(c, &mut g);
                g
            })
            .collect();
        let mut total = vec![0.0; self.param_count()];
        for p in parts {
            for (t, v) in total.iter_mut().zip(p) {
                *t += v;
            }
        }
        total
    }

    /// (1/n) sum_i w_i grad log pi(a_i | s_i): the vanilla policy gradient when w = advantages.
    pub fn loglik_grad(&self, prep: &Prepared, actions: &[f64], weights: &[f64]) -> Vec<f64> {
        let k = self.act_dim();
        let m = self.mlp.param_count();
        let inv_var: Vec<f64> = self.log_std.iter().map(|l| (-2.0 * l).exp()).collect();
        let mut g = self.reduce(prep, |c, g| {
            let rows = c.cache.n;
            let mu = c.cache.output();
            let mut gout = vec![0.0; rows * k];
            for r in 0..rows {
                let i = c.start + r;
                for j in 0..k {
                    let z = actions[i * k + j] - mu[r * k + j];
                    gout[r * k + j] = weights[i] * z * inv_var[j];
                    g[m + j] += weights[i] * (z * z * inv_var[j] - 1.0);
                }
            }
            self.mlp.backward(&c.x, &c.cache, &gout, &mut g[..m]);
        });
        let inv_n = 1.0 / prep.n.max(1) as f64;
        g.iter_mut().for_each(|v| *v *= inv_n);
        g
    }

    /// Fisher-vector product of the average per-state Fisher (KL Hessian) at this policy:
    /// mean part (1/n) sum J^T diag(1/sigma^2) J v, log-std part 2 v, plus `damping` v.
    pub fn fvp(&self, prep: &Prepared, v: &[f64], damping: f64) -> Vec<f64> {
        let k = self.act_dim();
        let m = self.mlp.param_count();
        let inv_var: Vec<f64> = self.log_std.iter().map(|l| (-2.0 * l).exp()).collect();
        let mut out = self.reduce(prep, |c, g| {
            let mut jv = self.mlp.jvp(&c.x, &c.cache, &v[..m]);
            for (idx, t) in jv.iter_mut().enumerate() {
                *t *= inv_var[idx % k];
            }
            self.mlp.backward(&c.x, &c.cache, &jv, &mut g[..m]);
        });
        let inv_n = 1.0 / prep.n.max(1) as f64;
        for (o, vi) in out[..m].iter_mut().zip(&v[..m]) {
            *o = *o * inv_n + damping * vi;
        }
        for j in 0..k {
            out[m + j] = 2.0 * v[m + j] + damping * v[m + j];
        }
        out
    }

    /// Mean KL(old || self) over the batch; `old_means` from the old policy's `prepare`.
    pub fn kl_from(&self, old_means: &[f64], old_log_std: &[f64], obs: &[f64], n: usize) -> f64 {
        let k = self.act_dim();
        let mu = self.prepare(obs, n).means();
        let mut total = 0.0;
        for r in 0..n {
            for j in 0..k {
                let (lo, ln) = (old_log_std[j], self.log_std[j]);
                let d = old_means[r * k + j] - mu[r * k + j];
                total += ln - lo + ((2.0 * lo).exp() + d * d) / (2.0 * (2.0 * ln).exp()) - 0.5;
            }
        }
        total / n.max(1) as f64
    }

    /// Gradient of the mean KL(old || self) with respect to this policy's parameters.
    pub fn kl_grad(
        &self,
        old_means: &[f64],
        old_log_std: &[f64],
        obs: &[f64],
        n: usize,
    ) -> Vec<f64> {
        let k = self.act_dim();
        let m = self.mlp.param_count();
        let prep = self.prepare(obs, n);
        let inv_var: Vec<f64> = self.log_std.iter().map(|l| (-2.0 * l).exp()).collect();
        let mut g = self.reduce(&prep, |c, g| {
            let rows = c.cache.n;
            let mu = c.cache.output();
            let mut gout = vec![0.0; rows * k];
            for r in 0..rows {
                let i = c.start + r;
                for j in 0..k {
                    let d = mu[r * k + j] - old_means[i * k + j];
                    gout[r * k + j] = d * inv_var[j];
                    g[m + j] += 1.0 - ((2.0 * old_log_std[j]).exp() + d * d) * inv_var[j];
                }
            }
            self.mlp.backward(&c.x, &c.cache, &gout, &mut g[..m]);
        });
        let inv_n = 1.0 / n.max(1) as f64;
        g.iter_mut().for_each(|v| *v *= inv_n);
        g
    }

    /// Mean log-likelihood of actions under this policy.
    pub fn mean_loglik(&self, prep: &Prepared, actions: &[f64]) -> f64 {
        let k = self.act_dim();
        let mu = prep.means();
        let c = 0.5 * (std::f64::consts::TAU).ln();
        let mut s = 0.0;
        for r in 0..prep.n {
            for j in 0..k {
                let z = (actions[r * k + j] - mu[r * k + j]) * (-self.log_std[j]).exp();
                s += -0.5 * z * z - self.log_std[j] - c;
            }
        }
        s / prep.n.max(1) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setup() -> (Policy, Vec<f64>, usize) {
        let mut rng = Rng::new(11);
        let mut p = Policy::new(6, 3, &[16, 16], -0.3, -1.0, 1.0, &mut rng);
        p.log_std = vec![-0.3, 0.1, -0.6];
        let n = 300; // more than one chunk
        let obs: Vec<f64> = (0..n * 6).map(|_| rng.range(-2.0, 2.0)).collect();
        p.fit_normalisation(&obs, n);
        (p, obs, n)
    }

    /// The FVP equals the derivative of the KL gradient along v (finite differences of the KL).
    #[test]
    fn fisher_vector_product_matches_finite_differences_of_kl() {
        let (p, obs, n) = setup();
        let old = p.prepare(&obs, n).means();
        let mut rng = Rng::new(5);
        let v: Vec<f64> = (0..p.param_count()).map(|_| rng.range(-1.0, 1.0)).collect();
        let fv = p.fvp(&p.prepare(&obs, n), &v, 0.0);
        let eps = 1e-5;
        let theta = p.params();
        let at = |s: f64| {
            let mut q = p.clone();
            let t: Vec<f64> = theta.iter().zip(&v).map(|(a, b)| a + s * b).collect();
            q.set_params(&t);
            q
        };
        let gp = at(eps).kl_grad(&old, &p.log_std, &obs, n);
        let gm = at(-eps).kl_grad(&old, &p.log_std, &obs, n);
        for i in 0..fv.len() {
            let fd = (gp[i] - gm[i]) / (2.0 * eps);
            assert!(
                (fd - fv[i]).abs() < 1e-5 * (1.0 + fd.abs()),
                "component {i}: {fd} vs {}",
                fv[i]
            );
        }
        // Second order: KL(theta + e v) ~ 0.5 e^2 v^T F v.
        let e = 1e-3;
        let kl = at(e).kl_from(&old, &p.log_std, &obs, n);
        let vfv: f64 = v.iter().zip(&fv).map(|(a, b)| a * b).sum();
        assert!(
            (kl - 0.5 * e * e * vfv).abs() < 1e-2 * kl,
            "{kl} vs {}",
            0.5 * e * e * vfv
        );
    }

    #[test]
    fn loglik_gradient_matches_finite_differences() {
        let (p, obs, n) = setup();
        let mut rng = Rng::new(9);
        let acts: Vec<f64> = (0..n * 3).map(|_| rng.range(-1.0, 1.0)).collect();
        let w: Vec<f64> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
        let g = p.loglik_grad(&p.prepare(&obs, n), &acts, &w);
        let f = |q: &Policy| {
            let mu = q.prepare(&obs, n).means();
            let mut s = 0.0;
            for r in 0..n {
                for j in 0..3 {
                    let z = (acts[r * 3 + j] - mu[r * 3 + j]) * (-q.log_std[j]).exp();
                    s += w[r] * (-0.5 * z * z - q.log_std[j]);
                }
            }
            s / n as f64
        };
        let theta = p.params();
        for i in [0, 17, 200, theta.len() - 2, theta.len() - 1] {
            let mut q = p.clone();
            let mut t = theta.clone();
            t[i] += 1e-6;
            q.set_params(&t);
            let up = f(&q);
            t[i] -= 2e-6;
            q.set_params(&t);
            let fd = (up - f(&q)) / 2e-6;
            assert!(
                (fd - g[i]).abs() < 1e-5 * (1.0 + fd.abs()),
                "param {i}: {fd} vs {}",
                g[i]
            );
        }
    }

    #[test]
    fn log_std_is_floored_and_act_is_deterministic() {
        let (mut p, obs, _) = setup();
        let mut t = p.params();
        let l = t.len();
        t[l - 1] = -5.0;
        p.set_params(&t);
        assert_eq!(p.log_std[2], -1.0);
        assert_eq!(p.act(&obs[..6]), p.act(&obs[..6]));
    }
}
