//! `eval_offline` (stage 5 on recorded data): a policy trained on recorded demonstrations, scored on the held-out
//! episodes (`held_out` shards of `embed_demos`) by its action error, per task. There is no simulator to roll it
//! out in, so this is offline evaluation: how close its actions are to the operator's on episodes it never saw
//! (mean squared error per action value, and r^2 against each task's own mean action), not a success rate.

use super::support::{JobPool, format_err, input, inputs_named, model_err, read};
use super::{JobCtx, JobInput, JobOutput};
use crate::error::JobError;
use cacti_core::formats::{self, Tensors};
use cacti_core::params::EvalOfflineParams;
use cacti_models::bcnet::{BcPolicy, Features};
use serde_json::json;

/// Rows per policy call.
const BATCH: usize = 512;

/// One task's sums over its held-out steps.
#[derive(Clone, Default)]
struct Score {
    episodes: usize,
    steps: usize,
    sse: f64,
    sum: Vec<f64>,
    sumsq: Vec<f64>,
}

impl Score {
    fn add(&mut self, truth: &[f32], pred: &[f32]) {
        if self.sum.is_empty() {
            self.sum = vec![0.0; truth.len()];
            self.sumsq = vec![0.0; truth.len()];
        }
        for (d, (&y, &q)) in truth.iter().zip(pred).enumerate() {
            let (y, q) = (y as f64, q as f64);
            self.sse += (y - q) * (y - q);
            self.sum[d] += y;
            self.sumsq[d] += y * y;
        }
        self.steps += 1;
    }

    fn merge(&mut self, o: &Score) {
        if self.sum.is_empty() {
            self.sum = vec![0.0; o.sum.len()];
            self.sumsq = vec![0.0; o.sum.len()];
        }
        self.episodes += o.episodes;
        self.steps += o.steps;
        self.sse += o.sse;
        for d in 0..o.sum.len() {
            self.sum[d] += o.sum[d];
            self.sumsq[d] += o.sumsq[d];
        }
    }

    /// (mse per action value, r^2 against the mean action of these steps)
    fn figures(&self) -> (f64, Option<f64>) {
        let n = self.steps.max(1) as f64;
        let mse = self.sse / (n * self.sum.len().max(1) as f64);
        let sst: f64 = self
            .sum
            .iter()
            .zip(&self.sumsq)
            .map(|(s, q)| q - s * s / n)
            .sum();
        (mse, (sst > 1e-12).then(|| 1.0 - self.sse / sst))
    }

    fn to_json(&self, task: &str) -> serde_json::Value {
        let (mse, r2) = self.figures();
        json!({"task": task, "episodes": self.episodes, "steps": self.steps, "mse": mse, "r2": r2})
    }
}

pub fn run(p: &EvalOfflineParams, input_: &JobInput, ctx: &JobCtx) -> Result<JobOutput, JobError> {
    let policy = BcPolicy::from_safetensors(&read(input(input_.inputs, "policy")?)?)
        .map_err(model_err("policy"))?;
    let features = Features::from_meta(policy.meta().get("features").map_or("", String::as_str))
        .map_err(model_err("policy"))?;
    let Features::Recorded { cameras, dim, .. } = features else {
        return Err(JobError::Fatal(format!(
            "policy `{}` was not trained on recorded demonstrations (its features: {}): roll it out with eval",
            p.variant,
            features.to_meta()
        )));
    };
    let files = inputs_named(input_.inputs, "held_out");
    if files.is_empty() {
        return Err(JobError::Fatal(format!(
            "eval_offline `{}`: no held-out episodes reached it (raise [collect] held_out_every's share, or give \
             each task more episodes)",
            p.variant
        )));
    }
    let pool = JobPool::new(input_, "eval")?;
    let mut tasks: Vec<String> = Vec::new();
    let mut scores: Vec<Score> = Vec::new();
    let (mut x, mut truth) = (Vec::new(), Vec::new());
    for (k, f) in files.iter().enumerate() {
        ctx.check()?;
        let bytes = read(f)?;
        let plain = formats::decompress(&bytes).map_err(format_err("held-out shard"))?;
        let t = Tensors::parse(&plain).map_err(format_err("held-out shard"))?;
        let names: Vec<String> =
            serde_json::from_str(t.metadata().get("tasks").map_or("[]", String::as_str))
                .map_err(|e| JobError::Fatal(format!("held-out shard metadata `tasks`: {e}")))?;
        if tasks.is_empty() {
            tasks = names;
            scores = vec![Score::default(); tasks.len()];
        } else if names != tasks {
            return Err(JobError::Fatal(format!(
                "held-out shards list different tasks: {names:?} and {tasks:?}"
            )));
        }
        let get = |name: &str| {
            t.f32(name)
                .map(|(_, v)| v)
                .map_err(format_err("held-out shard"))
        };
        let (states, actions, context) = (get("states")?, get("actions")?, get("context")?);
        let emb = if cameras * dim > 0 {
            get("embeddings")?
        } else {
            Vec::new()
        };
        let (_, episode) = t.u32("episode").map_err(format_err("held-out shard"))?;
        let (_, task) = t.u32("task").map_err(format_err("held-out shard"))?;
        let steps = episode.len();
        let (sd, ad, cd) = (
            states.len() / steps.max(1),
            actions.len() / steps.max(1),
            context.len() / task.len().max(1),
        );
        let consistent = steps > 0
            && states.len() == steps * sd
            && actions.len() == steps * ad
            && context.len() == task.len() * cd
            && (cameras * dim == 0 || emb.len() == steps * cameras * dim)
            && episode.iter().all(|&e| (e as usize) < task.len())
            && task.iter().all(|&t| (t as usize) < scores.len());
        if !consistent {
            return Err(JobError::Fatal(format!(
                "held-out shard {}: {steps} steps, {} states, {} actions, {} embedding values, {} episodes' context \
                 and tasks of a {}-task list do not fit together",
                f.path.display(),
                states.len(),
                actions.len(),
                emb.len(),
                task.len(),
                scores.len()
            )));
        }
        if ad != policy.act_dim() {
            return Err(JobError::Fatal(format!(
                "held-out episodes have {ad} action values, policy `{}` gives {}",
                p.variant,
                policy.act_dim()
            )));
        }
        for &t in &task {
            scores[t as usize].episodes += 1;
        }
        for start in (0..steps).step_by(BATCH) {
            let end = (start + BATCH).min(steps);
            x.clear();
            truth.clear();
            for i in start..end {
                let e = episode[i] as usize;
                let em =
                    (cameras * dim > 0).then(|| &emb[i * cameras * dim..(i + 1) * cameras * dim]);
                features
                    .push_row(
                        em,
                        &states[i * sd..(i + 1) * sd],
                        &context[e * cd..(e + 1) * cd],
                        &mut x,
                    )
                    .map_err(model_err("features"))?;
                truth.push(i);
            }
            let pred = pool
                .install(|| policy.act(&x, end - start))
                .map_err(model_err("policy"))?;
            for (r, &i) in truth.iter().enumerate() {
                let t = task[episode[i] as usize] as usize;
                scores[t].add(&actions[i * ad..(i + 1) * ad], &pred[r * ad..(r + 1) * ad]);
            }
        }
        ctx.report(
            (k + 1) as f64 / files.len() as f64,
            "scoring held-out episodes",
            &[],
        );
    }
    let mut all = Score::default();
    let per_task: Vec<serde_json::Value> = tasks
        .iter()
        .zip(&scores)
        .filter(|(_, s)| s.steps > 0)
        .map(|(name, s)| {
            all.merge(s);
            s.to_json(name)
        })
        .collect();
    let (mse, r2) = all.figures();
    let mut metrics = vec![("offline_action_mse".to_string(), 0, mse)];
    metrics.extend(r2.map(|r| ("offline_action_r2".to_string(), 0, r)));
    Ok(JobOutput {
        result: json!({
            "variant": p.variant, "encoder": p.encoder, "evaluation": "offline",
            "features": features, "episodes": all.episodes, "steps": all.steps,
            "mse": mse, "r2": r2, "per_task": per_task,
        }),
        artifacts: vec![],
        metrics,
    })
}

#[cfg(test)]
mod tests {
    use super::Score;

    #[test]
    fn exact_actions_score_r2_one_and_the_mean_action_scores_zero() {
        let truth = [[0.0f32, 1.0], [1.0, 3.0], [2.0, 5.0]];
        let (mut exact, mut mean) = (Score::default(), Score::default());
        for y in &truth {
            exact.add(y, y);
            mean.add(y, &[1.0, 3.0]);
        }
        assert_eq!(exact.figures(), (0.0, Some(1.0)));
        let (mse, r2) = mean.figures();
        assert!((mse - 10.0 / 6.0).abs() < 1e-12, "{mse}");
        assert!(r2.unwrap().abs() < 1e-12);
        let mut all = Score::default();
        all.merge(&exact);
        all.merge(&mean);
        assert_eq!(all.steps, 6);
    }
}
