//! `worker bench expert`: train experts for a sample of (task, layout) pairs and report, per
//! pair, success reached, iterations and core-seconds; the last line is
//! `median_core_s=<f> accepted_frac=<f>` (median over accepted experts' core-seconds).

use crate::ExpertConfig;
use crate::expert::{KitchenBatch, train_expert};
use crate::rng::mix;
use crate::rollout::collect;
use cacti_sim::Task;
use std::fmt;

/// One pair's outcome.
#[derive(Clone, Debug, PartialEq)]
pub struct PairOutcome {
    pub task: Task,
    pub layout_seed: u64,
    /// Evaluation success of the returned expert on fresh episodes (None: training failed).
    pub success: Option<f64>,
    /// Its success on the episodes it was selected on.
    pub selection_success: Option<f64>,
    pub accepted: bool,
    pub iterations: usize,
    pub attempts: usize,
    pub demo_success: Option<f64>,
    pub core_seconds: f64,
    pub wall_seconds: f64,
    /// Success of the returned expert on `recheck` more fresh episodes (the filter's check of
    /// itself: how often 30 evaluation episodes mislead), when asked for.
    pub recheck_success: Option<f64>,
    pub error: Option<String>,
}

/// The benchmark's report.
#[derive(Clone, Debug, PartialEq)]
pub struct ExpertBenchReport {
    pub pairs: Vec<PairOutcome>,
    pub threads: usize,
    /// Median core-seconds over accepted experts (NaN when none was accepted).
    pub median_core_s: f64,
    pub accepted_frac: f64,
}

/// One training layout (seed = task index) for each of the 18 tasks.
pub fn default_pairs() -> Vec<(Task, u64)> {
    Task::ALL
        .iter()
        .enumerate()
        .map(|(i, &t)| (t, i as u64))
        .collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Success of an expert's weights on `episodes` fresh episodes (seeds no training or
/// evaluation uses).
pub fn recheck(
    weights: &[u8],
    cfg: &ExpertConfig,
    task: Task,
    layout_seed: u64,
    episodes: usize,
) -> Result<f64, crate::ModelError> {
    let policy = crate::load_policy(weights)?;
    let env_cfg = cacti_sim::EnvConfig {
        action_mode: cfg.action_mode,
        ..cacti_sim::EnvConfig::default()
    };
    let mut env = KitchenBatch::new(task, layout_seed, episodes, env_cfg);
    let seeds: Vec<u64> = (0..episodes as u64)
        .map(|i| mix(&[0x7ec4_ec4, layout_seed, i]))
        .collect();
    Ok(collect(&policy, &mut env, &seeds, None).success_rate())
}

/// Train one expert per pair (seed 0), one after another, each on all of rayon's threads;
/// `recheck` > 0 evaluates each returned expert on that many more fresh episodes.
pub fn run_expert_bench(
    pairs: &[(Task, u64)],
    cfg: &ExpertConfig,
    recheck_episodes: usize,
) -> ExpertBenchReport {
    let mut out = Vec::new();
    for &(task, layout_seed) in pairs {
        let r = train_expert(cfg, task, layout_seed, 0, &mut |_| true);
        out.push(match r {
            Ok(r) => PairOutcome {
                recheck_success: (recheck_episodes > 0)
                    .then(|| recheck(&r.weights, cfg, task, layout_seed, recheck_episodes).ok())
                    .flatten(),
                task,
                layout_seed,
                success: Some(r.eval_success),
                selection_success: Some(r.selection_success),
                accepted: r.accepted,
                iterations: r.iterations,
                attempts: r.attempts,
                demo_success: r.demo_success,
                core_seconds: r.core_seconds,
                wall_seconds: r.wall_seconds,
                error: None,
            },
            Err(e) => PairOutcome {
                task,
                layout_seed,
                success: None,
                selection_success: None,
                accepted: false,
                iterations: 0,
                attempts: 0,
                demo_success: None,
                core_seconds: 0.0,
                wall_seconds: 0.0,
                recheck_success: None,
                error: Some(e.to_string()),
            },
        });
    }
    let accepted: Vec<f64> = out
        .iter()
        .filter(|p| p.accepted)
        .map(|p| p.core_seconds)
        .collect();
    let accepted_frac = accepted.len() as f64 / out.len().max(1) as f64;
    ExpertBenchReport {
        threads: rayon::current_num_threads(),
        median_core_s: median(accepted),
        accepted_frac,
        pairs: out,
    }
}

impl fmt::Display for ExpertBenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "cacti-models expert benchmark: {} pairs, {} threads; core-s = CPU seconds of the training's threads",
            self.pairs.len(),
            self.threads
        )?;
        writeln!(
            f,
            "{:<12} {:>7} {:>8} {:>9} {:>9} {:>6} {:>5} {:>9} {:>8} {:>8}",
            "task",
            "layout",
            "success",
            "selected",
            "accepted",
            "iters",
            "tries",
            "core_s",
            "demo_ok",
            "recheck"
        )?;
        for p in &self.pairs {
            let s = p.success.map_or("error".to_string(), |s| format!("{s:.3}"));
            let sel = p
                .selection_success
                .map_or("-".to_string(), |s| format!("{s:.3}"));
            let d = p
                .demo_success
                .map_or("-".to_string(), |s| format!("{s:.2}"));
            let rc = p
                .recheck_success
                .map_or("-".to_string(), |s| format!("{s:.3}"));
            writeln!(
                f,
                "{:<12} {:>7} {:>8} {:>9} {:>9} {:>6} {:>5} {:>9.1} {:>8} {:>8}{}",
                p.task.name(),
                p.layout_seed,
                s,
                sel,
                p.accepted,
                p.iterations,
                p.attempts,
                p.core_seconds,
                d,
                rc,
                p.error
                    .as_ref()
                    .map_or(String::new(), |e| format!("  ({e})"))
            )?;
        }
        write!(
            f,
            "median_core_s={:.1} accepted_frac={:.3}",
            self.median_core_s, self.accepted_frac
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_sample_covers_every_task_and_median_is_right() {
        let p = default_pairs();
        assert_eq!(p.len(), 18);
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(vec![]).is_nan());
    }
}
