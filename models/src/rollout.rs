//! Batched rollouts: the [`BatchEnv`] interface (the kitchen's VecEnv and test tasks implement
//! it) and [`collect`], which runs one episode in every environment with the policy's mean or
//! sampled actions and returns the paths, concatenated env-major.

use crate::policy::Policy;
use crate::rng::Rng;

/// What one environment reports for one step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepOut {
    pub reward: f64,
    /// The episode counts as a success so far.
    pub success: bool,
    /// The environment failed (e.g. physics diverged); its episode ends here without this step.
    pub failed: bool,
}

/// A fixed batch of environments with a common horizon.
pub trait BatchEnv {
    fn len(&self) -> usize;
    fn obs_dim(&self) -> usize;
    fn act_dim(&self) -> usize;
    fn horizon(&self) -> usize;
    /// Reset environment i with `seeds[i]`; observations go to `obs` (len x obs_dim).
    fn reset(&mut self, seeds: &[u64], obs: &mut [f64]);
    /// Step the environments with `live[i]`; the others are left alone.
    fn step(&mut self, actions: &[f64], live: &[bool], obs: &mut [f64], out: &mut [StepOut]);
}

/// One path's place in [`Paths`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PathInfo {
    pub start: usize,
    pub len: usize,
    pub success: bool,
    pub ret: f64,
    pub failed: bool,
}

/// Samples of a batch of episodes, path after path.
#[derive(Clone, Debug, Default)]
pub struct Paths {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub obs: Vec<f64>,
    pub act: Vec<f64>,
    pub rew: Vec<f64>,
    pub t: Vec<usize>,
    pub paths: Vec<PathInfo>,
}

impl Paths {
    pub fn samples(&self) -> usize {
        self.rew.len()
    }
    pub fn success_rate(&self) -> f64 {
        let n = self.paths.len().max(1);
        self.paths.iter().filter(|p| p.success).count() as f64 / n as f64
    }
    pub fn mean_return(&self) -> f64 {
        let n = self.paths.len().max(1);
        self.paths.iter().map(|p| p.ret).sum::<f64>() / n as f64
    }
}

/// Run one episode per environment. `noise`: one generator per environment for sampled
/// actions, or `None` for the deterministic mean.
pub fn collect(
    policy: &Policy,
    env: &mut dyn BatchEnv,
    seeds: &[u64],
    mut noise: Option<&mut [Rng]>,
) -> Paths {
    let (n, d, k, h) = (env.len(), env.obs_dim(), env.act_dim(), env.horizon());
    let mut obs = vec![0.0; n * d];
    env.reset(seeds, &mut obs);
    let mut per_obs: Vec<Vec<f64>> = vec![Vec::with_capacity(h * d); n];
    let mut per_act: Vec<Vec<f64>> = vec![Vec::with_capacity(h * k); n];
    let mut per_rew: Vec<Vec<f64>> = vec![Vec::with_capacity(h); n];
    let mut live = vec![true; n];
    let mut success = vec![false; n];
    let mut failed = vec![false; n];
    let mut out = vec![StepOut::default(); n];
    for _ in 0..h {
        if !live.iter().any(|&l| l) {
            break;
        }
        let actions = match noise.as_deref_mut() {
            Some(rngs) => policy.sample_batch(&obs, n, rngs),
            None => policy.mean_batch(&obs, n),
        };
        let before = obs.clone();
        env.step(&actions, &live, &mut obs, &mut out);
        for i in 0..n {
            if !live[i] {
                continue;
            }
            if out[i].failed {
                live[i] = false;
                failed[i] = true;
                continue;
            }
            per_obs[i].extend_from_slice(&before[i * d..(i + 1) * d]);
            per_act[i].extend_from_slice(&actions[i * k..(i + 1) * k]);
            per_rew[i].push(out[i].reward);
            success[i] |= out[i].success;
        }
    }
    let mut p = Paths {
        obs_dim: d,
        act_dim: k,
        ..Default::default()
    };
    for i in 0..n {
        let len = per_rew[i].len();
        p.paths.push(PathInfo {
            start: p.rew.len(),
            len,
            success: success[i],
            ret: per_rew[i].iter().sum(),
            failed: failed[i],
        });
        p.obs.extend_from_slice(&per_obs[i]);
        p.act.extend_from_slice(&per_act[i]);
        p.rew.extend_from_slice(&per_rew[i]);
        p.t.extend(0..len);
    }
    p
}
