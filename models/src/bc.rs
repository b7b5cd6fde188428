//! Behaviour cloning of the policy mean onto demonstration actions (mjrl's `BC` with MSE):
//! Adam on minibatches over a number of epochs, on the policy's normalised observations.

use crate::adam::Adam;
use crate::policy::Policy;
use crate::rng::Rng;

/// Fit the policy mean to (obs, act); returns the final epoch's mean squared error.
pub fn behaviour_clone(
    policy: &mut Policy,
    obs: &[f64],
    act: &[f64],
    epochs: usize,
    lr: f64,
    batch: usize,
    rng: &mut Rng,
) -> f64 {
    let (d, k) = (policy.obs_dim(), policy.act_dim());
    let n = act.len() / k;
    if n == 0 || epochs == 0 {
        return 0.0;
    }
    let x: Vec<f64> = obs
        .iter()
        .enumerate()
        .map(|(i, &o)| (o - policy.in_shift[i % d]) / policy.in_scale[i % d])
        .collect();
    let mut adam = Adam::new(policy.mlp.param_count(), lr);
    let mut order: Vec<usize> = (0..n).collect();
    let mut grad = vec![0.0; policy.mlp.param_count()];
    let mut xb = Vec::with_capacity(batch * d);
    let mut last = 0.0;
    for _ in 0..epochs {
        rng.shuffle(&mut order);
        let mut sse = 0.0;
        for idx in order.chunks(batch.max(1)) {
            xb.clear();
            for &i in idx {
                xb.extend_from_slice(&x[i * d..(i + 1) * d]);
            }
            let cache = policy.mlp.forward(&xb, idx.len());
            let out = cache.output();
            let scale = 2.0 / (idx.len() * k) as f64;
            let mut gout = vec![0.0; idx.len() * k];
            for (r, &i) in idx.iter().enumerate() {
                for j in 0..k {
                    let e = out[r * k + j] - act[i * k + j];
                    sse += e * e;
                    gout[r * k + j] = scale * e;
                }
            }
            grad.iter_mut().for_each(|g| *g = 0.0);
            policy.mlp.backward(&xb, &cache, &gout, &mut grad);
            adam.step(&mut policy.mlp.params, &grad);
        }
        last = sse / (n * k) as f64;
    }
    last
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clones_a_linear_controller() {
        let mut rng = Rng::new(8);
        let mut p = Policy::new(3, 2, &[32, 32], -0.1, -1.0, 0.01, &mut rng);
        let n = 2000;
        let obs: Vec<f64> = (0..n * 3).map(|_| rng.range(-1.0, 1.0)).collect();
        let act: Vec<f64> = (0..n)
            .flat_map(|i| {
                let o = &obs[i * 3..i * 3 + 3];
                [0.5 * o[0] - 0.3 * o[2], 0.2 * o[1]]
            })
            .collect();
        p.fit_normalisation(&obs, n);
        let mse = behaviour_clone(&mut p, &obs, &act, 30, 1e-3, 64, &mut rng);
        assert!(mse < 1e-3, "{mse}");
    }
}
