//! Natural policy gradient as in mjrl's `NPG`: GAE on a fitted baseline, whitened advantages,
//! the vanilla gradient, CG on the Fisher-vector product, the normalised step
//! alpha = sqrt(delta / g^T x), then the baseline fit on the batch's discounted returns.
//! Optionally DAPG's demo term: demo samples join the gradient with a decaying weight.

use crate::baseline::Baseline;
use crate::cg::cg_solve;
use crate::error::ModelError;
use crate::policy::Policy;
use crate::rng::Rng;
use crate::rollout::Paths;

/// The NPG constants (mjrl's names in comments).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NpgSettings {
    pub gamma: f64,
    pub gae_lambda: f64,
    /// `FIM_invert_args['iters']`
    pub cg_iters: usize,
    /// `FIM_invert_args['damping']`
    pub cg_damping: f64,
    /// Normalised step size: alpha = sqrt(delta / g^T F^-1 g).
    pub delta: f64,
}

/// Demonstrations for the DAPG term: samples and their weight this iteration.
pub struct DemoTerm<'a> {
    pub obs: &'a [f64],
    pub act: &'a [f64],
    pub weight: f64,
}

/// What one update did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdateStats {
    pub alpha: f64,
    pub kl: f64,
    pub grad_norm: f64,
    pub baseline_mse: f64,
}

/// Discounted returns (no bootstrap) and GAE advantages per sample; `values` per sample.
pub fn returns_and_gae(p: &Paths, values: &[f64], gamma: f64, lambda: f64) -> (Vec<f64>, Vec<f64>) {
    let n = p.samples();
    let mut ret = vec![0.0; n];
    let mut adv = vec![0.0; n];
    for path in &p.paths {
        if path.len == 0 {
            continue;
        }
        let (s, l) = (path.start, path.len);
        let mut acc = 0.0;
        for t in (0..l).rev() {
            acc = p.rew[s + t] + gamma * acc;
            ret[s + t] = acc;
        }
        // mjrl: a path cut at the horizon (not terminated) bootstraps with its last value.
        let last = if path.failed { 0.0 } else { values[s + l - 1] };
        let mut gae = 0.0;
        for t in (0..l).rev() {
            let next = if t + 1 < l { values[s + t + 1] } else { last };
            let delta = p.rew[s + t] + gamma * next - values[s + t];
            gae = delta + gamma * lambda * gae;
            adv[s + t] = gae;
        }
    }
    (ret, adv)
}

/// Whiten in place: (a - mean) / (std + 1e-6).
pub fn whiten(a: &mut [f64]) {
    let n = a.len().max(1) as f64;
    let m = a.iter().sum::<f64>() / n;
    let s = (a.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt();
    a.iter_mut().for_each(|x| *x = (*x - m) / (s + 1e-6));
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// One NPG update of `policy` on the batch, with advantages `adv` (already whitened).
pub fn npg_update(
    policy: &mut Policy,
    paths: &Paths,
    adv: &[f64],
    demo: Option<DemoTerm<'_>>,
    s: &NpgSettings,
) -> Result<UpdateStats, ModelError> {
    let n = paths.samples();
    if n == 0 {
        return Err(ModelError::NoSamples);
    }
    let prep = policy.prepare(&paths.obs, n);
    let mut g = policy.loglik_grad(&prep, &paths.act, adv);
    if let Some(d) = demo {
        let nd = d.act.len() / policy.act_dim();
        if nd > 0 && d.weight > 0.0 {
            let dprep = policy.prepare(d.obs, nd);
            let w = vec![d.weight; nd];
            let gd = policy.loglik_grad(&dprep, d.act, &w);
            let tot = (n + nd) as f64;
            for (gi, di) in g.iter_mut().zip(gd) {
                *gi = (*gi * n as f64 + di * nd as f64) / tot;
            }
        }
    }
    if g.iter().any(|v| !v.is_finite()) {
        return Err(ModelError::NonFinite("policy gradient"));
    }
    let x = cg_solve(
        |v| policy.fvp(&prep, v, s.cg_damping),
        &g,
        &g,
        s.cg_iters,
        1e-10,
    );
    let gx = dot(&g, &x);
    let alpha = (s.delta / (gx.abs() + 1e-20)).sqrt();
    let old_means = prep.means();
    let old_log_std = policy.log_std.clone();
    let theta: Vec<f64> = policy
        .params()
        .iter()
        .zip(&x)
        .map(|(t, xi)| t + alpha * xi)
        .collect();
    if theta.iter().any(|v| !v.is_finite()) {
        return Err(ModelError::NonFinite("policy parameters"));
    }
    policy.set_params(&theta);
    let kl = policy.kl_from(&old_means, &old_log_std, &paths.obs, n);
    Ok(UpdateStats {
        alpha,
        kl,
        grad_norm: dot(&g, &g).sqrt(),
        baseline_mse: 0.0,
    })
}

/// One full iteration on collected paths: advantages on the current baseline, the update, then
/// the baseline fit.
pub fn npg_iteration(
    policy: &mut Policy,
    baseline: &mut Baseline,
    paths: &Paths,
    demo: Option<DemoTerm<'_>>,
    s: &NpgSettings,
    rng: &mut Rng,
) -> Result<UpdateStats, ModelError> {
    let feats = Baseline::features(&paths.obs, &paths.t, paths.obs_dim);
    let values = baseline.predict(&feats);
    let (ret, mut adv) = returns_and_gae(paths, &values, s.gamma, s.gae_lambda);
    whiten(&mut adv);
    let mut stats = npg_update(policy, paths, &adv, demo, s)?;
    stats.baseline_mse = baseline.fit(&feats, &ret, rng);
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rollout::PathInfo;

    #[test]
    fn gae_with_lambda_one_and_zero_values_is_the_return() {
        let p = Paths {
            obs_dim: 1,
            act_dim: 1,
            obs: vec![0.0; 3],
            act: vec![0.0; 3],
            rew: vec![1.0, 2.0, 3.0],
            t: vec![0, 1, 2],
            paths: vec![PathInfo {
                start: 0,
                len: 3,
                success: false,
                ret: 6.0,
                failed: true,
            }],
        };
        let (ret, adv) = returns_and_gae(&p, &[0.0; 3], 0.5, 1.0);
        assert_eq!(ret, vec![1.0 + 0.5 * 2.0 + 0.25 * 3.0, 2.0 + 1.5, 3.0]);
        assert_eq!(ret, adv);
        let mut w = vec![1.0, 2.0, 3.0];
        whiten(&mut w);
        assert!(w.iter().sum::<f64>().abs() < 1e-12);
    }
}
