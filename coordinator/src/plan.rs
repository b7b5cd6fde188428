//! The planner: turns a validated `CampaignSpec` into a DAG of jobs with deterministic ids.
//!
//! A job id is a hash of (kind, canonical parameters, ids of the jobs it depends on), so the same work planned twice,
//! by the same campaign or by a larger one that shares it, is the same job and is never redone.

use crate::spec::CampaignSpec;
use crate::stage::PlanCtx;
pub use crate::stage::augment::RENDER;
pub use crate::stage::collect::TRAIN_EXPERT;
use sha2::{Digest, Sha256};

/// A predicate on a finished job's result deciding whether its dependents may run.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Gate {
    /// Field of the result JSON (top-level number) that is compared.
    pub metric: String,
    /// Accepted iff `result[metric] >= min`.
    pub min: f64,
}

impl Gate {
    /// Evaluates the gate on a result; a missing or non-numeric metric is a rejection.
    pub fn accepts(&self, result: &serde_json::Value) -> bool {
        result
            .get(&self.metric)
            .and_then(|v| v.as_f64())
            .is_some_and(|v| v >= self.min)
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct PlannedJob {
    pub id: String,
    pub kind: String,
    /// Index into `Plan::stages`; earlier stages run first.
    pub stage: u16,
    pub params_json: String,
    /// Indices into `Plan::jobs`.
    pub deps: Vec<u32>,
    pub max_attempts: u32,
    pub gate: Option<Gate>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub campaign_id: String,
    pub name: String,
    pub stages: Vec<String>,
    pub jobs: Vec<PlannedJob>,
    pub artifact_store: Option<String>,
    pub backoff_initial_ms: u64,
    pub backoff_max_ms: u64,
}

/// Hex of the first 16 bytes of sha256 over the parts, each length-prefixed.
pub fn hash_id(parts: &[&[u8]]) -> String {
    let mut h = Sha256::new();
    for p in parts {
        h.update((p.len() as u64).to_le_bytes());
        h.update(p);
    }
    hex::encode(&h.finalize()[..16])
}

/// The id of a job: a hash of its kind, its canonical parameters and the ids of the jobs it depends on (in any order).
pub(crate) fn job_id(kind: &str, params_json: &str, dep_ids: &[&str]) -> String {
    let mut parts: Vec<&[u8]> = vec![kind.as_bytes(), params_json.as_bytes()];
    let mut deps = dep_ids.to_vec();
    deps.sort_unstable();
    parts.extend(deps.iter().map(|d| d.as_bytes()));
    hash_id(&parts)
}

/// Plans every job of a campaign: each stage in order (`crate::stage::plan`), into one DAG. The spec has been
/// validated, so every reference resolves.
pub fn plan(spec: &CampaignSpec, spec_text_normalized: &str) -> Plan {
    let f = &spec.file;
    let mut ctx = PlanCtx::new(f.retry.max_attempts);
    crate::stage::plan(f, &mut ctx);
    Plan {
        campaign_id: hash_id(&[b"campaign", spec_text_normalized.as_bytes()]),
        name: f.campaign.name.clone(),
        stages: ctx.stages,
        jobs: ctx.jobs,
        artifact_store: f.storage.as_ref().map(|s| s.artifacts.clone()),
        backoff_initial_ms: f.retry.backoff_initial_ms,
        backoff_max_ms: f.retry.backoff_max_ms,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn spec(text: &str) -> CampaignSpec {
        CampaignSpec::parse("t.toml", text).unwrap()
    }

    const TEXT: &str = r#"
[campaign]
name = "p"
[[bench.stages]]
name = "a"
count = 4
work = "noop"
[[bench.stages]]
name = "b"
count = 3
work = "noop"
depends_on = ["a"]
[[bench.stages]]
name = "c"
count = 2
work = "noop"
depends_on = ["b"]
deps = "all"
"#;

    #[test]
    fn shapes_and_determinism() {
        let p = plan(&spec(TEXT), "x");
        assert_eq!(p.jobs.len(), 9);
        assert_eq!(p.jobs[4].deps, vec![0]);
        assert_eq!(p.jobs[6].deps, vec![2]);
        assert_eq!(p.jobs[7].deps, vec![4, 5, 6]);
        let q = plan(&spec(TEXT), "x");
        assert_eq!(p, q);
        let ids: std::collections::HashSet<_> = p.jobs.iter().map(|j| &j.id).collect();
        assert_eq!(ids.len(), 9, "ids are distinct");
    }

    #[test]
    fn shared_prefix_shares_ids() {
        let small = plan(&spec(TEXT), "x");
        let bigger = TEXT.replace("count = 4", "count = 8");
        let big = plan(&spec(&bigger), "y");
        // the first 4 jobs of stage a are the same work
        assert_eq!(small.jobs[..4], big.jobs[..4]);
        assert_ne!(small.campaign_id, big.campaign_id);
    }

    /// A small campaign of every stage kind. Its job ids are pinned below: experts and shards from an earlier run on
    /// a database are reused by id, so no refactor of the planner or of the recipe may change them.
    const PINNED: &str = r#"
[campaign]
name = "pin"
[collect]
tasks = ["knob1_on", "light_on"]
train_layouts = 2
seeds = 1
preset = "fast"
[collect.npg]
trajectories = 20
[augment]
episodes = 3
episodes_per_shard = 2
[[bench.stages]]
name = "a"
count = 2
work = "sleep"
duration_ms = 5
[[bench.stages]]
name = "b"
count = 1
work = "busy"
duration_ms = 1
depends_on = ["a"]
deps = "all"
gate_min_score = 0.5
"#;

    /// Hash of every planned job's (id, kind, stage, params, deps, attempts, gate), in order.
    fn plan_digest(p: &Plan) -> String {
        let mut parts: Vec<Vec<u8>> = Vec::new();
        for j in &p.jobs {
            parts.push(
                format!(
                    "{}|{}|{}|{}|{:?}|{}|{:?}",
                    j.id, j.kind, j.stage, j.params_json, j.deps, j.max_attempts, j.gate
                )
                .into_bytes(),
            );
        }
        let refs: Vec<&[u8]> = parts.iter().map(|v| v.as_slice()).collect();
        hash_id(&refs)
    }

    #[test]
    fn pinned_job_ids_do_not_change() {
        let p = plan(&spec(PINNED), "pin");
        let kinds: Vec<&str> = p.jobs.iter().map(|j| j.kind.as_str()).collect();
        assert_eq!(p.stages, ["collect", "augment", "a", "b"]);
        assert_eq!(kinds.iter().filter(|k| **k == TRAIN_EXPERT).count(), 4);
        assert_eq!(kinds.iter().filter(|k| **k == RENDER).count(), 8);
        // the first expert (knob1_on, first training layout), its first shard, and the bench jobs
        assert_eq!(p.jobs[0].id, "72fdb7370208c39a72bdac7df8f29de7");
        assert_eq!(p.jobs[4].kind, RENDER);
        assert_eq!(p.jobs[4].id, "68956cac582fdce1bc9c658ce64e835f");
        assert_eq!(p.jobs[12].id, "bda81ba7061a3037865f583696abc16e");
        assert_eq!(p.jobs[14].id, "946a67c90fa6a4e81a6d990ace66fe9c");
        assert_eq!(plan_digest(&p), "48e925f943371cabe0ef871b73f8b421");
        // the reference preset's recipe is hashed into its experts' ids too
        let r = plan(&spec(&PINNED.replace("preset = \"fast\"", "")), "pin");
        assert_eq!(r.jobs[0].id, "092f175382d7c40d79be327a8c3b3417");
        // the campaign id hashes the parsed file's JSON: a stage section added later must not serialize when absent
        let c = crate::grpc::plan_campaign("pin.toml", PINNED).unwrap();
        assert_eq!(c.campaign_id, "aa60ebcb639fac8b4003877cbfeb7dc8");
        assert_eq!(plan_digest(&c), plan_digest(&p));
    }

    #[test]
    fn gate_accepts() {
        let g = Gate {
            metric: "score".into(),
            min: 0.5,
        };
        assert!(g.accepts(&json!({"score": 0.5})));
        assert!(!g.accepts(&json!({"score": 0.4})));
        assert!(!g.accepts(&json!({})));
    }
}
