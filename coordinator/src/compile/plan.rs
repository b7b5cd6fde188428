//! The planner: turns a validated `CampaignSpec` into a DAG of jobs with deterministic ids, each stage in order
//! (`stage::*::plan`) into one `dag::PlanCtx`.

use super::dag::PlanCtx;
pub use super::dag::{Gate, Plan, PlannedJob, hash_id};
use super::section::CampaignFile;
use super::spec::{CampaignSpec, SpecError, WorkingFiles};
use super::stage;

/// Plans every job of a campaign: each stage in order, into one DAG. The spec has been
/// validated, so every reference resolves.
pub fn plan(spec: &CampaignSpec, spec_text_normalized: &str) -> Plan {
    let f = &spec.file;
    let mut ctx = PlanCtx::new(f.retry.max_attempts);
    let planned = if f.recorded() {
        if let Some(c) = &f.collect {
            stage::collect::plan(c, f, &mut ctx);
        }
        let planned = stage::recorded::plan(f, &spec.files, &mut ctx);
        if let Some(b) = &f.bench {
            stage::bench::plan(b, f, &mut ctx);
        }
        planned
    } else {
        plan_stages(f, &spec.files, &mut ctx)
    };
    stage::exec::plan(f, &spec.files, &planned, &mut ctx);
    // the working files' hashes are part of the campaign: a changed script is another campaign (a campaign without
    // files hashes as it always did)
    let file_hashes: Vec<String> = spec
        .files
        .values()
        .map(|r| format!("{}={}", r.path, r.sha256))
        .collect();
    let mut parts: Vec<&[u8]> = vec![b"campaign", spec_text_normalized.as_bytes()];
    parts.extend(file_hashes.iter().map(|s| s.as_bytes()));
    Plan {
        campaign_id: hash_id(&parts),
        name: f.campaign.name.clone(),
        stages: ctx.stages,
        jobs: ctx.jobs,
        artifact_store: f.storage.as_ref().map(|s| s.artifacts.clone()),
        backoff_initial_ms: f.retry.backoff_initial_ms,
        backoff_max_ms: f.retry.backoff_max_ms,
    }
}

/// Parses, validates and plans a campaign text. The campaign id hashes the parsed file's JSON, so comments and
/// formatting do not change it.
pub fn plan_campaign(file: &str, text: &str) -> Result<Plan, SpecError> {
    plan_with_files(file, text, &WorkingFiles::new())
}

/// [`plan_campaign`] for a campaign sent with the working files its `[[exec]]` stages name.
pub fn plan_with_files(file: &str, text: &str, files: &WorkingFiles) -> Result<Plan, SpecError> {
    let spec = CampaignSpec::parse_with(file, text, files)?;
    // plain data with string keys: serializing it cannot fail
    let normalized = serde_json::to_string(&spec.file).expect("a campaign file serializes");
    Ok(plan(&spec, &normalized))
}

/// The built-in stages' planning, in stage order (the `[[exec]]` stages come after them, but those that write an
/// encoder's weights, planned before compress). Returns the names of the exec stages it planned. The file has been
/// validated, so every reference resolves.
fn plan_stages(f: &CampaignFile, files: &WorkingFiles, ctx: &mut PlanCtx) -> Vec<String> {
    if let Some(c) = &f.collect {
        stage::collect::plan(c, f, ctx);
    }
    if let Some(a) = &f.augment {
        stage::augment::plan(a, f, ctx);
    }
    let planned = stage::compress::plan_weight_stages(f, files, Vec::new(), ctx);
    if let Some(c) = &f.compress {
        stage::compress::plan(c, f, ctx);
    }
    if let Some(t) = &f.train {
        stage::train::plan(t, f, ctx);
    }
    if let Some(e) = &f.eval {
        stage::eval::plan(e, f, ctx);
    }
    if let Some(b) = &f.bench {
        stage::bench::plan(b, f, ctx);
    }
    if let Some(t) = &f.train {
        stage::train::plan_controls(t, f.eval.as_ref(), f, ctx);
    }
    if let Some(c) = &f.compress {
        stage::compress::plan_probes(c, f, ctx);
    }
    planned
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
# the jittered cameras of every look, as all shards had before the knob (absent from the params, as then)
camera_jitter = true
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
        assert_eq!(kinds.iter().filter(|k| **k == "train_expert").count(), 4);
        assert_eq!(kinds.iter().filter(|k| **k == "render").count(), 8);
        // the first expert (knob1_on, first training layout), its first shard, and the bench jobs
        assert_eq!(p.jobs[0].id, "72fdb7370208c39a72bdac7df8f29de7");
        assert_eq!(p.jobs[4].kind, "render");
        assert_eq!(p.jobs[4].id, "68956cac582fdce1bc9c658ce64e835f");
        assert_eq!(p.jobs[12].id, "bda81ba7061a3037865f583696abc16e");
        assert_eq!(p.jobs[14].id, "946a67c90fa6a4e81a6d990ace66fe9c");
        assert_eq!(plan_digest(&p), "48e925f943371cabe0ef871b73f8b421");
        // the reference preset's recipe is hashed into its experts' ids too
        let r = plan(&spec(&PINNED.replace("preset = \"fast\"", "")), "pin");
        assert_eq!(r.jobs[0].id, "092f175382d7c40d79be327a8c3b3417");
        // the campaign id hashes the parsed file's JSON: a stage section added later must not serialize when absent
        let c = plan_campaign("pin.toml", PINNED).unwrap();
        // (the file says `camera_jitter = true` since that knob came: its text, and so its id, changed then)
        assert_eq!(c.campaign_id, "10489f4c6246b5bde430bd57b1a3a808");
        assert_eq!(plan_digest(&c), plan_digest(&p));
    }

    /// Every stage and most of their options (look pairs and per-step looks, the nominal expert view, MoCo on
    /// shards and on photos, random, pretrained and supervised encoders with cross-fitting, every input kind, the
    /// estimated state's filters, grasp cues and target-only estimate, skipped shards, canonical training looks):
    /// its plan is pinned so that the typed job parameters serialize exactly as the JSON they replaced.
    const PINNED_ALL: &str = r#"
[campaign]
name = "pin-all"
[collect]
tasks = ["sdoor_open", "micro_open"]
train_layouts = 2
heldout_layouts = 2
preset = "fast"
[augment]
episodes = 4
episodes_per_shard = 2
resolution = 64
cameras = 3
look_pairs = 3
look_change = "step"
expert_view = "nominal"
camera_jitter = true
[compress]
dtype = "f16"
zstd_level = 0
[[compress.encoders]]
name = "in-domain"
arch = "small"
weights = "moco"
frames = 300
[compress.encoders.moco]
epochs = 2
[[compress.encoders]]
name = "out-of-domain"
arch = "small"
weights = "photos"
frames = 300
[[compress.encoders]]
name = "random"
arch = "resnet18"
weights = "random"
seed = 7
[[compress.encoders]]
name = "given"
arch = "resnet18"
weights = "pretrained"
pretrained = "file:///tmp/w.safetensors"
[[compress.encoders]]
name = "sup"
arch = "small"
weights = "state"
frames = 300
own_shards = 1
[compress.encoders.moco]
state_targets = "visible"
head_output = true
[train]
train_layouts = [1, 2]
episodes = "all"
seed = 3
[train.bc]
epochs = 2
[[train.variants]]
name = "state"
input = "state"
[[train.variants]]
name = "blind"
input = "proprio"
[[train.variants]]
name = "visible"
input = "visible-state"
augmentation = false
[[train.variants]]
name = "goals"
input = "visible-goals"
[[train.variants]]
name = "in-domain"
encoder = "in-domain"
[[train.variants]]
name = "plain"
encoder = "in-domain"
augmentation = false
[[train.variants]]
name = "ood"
encoder = "out-of-domain"
[[train.variants]]
name = "random"
encoder = "random"
[[train.variants]]
name = "given"
encoder = "given"
[train.variants.bc]
lr = 0.002
[[train.variants]]
name = "est"
input = "estimated-state"
encoder = "sup"
[[train.variants]]
name = "est-contact-grasp"
input = "estimated-state"
encoder = "sup"
filter = "contact"
grasp = true
[[train.variants]]
name = "est-target-ema"
input = "estimated-state"
encoder = "sup"
filter = "ema"
estimate = "target"
skip_shards = 1
[eval]
episodes = 2
held_out_episodes = 3
pairs_per_job = 3
train_looks = "canonical"
"#;

    #[test]
    fn pinned_job_ids_of_every_stage_do_not_change() {
        let mut p = plan(&spec(PINNED_ALL), "pin-all");
        // the controls and the probes came later, in their own stages at the end: the jobs before them are pinned
        let later: Vec<u16> = ["controls", "probe"]
            .iter()
            .map(|s| p.stages.iter().position(|x| x == s).unwrap() as u16)
            .collect();
        let probes = p.jobs.iter().filter(|j| j.kind == "probe").count();
        assert_eq!(probes, 5, "one probe per encoder");
        // three estimators at two sizes, each with its no-cameras control (the campaign has a blind variant)
        let controls = p
            .jobs
            .iter()
            .filter(|j| j.stage == later[0] && j.kind == "train_bc")
            .count();
        assert_eq!(controls, 3 * 2);
        assert_eq!(
            p.stages.split_off(p.stages.len() - 2),
            ["controls", "probe"]
        );
        p.jobs.retain(|j| !later.contains(&j.stage));
        let mut count = std::collections::BTreeMap::new();
        for j in &p.jobs {
            *count.entry(j.kind.as_str()).or_insert(0) += 1;
        }
        let want = [
            ("embed", 48),
            ("eval", 84),
            ("render", 16),
            ("train_bc", 24),
            ("train_encoder", 3),
            ("train_expert", 4),
        ];
        assert_eq!(count, want.into_iter().collect());
        assert_eq!(
            p.stages,
            ["collect", "augment", "compress", "train", "eval"]
        );
        // computed with the JSON-building planner before the typed parameters replaced it
        assert_eq!(plan_digest(&p), "ef5607f9f454f7afb88fbd8bd74555d8");
    }

    #[test]
    fn built_in_stages_needs_place_their_jobs_without_changing_any_id() {
        let with = PINNED_ALL
            .replace("[compress]\n", "[compress]\ngpus = 1\nmemory_gb = 8\n")
            .replace("[train]\n", "[train]\ncpus = 2\n");
        assert_ne!(with, PINNED_ALL);
        let (a, b) = (plan(&spec(PINNED_ALL), "x"), plan(&spec(&with), "x"));
        assert_eq!(
            plan_digest(&a),
            plan_digest(&b),
            "needs are not in any job id"
        );
        for j in &b.jobs {
            let want = match j.kind.as_str() {
                "train_encoder" => cacti_core::Resources {
                    cpus: 0,
                    memory_mb: 8192,
                    gpus: 1,
                },
                "train_bc" => cacti_core::Resources {
                    cpus: 2,
                    memory_mb: 0,
                    gpus: 0,
                },
                _ => cacti_core::Resources::NONE,
            };
            assert_eq!(j.needs, want, "{} {}", j.kind, j.id);
        }
        let bad = PINNED_ALL.replace("[train]\n", "[train]\ngpus = 99\n");
        let e = CampaignSpec::parse("x.toml", &bad).unwrap_err();
        assert_eq!(e.key.as_deref(), Some("train.gpus"), "{e}");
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
