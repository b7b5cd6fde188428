//! A batch of environments stepped in parallel on all cores (rayon). Each environment keeps its
//! own task, layout and episode seed; actions come in as one flat slice (env-major).

use crate::env::{Env, EnvConfig, OBS_DIM, SimError, Step};
use crate::task::Task;
use rayon::prelude::*;

/// What one environment of the batch is: task, layout seed, episode seed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EnvSpec {
    pub task: Task,
    pub layout_seed: u64,
    pub episode_seed: u64,
}

/// Many environments, stepped together.
pub struct VecEnv {
    envs: Vec<Env>,
}

impl VecEnv {
    /// Build the environments (in parallel).
    pub fn new(specs: &[EnvSpec], config: EnvConfig) -> VecEnv {
        let envs = specs
            .par_iter()
            .map(|s| Env::new(s.task, s.layout_seed, s.episode_seed, config))
            .collect();
        VecEnv { envs }
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }
    pub fn action_dim(&self) -> usize {
        self.envs.first().map_or(0, |e| e.action_dim())
    }
    pub fn envs(&self) -> &[Env] {
        &self.envs
    }
    pub fn envs_mut(&mut self) -> &mut [Env] {
        &mut self.envs
    }

    /// Reset every environment with its own episode seed; observations go to `obs`
    /// (len() x OBS_DIM, env-major).
    pub fn reset(&mut self, episode_seeds: &[u64], obs: &mut [f64]) -> Result<(), SimError> {
        let n = self.envs.len();
        if episode_seeds.len() != n || obs.len() != n * OBS_DIM {
            return Err(SimError::BatchSize {
                expected: n,
                got: episode_seeds.len(),
            });
        }
        self.envs
            .par_iter_mut()
            .zip(episode_seeds.par_iter())
            .zip(obs.par_chunks_mut(OBS_DIM))
            .for_each(|((e, &s), o)| {
                o.copy_from_slice(&e.reset(s));
            });
        Ok(())
    }

    /// Step every environment with its slice of `actions` (len() x action_dim, env-major);
    /// results go to `out` (one per environment). The first error is returned (the other
    /// environments still stepped).
    pub fn step(&mut self, actions: &[f64], out: &mut [Step]) -> Result<(), SimError> {
        let n = self.envs.len();
        let dim = self.action_dim();
        if actions.len() != n * dim || out.len() != n {
            return Err(SimError::BatchSize {
                expected: n,
                got: out.len().min(actions.len() / dim.max(1)),
            });
        }
        let errors: Vec<Option<SimError>> = self
            .envs
            .par_iter_mut()
            .zip(actions.par_chunks(dim))
            .zip(out.par_iter_mut())
            .map(|((e, a), o)| match e.step(a) {
                Ok(s) => {
                    *o = s;
                    None
                }
                Err(err) => Some(err),
            })
            .collect();
        match errors.into_iter().flatten().next() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batch_matches_single_environments() {
        let specs: Vec<EnvSpec> = (0..4)
            .map(|i| EnvSpec {
                task: Task::ALL[i * 4],
                layout_seed: i as u64,
                episode_seed: 7,
            })
            .collect();
        let mut v = VecEnv::new(&specs, EnvConfig::default());
        let mut singles: Vec<Env> = specs
            .iter()
            .map(|s| Env::new(s.task, s.layout_seed, s.episode_seed, EnvConfig::default()))
            .collect();
        let actions: Vec<f64> = (0..4 * 9).map(|i| ((i as f64) * 0.3).sin()).collect();
        let blank = singles[0].step(&[0.0; 9]).unwrap();
        singles[0] = Env::new(specs[0].task, specs[0].layout_seed, 7, EnvConfig::default());
        let mut out = vec![blank; 4];
        for _ in 0..3 {
            v.step(&actions, &mut out).unwrap();
            for (i, e) in singles.iter_mut().enumerate() {
                let s = e.step(&actions[i * 9..(i + 1) * 9]).unwrap();
                assert_eq!(s, out[i]);
            }
        }
        let mut obs = vec![0.0; 4 * OBS_DIM];
        v.reset(&[1, 2, 3, 4], &mut obs).unwrap();
        assert_eq!(&obs[..OBS_DIM], &singles[0].reset(1)[..]);
    }
}
