//! Benchmarks the worker binary prints: control-step throughput (one environment on one core,
//! then a VecEnv on all cores) and the scripted controllers' success over tasks x layouts.

use crate::env::{Env, EnvConfig, Step};
use crate::scripted::{self, PlanVariant};
use crate::task::Task;
use crate::vec_env::{EnvSpec, VecEnv};
use rayon::prelude::*;
use std::fmt;
use std::time::Instant;

/// Throughput figures.
#[derive(Clone, Debug, PartialEq)]
pub struct SimBenchReport {
    pub steps_per_s_core: f64,
    pub steps_per_s_all: f64,
    pub threads: usize,
    pub envs: usize,
    pub substeps: usize,
    pub physics_dt_ms: f64,
    pub seconds_per_phase: f64,
}

impl fmt::Display for SimBenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "cacti-sim step benchmark: random actions, all 18 tasks, contacts and articulated objects live"
        )?;
        writeln!(
            f,
            "physics: {} substeps x {:.1} ms = 80 ms per control step (12.5 Hz)",
            self.substeps, self.physics_dt_ms
        )?;
        writeln!(
            f,
            "one env, one core: {:.0} control steps/s",
            self.steps_per_s_core
        )?;
        writeln!(
            f,
            "VecEnv of {} envs on {} threads: {:.0} control steps/s",
            self.envs, self.threads, self.steps_per_s_all
        )?;
        write!(
            f,
            "steps_per_s_core={:.1} steps_per_s_all={:.1} threads={} envs={} substeps={}",
            self.steps_per_s_core, self.steps_per_s_all, self.threads, self.envs, self.substeps
        )
    }
}

/// A smooth pseudo-random action stream (deterministic), so the arm sweeps around and touches things.
fn action(t: usize, env: usize, out: &mut [f64]) {
    for (i, a) in out.iter_mut().enumerate() {
        *a = (0.37 * t as f64 + 1.3 * i as f64 + 0.71 * env as f64).sin();
    }
}

/// Measure one environment on this thread, then a VecEnv on all of rayon's threads.
pub fn run_sim_bench(seconds_per_phase: f64) -> SimBenchReport {
    run_sim_bench_with(seconds_per_phase, EnvConfig::default())
}

/// [`run_sim_bench`] with a given environment configuration (substeps, solver iterations).
pub fn run_sim_bench_with(seconds_per_phase: f64, config: EnvConfig) -> SimBenchReport {
    // Phase 1: one environment.
    let mut env = Env::new(Task::MicrowaveOpen, 0, 0, config);
    let mut a = [0.0; 9];
    let mut steps = 0usize;
    let start = Instant::now();
    let mut episode = 0u64;
    while start.elapsed().as_secs_f64() < seconds_per_phase {
        for t in 0..config.horizon {
            action(t, 0, &mut a);
            env.step(&a).expect("bench step");
            steps += 1;
        }
        episode += 1;
        env.reset(episode);
    }
    let steps_per_s_core = steps as f64 / start.elapsed().as_secs_f64();

    // Phase 2: a VecEnv on all cores.
    let threads = rayon::current_num_threads();
    let n = (threads * 8).max(18);
    let specs: Vec<EnvSpec> = (0..n)
        .map(|i| EnvSpec {
            task: Task::ALL[i % Task::COUNT],
            layout_seed: i as u64,
            episode_seed: i as u64,
        })
        .collect();
    let mut v = VecEnv::new(&specs, config);
    let dim = v.action_dim();
    let mut actions = vec![0.0; n * dim];
    let blank = Env::new(Task::LightOn, 0, 0, config)
        .step(&[0.0; 9])
        .expect("blank step");
    let mut out: Vec<Step> = vec![blank; n];
    let mut obs = vec![0.0; n * crate::env::OBS_DIM];
    let mut steps = 0usize;
    let start = Instant::now();
    let mut round = 0u64;
    while start.elapsed().as_secs_f64() < seconds_per_phase {
        for t in 0..config.horizon {
            for e in 0..n {
                action(t, e, &mut actions[e * dim..(e + 1) * dim]);
            }
            v.step(&actions, &mut out).expect("bench step");
            steps += n;
        }
        round += 1;
        let seeds: Vec<u64> = (0..n as u64).map(|i| i + round * 1000).collect();
        v.reset(&seeds, &mut obs).expect("bench reset");
    }
    let steps_per_s_all = steps as f64 / start.elapsed().as_secs_f64();
    SimBenchReport {
        steps_per_s_core,
        steps_per_s_all,
        threads,
        envs: n,
        substeps: config.substeps,
        physics_dt_ms: 80.0 / config.substeps as f64,
        seconds_per_phase,
    }
}

/// Scripted-controller success per task.
#[derive(Clone, Debug, PartialEq)]
pub struct ScriptedReport {
    /// (task, successes, layouts tried) of the expert the report is about.
    pub rows: Vec<(Task, usize, usize)>,
    /// For the searching expert: successes of the single default plan per task (same order).
    pub single_plan: Option<Vec<usize>>,
}

impl ScriptedReport {
    /// The lowest per-task success rate.
    pub fn min_success(&self) -> f64 {
        self.rows
            .iter()
            .map(|&(_, s, n)| s as f64 / n.max(1) as f64)
            .fold(1.0, f64::min)
    }
}

impl fmt::Display for ScriptedReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.single_plan {
            Some(_) => writeln!(
                f,
                "{:<12} {:>9} {:>6} {:>12}",
                "task", "successes", "rate", "single plan"
            )?,
            None => writeln!(f, "{:<12} {:>9} {:>6}", "task", "successes", "rate")?,
        }
        for (i, &(t, s, n)) in self.rows.iter().enumerate() {
            write!(
                f,
                "{:<12} {:>5}/{:<3} {:>6.2}",
                t.name(),
                s,
                n,
                s as f64 / n.max(1) as f64
            )?;
            if let Some(single) = &self.single_plan {
                write!(f, " {:>8}/{:<3}", single[i], n)?;
            }
            writeln!(f)?;
        }
        if let Some(single) = &self.single_plan {
            let n: usize = self.rows.iter().map(|r| r.2).sum();
            let total: usize = self.rows.iter().map(|r| r.1).sum();
            let single_total: usize = single.iter().sum();
            let single_min = self
                .rows
                .iter()
                .zip(single)
                .map(|(r, &s)| s as f64 / r.2.max(1) as f64)
                .fold(1.0, f64::min);
            writeln!(
                f,
                "search over {} plan variants: {total}/{n}; single default plan: {single_total}/{n}, min {single_min:.3}",
                PlanVariant::ALL.len()
            )?;
        }
        write!(f, "scripted_success_min={:.3}", self.min_success())
    }
}

/// Run the scripted expert on `layouts_per_task` training layouts (seeds 0..n) for every task,
/// in parallel. The expert searches: it tries its plan variants in simulation from the reset
/// state and keeps the first that succeeds; the report also gives the single default plan's
/// successes.
pub fn run_scripted_bench(layouts_per_task: usize) -> ScriptedReport {
    let jobs: Vec<(Task, u64)> = Task::ALL
        .iter()
        .flat_map(|&t| (0..layouts_per_task as u64).map(move |s| (t, s)))
        .collect();
    let out: Vec<(Task, Option<usize>)> = jobs
        .par_iter()
        .map(|&(t, s)| {
            (
                t,
                scripted::run_episode_best_of(t, s, s, EnvConfig::default()).1,
            )
        })
        .collect();
    let count = |t: Task, pred: &dyn Fn(Option<usize>) -> bool| {
        out.iter().filter(|(u, v)| *u == t && pred(*v)).count()
    };
    let rows = Task::ALL
        .iter()
        .map(|&t| (t, count(t, &|v| v.is_some()), layouts_per_task))
        .collect();
    let single = Task::ALL
        .iter()
        .map(|&t| count(t, &|v| v == Some(0)))
        .collect();
    ScriptedReport {
        rows,
        single_plan: Some(single),
    }
}

/// [`run_scripted_bench`] with a given configuration; also returns the deepest contact
/// penetration seen (m) and the number of diverged episodes.
pub fn run_scripted_bench_with(
    layouts_per_task: usize,
    config: EnvConfig,
) -> (ScriptedReport, f64, usize) {
    let jobs: Vec<(Task, u64)> = Task::ALL
        .iter()
        .flat_map(|&t| (0..layouts_per_task as u64).map(move |s| (t, s)))
        .collect();
    let reports: Vec<(Task, scripted::EpisodeReport)> = jobs
        .par_iter()
        .map(|&(t, s)| (t, scripted::run_episode_with(t, s, s, config)))
        .collect();
    let worst = reports
        .iter()
        .map(|(_, r)| r.max_penetration)
        .fold(0.0, f64::max);
    let diverged = reports.iter().filter(|(_, r)| r.diverged).count();
    let rows = Task::ALL
        .iter()
        .map(|&t| {
            let ok = reports.iter().filter(|(u, r)| *u == t && r.success).count();
            (t, ok, layouts_per_task)
        })
        .collect();
    (
        ScriptedReport {
            rows,
            single_plan: None,
        },
        worst,
        diverged,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sim_bench_last_line_has_the_keys() {
        let r = run_sim_bench(0.05);
        let text = r.to_string();
        let last = text.lines().last().unwrap();
        assert!(last.starts_with("steps_per_s_core="), "{last}");
        assert!(last.contains(" steps_per_s_all="));
        assert!(r.steps_per_s_core > 0.0);
    }

    #[test]
    fn scripted_report_formats_min() {
        let r = ScriptedReport {
            rows: vec![(Task::LightOn, 19, 20), (Task::LightOff, 20, 20)],
            single_plan: Some(vec![18, 20]),
        };
        assert!((r.min_success() - 0.95).abs() < 1e-12);
        assert!(
            r.to_string()
                .lines()
                .last()
                .unwrap()
                .starts_with("scripted_success_min=0.950")
        );
    }
}
