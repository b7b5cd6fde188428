//! Stage 1 on the real kitchen: train one expert for a (task, layout): optional scripted demos
//! and behaviour cloning, NPG iterations with rollouts on all cores through the sim's VecEnv,
//! evaluation with the mean action every k iterations, early stop, and the result (safetensors
//! weights, learning curve, evaluation success, iterations, core-seconds).

use crate::ExpertConfig;
use crate::baseline::Baseline;
use crate::bc::behaviour_clone;
use crate::error::ModelError;
use crate::npg::{DemoTerm, NpgSettings, npg_iteration};
use crate::policy::Policy;
use crate::rng::{Rng, mix};
use crate::rollout::{BatchEnv, StepOut, collect};
use crate::weights::save_policy;
use cacti_sim::scripted::{PlanVariant, ScriptedExpert, run_episode_variant};
use cacti_sim::{Env, EnvConfig, EnvSpec, OBS_DIM, Task, VecEnv};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Evaluation rounds (of `eval_rollouts` episodes each) that confirm a success at the stopping
/// threshold.
pub const CONFIRM_ROUNDS: usize = 3;

/// Noiseless scripted episodes that pick the demos' plan variant.
const DEMO_PROBES: u64 = 6;

/// The kitchen's VecEnv as a [`BatchEnv`] (per-environment errors end that episode).
pub struct KitchenBatch {
    vec: VecEnv,
    horizon: usize,
}

impl KitchenBatch {
    pub fn new(task: Task, layout_seed: u64, n: usize, config: EnvConfig) -> KitchenBatch {
        let specs: Vec<EnvSpec> = (0..n)
            .map(|i| EnvSpec {
                task,
                layout_seed,
                episode_seed: i as u64,
            })
            .collect();
        KitchenBatch {
            vec: VecEnv::new(&specs, config),
            horizon: config.horizon,
        }
    }
}

impl BatchEnv for KitchenBatch {
    fn len(&self) -> usize {
        self.vec.len()
    }
    fn obs_dim(&self) -> usize {
        OBS_DIM
    }
    fn act_dim(&self) -> usize {
        self.vec.action_dim()
    }
    fn horizon(&self) -> usize {
        self.horizon
    }
    fn reset(&mut self, seeds: &[u64], obs: &mut [f64]) {
        self.vec
            .envs_mut()
            .par_iter_mut()
            .zip(seeds.par_iter())
            .zip(obs.par_chunks_mut(OBS_DIM))
            .for_each(|((e, &s), o)| o.copy_from_slice(&e.reset(s)));
    }
    fn step(&mut self, actions: &[f64], live: &[bool], obs: &mut [f64], out: &mut [StepOut]) {
        let k = self.vec.action_dim();
        self.vec
            .envs_mut()
            .par_iter_mut()
            .zip(actions.par_chunks(k))
            .zip(obs.par_chunks_mut(OBS_DIM))
            .zip(out.par_iter_mut())
            .zip(live.par_iter())
            .for_each(|((((e, a), o), so), &l)| {
                if !l {
                    return;
                }
                *so = match e.step(a) {
                    Ok(s) => {
                        o.copy_from_slice(&s.observation);
                        StepOut {
                            reward: s.reward,
                            success: s.info.success,
                            failed: false,
                        }
                    }
                    Err(_) => StepOut {
                        failed: true,
                        ..StepOut::default()
                    },
                };
            });
    }
}

/// Progress after an evaluation or iteration.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct IterStats {
    /// NPG iterations done over all attempts (an attempt's cloned candidates are evaluated at
    /// the count its previous attempts left: 0 for the first).
    pub iteration: usize,
    /// Which attempt (0 = the first; see [`ExpertConfig::restarts`]).
    #[serde(default)]
    pub attempt: usize,
    /// Mean return of this iteration's training rollouts (or of the evaluation at iteration 0).
    pub mean_return: f64,
    /// Success of the training (sampled) rollouts.
    pub train_success: Option<f64>,
    /// Evaluation success (mean action), when evaluated at this iteration.
    pub eval_success: Option<f64>,
    pub kl: f64,
    pub core_seconds: f64,
}

/// What training an expert produced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExpertResult {
    /// The returned policy (the best evaluated one) as safetensors bytes.
    #[serde(skip)]
    pub weights: Vec<u8>,
    pub curve: Vec<IterStats>,
    /// Success of the returned policy on the evaluation episodes it was selected on.
    pub selection_success: f64,
    /// Success of the returned policy on fresh evaluation episodes (the reported figure).
    pub eval_success: f64,
    pub accepted: bool,
    /// NPG iterations over all attempts.
    pub iterations: usize,
    /// Attempts made (1 + restarts used); `core_seconds` and `iterations` cover all of them.
    pub attempts: usize,
    /// Success of the scripted controller on the demo episodes of the returned policy's
    /// attempt (when demos were used).
    pub demo_success: Option<f64>,
    /// CPU seconds (user + system) of the training's threads (see [`pool_cpu_seconds`]).
    pub core_seconds: f64,
    pub wall_seconds: f64,
    pub threads: usize,
}

/// CPU seconds (user + system) of the calling thread so far.
pub fn thread_cpu_seconds() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we pass; the clock id is always valid on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return 0.0;
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// CPU seconds used so far by the threads a training runs on: every thread of the current rayon
/// pool (the job's own pool inside a worker, the global one otherwise) plus the calling thread
/// when it is not one of them. Other jobs in the same process are not counted, so concurrent
/// jobs do not inflate each other's core-seconds.
pub fn pool_cpu_seconds() -> f64 {
    let pool: f64 = rayon::broadcast(|_| thread_cpu_seconds()).iter().sum();
    match rayon::current_thread_index() {
        Some(_) => pool,
        None => pool + thread_cpu_seconds(),
    }
}

/// Scripted demos: (obs, clean expert actions) and the success rate of the executed episodes.
/// Without a learner the scripted controller acts (plus noise) and only successful episodes
/// are kept; with a learner (DAgger) the learner's mean action (plus noise) is executed, every
/// visited state is labelled with the scripted controller's action, and all are kept.
#[allow(clippy::too_many_arguments)]
pub fn collect_demos(
    task: Task,
    layout_seed: u64,
    variant: PlanVariant,
    seeds: &[u64],
    action_noise: f64,
    config: EnvConfig,
    learner: Option<&Policy>,
) -> (Vec<f64>, Vec<f64>, f64) {
    let episodes: Vec<(Vec<f64>, Vec<f64>, bool)> = seeds
        .par_iter()
        .map(|&s| {
            let mut env = Env::new(task, layout_seed, s, config);
            let mut expert = ScriptedExpert::with_variant(&env, variant);
            let mut rng = Rng::new(mix(&[s, 0xde30]));
            let (mut o, mut a) = (Vec::new(), Vec::new());
            let mut obs = env.observation();
            for _ in 0..config.horizon {
                let clean = expert.act(&env);
                let driver = match learner {
                    Some(p) => p.act(&obs),
                    None => clean.to_vec(),
                };
                let exec: Vec<f64> = driver
                    .iter()
                    .map(|&c| (c + action_noise * rng.normal()).clamp(-1.0, 1.0))
                    .collect();
                o.extend_from_slice(&obs);
                a.extend_from_slice(&clean);
                match env.step(&exec) {
                    Ok(st) => obs = st.observation,
                    Err(_) => return (o, a, false),
                }
            }
            (o, a, env.success())
        })
        .collect();
    let ok = episodes.iter().filter(|e| e.2).count();
    let (mut obs, mut act) = (Vec::new(), Vec::new());
    for (o, a, s) in episodes {
        if s || learner.is_some() {
            obs.extend(o);
            act.extend(a);
        }
    }
    (obs, act, ok as f64 / seeds.len().max(1) as f64)
}

/// The scripted plan variant the demos of a layout use: the first of [`PlanVariant::ALL`] with
/// the most noiseless successes on the probe episodes (the default plan when it solves them
/// all). One variant per layout keeps the demos of one mode, which cloning needs.
pub fn choose_variant(
    task: Task,
    layout_seed: u64,
    probe_seeds: &[u64],
    config: EnvConfig,
) -> PlanVariant {
    let mut best = (0, PlanVariant::DEFAULT);
    for v in PlanVariant::ALL {
        let ok = probe_seeds
            .par_iter()
            .filter(|&&s| run_episode_variant(task, layout_seed, s, config, v).success)
            .count();
        if ok > best.0 {
            best = (ok, v);
        }
        if ok == probe_seeds.len() {
            break;
        }
    }
    best.1
}

fn settings(cfg: &ExpertConfig) -> NpgSettings {
    NpgSettings {
        gamma: cfg.gamma,
        gae_lambda: cfg.gae_lambda,
        cg_iters: cfg.cg_iters,
        cg_damping: cfg.cg_damping,
        delta: cfg.delta,
    }
}

/// A fresh policy for the config.
fn new_policy(cfg: &ExpertConfig, act_dim: usize, rng: &mut Rng) -> Policy {
    Policy::new(
        OBS_DIM,
        act_dim,
        &cfg.policy_hidden,
        cfg.init_log_std,
        cfg.min_log_std,
        cfg.last_layer_scale,
        rng,
    )
}

/// Behaviour cloning (plus DAgger rounds) of a fresh policy on the demos; the demo buffers
/// grow with DAgger data.
#[allow(clippy::too_many_arguments)]
fn clone_policy(
    cfg: &ExpertConfig,
    task: Task,
    layout_seed: u64,
    variant: PlanVariant,
    pair_seed: u64,
    candidate: u64,
    env_cfg: EnvConfig,
    demo_obs: &mut Vec<f64>,
    demo_act: &mut Vec<f64>,
    rng: &mut Rng,
) -> Policy {
    let act_dim = env_cfg.action_mode.dim();
    let mut policy = new_policy(cfg, act_dim, rng);
    if cfg.obs_norm {
        policy.fit_normalisation(demo_obs, demo_act.len() / act_dim);
    }
    let (e, lr, b) = (cfg.bc_epochs, cfg.bc_lr, cfg.bc_batch);
    behaviour_clone(&mut policy, demo_obs, demo_act, e, lr, b, rng);
    for round in 0..cfg.dagger_rounds {
        let seeds: Vec<u64> = (0..cfg.dagger_episodes as u64)
            .map(|i| mix(&[pair_seed, 4, candidate, round as u64, i]))
            .collect();
        let noise = cfg.demo_action_noise;
        let (o, a, _) = collect_demos(
            task,
            layout_seed,
            variant,
            &seeds,
            noise,
            env_cfg,
            Some(&policy),
        );
        demo_obs.extend(o);
        demo_act.extend(a);
        behaviour_clone(
            &mut policy,
            demo_obs,
            demo_act,
            cfg.dagger_epochs,
            lr,
            b,
            rng,
        );
    }
    if let Some(l) = cfg.bc_log_std {
        policy
            .log_std
            .iter_mut()
            .for_each(|v| *v = l.max(cfg.min_log_std));
    }
    policy
}

/// What one attempt at an expert left: its best evaluated policy and that policy's score.
struct Attempt {
    score: f64,
    policy: Policy,
    demo_success: Option<f64>,
}

/// Everything an attempt shares with the training it is part of.
struct Run<'a> {
    cfg: &'a ExpertConfig,
    task: Task,
    layout_seed: u64,
    env_cfg: EnvConfig,
    act_dim: usize,
    rng: Rng,
    eval_env: KitchenBatch,
    /// The training rollouts' environments (every attempt resets them per episode).
    train_env: KitchenBatch,
    /// Seed of every evaluation's episode set; evaluations done so far.
    pair_seed: u64,
    evals: u64,
    curve: Vec<IterStats>,
    /// NPG iterations over all attempts so far.
    iterations: usize,
    cpu0: f64,
    progress: &'a mut dyn FnMut(&IterStats) -> bool,
}

impl Run<'_> {
    fn core_s(&self) -> f64 {
        pool_cpu_seconds() - self.cpu0
    }

    /// Evaluate a policy on fresh episodes. A success at the stopping threshold is confirmed
    /// on CONFIRM_ROUNDS x eval_rollouts fresh episodes, and the confirmation alone scores the
    /// policy: the first run is biased upward, since it is what singled the policy out.
    /// Returns (success, mean return).
    fn assess(&mut self, p: &Policy) -> (f64, f64) {
        let first = self.eval_once(p);
        if first.0 < self.cfg.stop_success {
            return first;
        }
        let (mut sr, mut ret) = (0.0, 0.0);
        for _ in 0..CONFIRM_ROUNDS {
            let (s, r) = self.eval_once(p);
            sr += s / CONFIRM_ROUNDS as f64;
            ret += r / CONFIRM_ROUNDS as f64;
        }
        (sr, ret)
    }

    fn eval_once(&mut self, p: &Policy) -> (f64, f64) {
        self.evals += 1;
        let seeds: Vec<u64> = (0..self.cfg.eval_rollouts as u64)
            .map(|i| mix(&[self.pair_seed, 2, self.evals, i]))
            .collect();
        let ev = collect(p, &mut self.eval_env, &seeds, None);
        (ev.success_rate(), ev.mean_return())
    }

    /// Record a point of the curve; false when the caller cancelled.
    fn report(&mut self, st: IterStats) -> Result<(), ModelError> {
        self.curve.push(st);
        if (self.progress)(&st) {
            Ok(())
        } else {
            Err(ModelError::Cancelled(self.iterations))
        }
    }

    /// One attempt: demos and cloned candidates (when the recipe has demos), then NPG until a
    /// confirmed success at `stop_success` or `max_iterations`. `seed` draws its demo and
    /// training episodes (evaluations draw from the run's own sequence).
    fn attempt(&mut self, index: usize, seed: u64) -> Result<Attempt, ModelError> {
        let cfg = self.cfg;
        let (task, layout_seed, env_cfg, act_dim) =
            (self.task, self.layout_seed, self.env_cfg, self.act_dim);
        let mut baseline = Baseline::new(
            OBS_DIM,
            &cfg.baseline_hidden,
            cfg.baseline_lr,
            cfg.baseline_batch,
            cfg.baseline_epochs,
            &mut self.rng,
        );
        // Demo-augmented initialisation: up to `bc_candidates` cloned policies, kept best.
        let mut demo_success = None;
        let mut variant = PlanVariant::DEFAULT;
        let (mut demo_obs, mut demo_act) = (Vec::new(), Vec::new());
        if cfg.demo_episodes > 0 {
            let seeds: Vec<u64> = (0..cfg.demo_episodes as u64)
                .map(|i| mix(&[seed, 3, i]))
                .collect();
            let probe: Vec<u64> = (0..DEMO_PROBES).map(|i| mix(&[seed, 6, i])).collect();
            variant = choose_variant(task, layout_seed, &probe, env_cfg);
            let noise = cfg.demo_action_noise;
            let (o, a, s) = collect_demos(task, layout_seed, variant, &seeds, noise, env_cfg, None);
            demo_success = Some(s);
            demo_obs = o;
            demo_act = a;
        }
        let mut best: Option<(f64, Policy)> = None;
        if !demo_act.is_empty() {
            let mut best_data = None;
            for c in 0..cfg.bc_candidates as u64 {
                // Each candidate clones from the scripted demos (plus its own DAgger data).
                let (mut o, mut a) = (demo_obs.clone(), demo_act.clone());
                let p = clone_policy(
                    cfg,
                    task,
                    layout_seed,
                    variant,
                    seed,
                    c,
                    env_cfg,
                    &mut o,
                    &mut a,
                    &mut self.rng,
                );
                let (sr, ret) = self.assess(&p);
                self.report(IterStats {
                    iteration: self.iterations,
                    attempt: index,
                    mean_return: ret,
                    train_success: None,
                    eval_success: Some(sr),
                    kl: 0.0,
                    core_seconds: self.core_s(),
                })?;
                if best.as_ref().is_none_or(|b| sr > b.0) {
                    best = Some((sr, p));
                    best_data = Some((o, a));
                }
                if sr >= cfg.stop_success {
                    break;
                }
            }
            // The DAPG term uses the data the kept candidate was cloned on.
            if let Some((o, a)) = best_data {
                demo_obs = o;
                demo_act = a;
            }
        }
        let n_demo = demo_act.len() / act_dim;
        let mut policy = match &best {
            Some((_, p)) => p.clone(),
            None => new_policy(cfg, act_dim, &mut self.rng),
        };
        let mut normalised = best.is_some();
        let mut best = best.unwrap_or((-1.0, policy.clone()));
        if n_demo == 0 && cfg.max_iterations == 0 {
            best.0 = self.assess(&policy).0;
        }

        let mut iterations = 0;
        let s = settings(cfg);
        while best.0 < cfg.stop_success && iterations < cfg.max_iterations {
            let it = iterations;
            let seeds: Vec<u64> = (0..cfg.trajectories as u64)
                .map(|j| mix(&[seed, 1, it as u64, j]))
                .collect();
            let mut noise: Vec<Rng> = seeds.iter().map(|&s| Rng::new(mix(&[s, 0xac7]))).collect();
            let paths = collect(&policy, &mut self.train_env, &seeds, Some(&mut noise));
            if paths.samples() == 0 {
                return Err(ModelError::NoSamples);
            }
            if cfg.obs_norm && !normalised {
                policy.fit_normalisation(&paths.obs, paths.samples());
                normalised = true;
            }
            let weight = cfg.dapg_lambda0 * cfg.dapg_lambda1.powi(it as i32);
            let demo = (n_demo > 0 && weight > 0.0).then(|| DemoTerm {
                obs: &demo_obs,
                act: &demo_act,
                weight,
            });
            let up = npg_iteration(&mut policy, &mut baseline, &paths, demo, &s, &mut self.rng)?;
            iterations += 1;
            self.iterations += 1;
            let mut st = IterStats {
                iteration: self.iterations,
                attempt: index,
                mean_return: paths.mean_return(),
                train_success: Some(paths.success_rate()),
                eval_success: None,
                kl: up.kl,
                core_seconds: 0.0,
            };
            if iterations % cfg.eval_every == 0 || iterations == cfg.max_iterations {
                let (sr, _) = self.assess(&policy);
                st.eval_success = Some(sr);
                if sr >= best.0 {
                    best = (sr, policy.clone());
                }
            }
            st.core_seconds = self.core_s();
            self.report(st)?;
        }
        Ok(Attempt {
            score: best.0,
            policy: best.1,
            demo_success,
        })
    }
}

/// Train an expert for (task, layout). `progress` sees every evaluation of a cloned policy
/// and every NPG iteration; returning false cancels with [`ModelError::Cancelled`]. Each
/// evaluation uses fresh episodes. An attempt's policy (its best evaluated one) is judged by
/// the filter on `final_rollouts` more episodes that no decision looked at; when the filter
/// rejects it, a fresh attempt (new demos, candidates, training episodes, value baseline and
/// final episodes) follows, up to `restarts` times, unless the attempt's scripted demos all
/// failed (a fresh draw replays the same plan). The result is the first accepted attempt, or
/// the best-judged one when none is; its success is that attempt's own final evaluation.
pub fn train_expert(
    cfg: &ExpertConfig,
    task: Task,
    layout_seed: u64,
    seed: u64,
    progress: &mut dyn FnMut(&IterStats) -> bool,
) -> Result<ExpertResult, ModelError> {
    cfg.validate()?;
    let t0 = Instant::now();
    let env_cfg = EnvConfig {
        action_mode: cfg.action_mode,
        ..EnvConfig::default()
    };
    // Every episode set is drawn for this (task, layout, seed), so experts of a campaign are
    // judged on independent samples (a set shared by every pair makes their errors correlated).
    let pair_seed = mix(&[seed, layout_seed, task.index() as u64]);
    let mut run = Run {
        cfg,
        task,
        layout_seed,
        env_cfg,
        act_dim: cfg.action_mode.dim(),
        rng: Rng::new(mix(&[seed, layout_seed, task.index() as u64, 0x1])),
        eval_env: KitchenBatch::new(task, layout_seed, cfg.eval_rollouts, env_cfg),
        train_env: KitchenBatch::new(task, layout_seed, cfg.trajectories, env_cfg),
        pair_seed,
        evals: 0,
        curve: Vec::new(),
        iterations: 0,
        cpu0: pool_cpu_seconds(),
        progress,
    };
    // (attempt, its final success): the first the filter accepts, else the best-judged one.
    let mut best: Option<(Attempt, f64)> = None;
    let mut final_env = (cfg.final_rollouts != cfg.eval_rollouts)
        .then(|| KitchenBatch::new(task, layout_seed, cfg.final_rollouts, env_cfg));
    let mut attempts = 0;
    while attempts <= cfg.restarts {
        // The first attempt draws from the pair's seed itself, later ones from derived seeds;
        // each attempt's final evaluation has episodes of its own.
        let k = attempts as u64;
        let attempt_seed = if k == 0 {
            pair_seed
        } else {
            mix(&[pair_seed, 7, k])
        };
        let final_seed = |i: u64| {
            if k == 0 {
                mix(&[pair_seed, 5, i])
            } else {
                mix(&[pair_seed, 5, k, i])
            }
        };
        let a = run.attempt(attempts, attempt_seed)?;
        attempts += 1;
        let final_seeds: Vec<u64> = (0..cfg.final_rollouts as u64).map(final_seed).collect();
        let env = final_env.as_mut().unwrap_or(&mut run.eval_env);
        let success = collect(&a.policy, env, &final_seeds, None).success_rate();
        let hopeless = a.demo_success == Some(0.0);
        if best.as_ref().is_none_or(|b| success > b.1) {
            best = Some((a, success));
        }
        if success >= cfg.success_filter || hopeless {
            break;
        }
    }
    let (best, eval_success) = best.expect("at least one attempt");
    Ok(ExpertResult {
        weights: save_policy(&best.policy)?,
        selection_success: best.score.max(0.0),
        eval_success,
        accepted: eval_success >= cfg.success_filter,
        iterations: run.iterations,
        attempts,
        demo_success: best.demo_success,
        core_seconds: run.core_s(),
        wall_seconds: t0.elapsed().as_secs_f64(),
        threads: rayon::current_num_threads(),
        curve: run.curve,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iteration_stats_round_trip_through_json() {
        let s = IterStats {
            iteration: 0,
            attempt: 1,
            mean_return: -3.5,
            train_success: None,
            eval_success: Some(0.9),
            kl: 0.0,
            core_seconds: 1.25,
        };
        let j = serde_json::to_string(&s).unwrap();
        assert_eq!(serde_json::from_str::<IterStats>(&j).unwrap(), s);
    }

    /// A tiny end-to-end run on the kitchen: demos, one cloned candidate, two NPG iterations,
    /// weights that load back and act deterministically.
    #[test]
    fn tiny_training_run_produces_loadable_weights() {
        let cfg = ExpertConfig {
            trajectories: 4,
            max_iterations: 2,
            eval_rollouts: 3,
            final_rollouts: 5,
            eval_every: 1,
            stop_success: 1.0,
            demo_episodes: 3,
            bc_epochs: 2,
            bc_candidates: 1,
            baseline_epochs: 1,
            restarts: 0,
            ..ExpertConfig::fast()
        };
        let mut seen = vec![];
        let r = train_expert(&cfg, Task::SlideOpen, 1, 0, &mut |s| {
            seen.push(s.iteration);
            true
        })
        .unwrap();
        assert_eq!(r.curve.len(), seen.len());
        assert!(r.iterations <= 2);
        let p = crate::load_policy(&r.weights).unwrap();
        let obs = Env::new(Task::SlideOpen, 1, 0, EnvConfig::default()).observation();
        assert_eq!(p.act(&obs), p.act(&obs));
        assert_eq!(p.act(&obs).len(), 9);
        let cancelled = train_expert(&cfg, Task::SlideOpen, 1, 0, &mut |_| false);
        assert!(matches!(cancelled, Err(ModelError::Cancelled(0))));
    }

    /// An attempt the filter rejects is followed by `restarts` fresh ones; the curve tells the
    /// attempts apart and counts iterations over all of them.
    #[test]
    fn restarts_follow_an_attempt_that_falls_short() {
        let cfg = ExpertConfig {
            trajectories: 4,
            max_iterations: 1,
            eval_rollouts: 2,
            final_rollouts: 2,
            stop_success: 1.0,
            restarts: 1,
            baseline_epochs: 1,
            ..ExpertConfig::reference()
        };
        let r = train_expert(&cfg, Task::LightOn, 2, 0, &mut |_| true).unwrap();
        assert_eq!((r.attempts, r.iterations), (2, 2));
        let its: Vec<(usize, usize)> = r.curve.iter().map(|s| (s.attempt, s.iteration)).collect();
        assert_eq!(its, vec![(0, 1), (1, 2)]);
        let one = train_expert(
            &ExpertConfig { restarts: 0, ..cfg },
            Task::LightOn,
            2,
            0,
            &mut |_| true,
        )
        .unwrap();
        assert_eq!((one.attempts, one.iterations), (1, 1));
        // the first attempt does not depend on whether restarts are allowed
        let key = |s: &IterStats| (s.mean_return, s.train_success, s.eval_success, s.kl);
        assert_eq!(key(&one.curve[0]), key(&r.curve[0]));
    }
}
