//! `train_expert` (stage 1, Collect): NPG on one (task, layout, seed) from simulator state. Outputs the policy
//! (safetensors) and the learning curve (JSON) as artifacts; the result carries the evaluation success that the
//! stage's 90% gate reads, the iterations and the core-seconds used.

use super::{JobCtx, JobInput, JobOutput};
use crate::error::JobError;
use cacti_core::params::TrainExpertParams;
use cacti_models::{IterStats, ModelError};
use cacti_sim::Task;

pub fn parse_task(name: &str) -> Result<Task, JobError> {
    Task::ALL
        .iter()
        .copied()
        .find(|t| t.name() == name)
        .ok_or_else(|| JobError::Fatal(format!("unknown task `{name}`")))
}

pub fn run(p: &TrainExpertParams, input: &JobInput, ctx: &JobCtx) -> Result<JobOutput, JobError> {
    let task = parse_task(&p.task)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(input.threads.max(1))
        .thread_name(|i| format!("expert-{i}"))
        .build()
        .map_err(|e| {
            JobError::Retryable(format!(
                "cannot start {} rollout threads: {e}",
                input.threads
            ))
        })?;
    // The most iterations the recipe may take, over all its attempts.
    let budget = (p.config.max_iterations.max(1) * (1 + p.config.restarts)) as f64;
    // Metrics are keyed by the point's index in the curve: a restart's cloned candidates share
    // an iteration count with the previous attempt's last iteration.
    let mut step = 0i64;
    let mut progress = |s: &IterStats| {
        let mut metrics = vec![("mean_return", step, s.mean_return)];
        if let Some(t) = s.train_success {
            metrics.push(("train_success", step, t));
        }
        if let Some(e) = s.eval_success {
            metrics.push(("eval_success", step, e));
        }
        step += 1;
        let msg = format!(
            "attempt {} iteration {} success {:.2}",
            s.attempt + 1,
            s.iteration,
            s.eval_success.or(s.train_success).unwrap_or(0.0)
        );
        ctx.report((s.iteration as f64 / budget).min(1.0), &msg, &metrics);
        !ctx.is_cancelled()
    };
    let r = pool
        .install(|| {
            cacti_models::train_expert(&p.config, task, p.layout_seed, p.seed, &mut progress)
        })
        .map_err(|e| match e {
            ModelError::Cancelled(_) => JobError::Cancelled,
            ModelError::Config(c) => JobError::Fatal(format!("expert recipe: {c:?}")),
            other => JobError::Retryable(other.to_string()),
        })?;
    let mut metrics = Vec::new();
    for (step, s) in r.curve.iter().enumerate() {
        let step = step as i64;
        metrics.push(("mean_return".to_string(), step, s.mean_return));
        if let Some(e) = s.eval_success {
            metrics.push(("eval_success".to_string(), step, e));
        }
    }
    let curve = serde_json::to_vec(&r.curve).map_err(|e| JobError::Fatal(e.to_string()))?;
    Ok(JobOutput {
        result: serde_json::json!({
            "task": p.task,
            "layout_seed": p.layout_seed,
            "seed": p.seed,
            "success": r.eval_success,
            "accepted": r.accepted,
            "iterations": r.iterations,
            "attempts": r.attempts,
            "core_seconds": r.core_seconds,
            "wall_seconds": r.wall_seconds,
            "threads": r.threads,
            "demo_success": r.demo_success,
        }),
        artifacts: vec![("policy".into(), r.weights), ("curve".into(), curve)],
        metrics,
    })
}
