//! Stage 5, Evaluate: the `[eval]` section (episodes per pair on training and held-out layouts, pairs per job,
//! seed), its validation, and its planning: for every `train_bc` policy, `eval` jobs over slices of its training
//! (task, layout) pairs and of the held-out pairs (the first `[collect] heldout_layouts` seeds of the held-out range,
//! which no earlier stage touches). Held-out episodes re-sample colour, lighting and texture, as in the paper.

use super::collect::{collect_tasks, expert_config};
use crate::compile::dag::PlanCtx;
use crate::compile::locate::{Seg, key_path as at};
use crate::compile::section::{CampaignFile, EvalSection, TrainLooks};
use cacti_core::catalog::{TRAIN_SEEDS, VALIDATION_SEEDS};
use cacti_core::params::{EvalParams, Input, Job, Pair, Split, TrainBcParams};

pub(crate) fn validate(e: &EvalSection, f: &CampaignFile) -> Result<(), (Vec<Seg>, String)> {
    if f.train.is_none() {
        return Err((
            at(&["eval"]),
            "evaluates the policies of [train]: add a [train] section".into(),
        ));
    }
    if e.episodes > 10_000 {
        return Err((at(&["eval", "episodes"]), "must be at most 10000".into()));
    }
    if e.held_out_episodes > 10_000 {
        return Err((
            at(&["eval", "held_out_episodes"]),
            "must be at most 10000".into(),
        ));
    }
    if e.episodes == 0 && e.held_out_episodes == 0 {
        return Err((
            at(&["eval", "episodes"]),
            "and held_out_episodes are both 0: nothing to evaluate".into(),
        ));
    }
    if e.pairs_per_job == 0 || e.pairs_per_job > 10_000 {
        return Err((
            at(&["eval", "pairs_per_job"]),
            "must be between 1 and 10000".into(),
        ));
    }
    let held_out = f.collect.as_ref().map(|c| c.heldout_layouts).unwrap_or(0);
    if e.held_out_episodes > 0 && held_out == 0 {
        return Err((
            at(&["eval", "held_out_episodes"]),
            "asks for held-out episodes but [collect] heldout_layouts is 0".into(),
        ));
    }
    if e.validation_layouts > 100_000 {
        return Err((
            at(&["eval", "validation_layouts"]),
            "must be at most 100000".into(),
        ));
    }
    if e.validation_layouts > 0 && e.held_out_episodes == 0 {
        return Err((
            at(&["eval", "validation_layouts"]),
            "validation layouts are evaluated with held_out_episodes episodes each, which is 0"
                .into(),
        ));
    }
    let train = f.collect.as_ref().map(|c| c.train_layouts).unwrap_or(0) as u64;
    let ranges = [
        ("training", TRAIN_SEEDS.start, train),
        (
            "validation",
            VALIDATION_SEEDS.start,
            e.validation_layouts as u64,
        ),
    ];
    let (start, n) = (e.held_out_start(), held_out as u64);
    if start.checked_add(n).is_none() {
        return Err((at(&["eval", "held_out_first_seed"]), "is too large".into()));
    }
    for (what, first, len) in ranges {
        if n > 0 && len > 0 && start < first + len && first < start + n {
            return Err((
                at(&["eval", "held_out_first_seed"]),
                format!(
                    "the held-out layouts (seeds {start}..{}) overlap the {what} layouts (seeds {first}..{})",
                    start + n,
                    first + len
                ),
            ));
        }
    }
    Ok(())
}

pub fn plan(e: &EvalSection, f: &CampaignFile, ctx: &mut PlanCtx) {
    let stage = ctx.begin_stage("eval");
    let policies: Vec<(u32, TrainBcParams)> = ctx
        .jobs_of::<TrainBcParams>()
        .map(|(i, p)| (i, p.clone()))
        .collect();
    plan_policies(e, f, ctx, stage, &policies);
}

/// The `eval` jobs of the given policies, into `stage`: read from each policy's own parameters (its variant,
/// layouts, encoder and shard set), so the controls the planner adds are evaluated like the campaign's variants.
pub fn plan_policies(
    e: &EvalSection,
    f: &CampaignFile,
    ctx: &mut PlanCtx,
    stage: u16,
    policies: &[(u32, TrainBcParams)],
) {
    let attempts = ctx.default_attempts;
    let (Some(c), Some(a)) = (&f.collect, &f.augment) else {
        return;
    };
    let Ok(tasks) = collect_tasks(c) else {
        return;
    };
    let Ok(cfg) = expert_config(c) else {
        return;
    };
    for (policy, p) in policies {
        let n = p.train_layouts as u64;
        let mut deps = vec![*policy];
        // a fine-tuned policy's encoder is its own training's `encoder` output, the start's no longer
        let encoder = p.tuned_encoder().or_else(|| p.encoder.clone());
        // the policy embeds the frames online: the jobs that produce its encoder's weights (its training, or the
        // exec job that writes its checkpoint)
        if let Some(enc) = p.encoder.as_ref().filter(|_| p.input != Input::FineTuned) {
            deps.extend(super::compress::weights_jobs(ctx, enc));
        }
        let splits = [
            (
                Split::Train,
                e.episodes,
                TRAIN_SEEDS.start,
                n,
                p.augmentation && e.train_looks != Some(TrainLooks::Canonical),
            ),
            (
                Split::HeldOut,
                e.held_out_episodes,
                e.held_out_start(),
                c.heldout_layouts as u64,
                true,
            ),
            (
                Split::Validation,
                e.held_out_episodes,
                VALIDATION_SEEDS.start,
                e.validation_layouts as u64,
                true,
            ),
        ];
        for (split, episodes, first_seed, layouts, randomize) in splits {
            if episodes == 0 || layouts == 0 {
                continue;
            }
            let pairs: Vec<Pair> = tasks
                .iter()
                .flat_map(|task| {
                    (0..layouts).map(move |i| Pair {
                        task: task.to_string(),
                        layout_seed: first_seed + i,
                    })
                })
                .collect();
            for (k, slice) in pairs.chunks(e.pairs_per_job as usize).enumerate() {
                let params = EvalParams {
                    variant: p.variant.clone(),
                    train_layouts: p.train_layouts,
                    split,
                    pairs: slice.to_vec(),
                    episodes: episodes as usize,
                    seed: e.seed,
                    encoder: encoder.clone(),
                    width: a.resolution,
                    height: a.resolution,
                    cameras: a.cameras as usize,
                    horizon: a.horizon as usize,
                    action_mode: cfg.action_mode,
                    randomize_visuals: randomize,
                    record: k == 0,
                    camera_jitter: a.camera_jitter || !randomize,
                };
                ctx.add(stage, Job::Eval(params), deps.clone(), attempts, None);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::compile::spec::CampaignSpec;
    use std::collections::BTreeMap;

    pub(crate) const FULL: &str = r#"
[campaign]
name = "full"
[collect]
tasks = ["sdoor_open", "knob1_on"]
train_layouts = 2
heldout_layouts = 1
preset = "fast"
[augment]
episodes = 2
episodes_per_shard = 1
resolution = 32
[compress]
[[compress.encoders]]
name = "in-domain"
arch = "small"
weights = "moco"
frames = 100
layouts = 1
[compress.encoders.moco]
epochs = 1
[[compress.encoders]]
name = "out-of-domain"
arch = "small"
weights = "photos"
[[compress.encoders]]
name = "random"
arch = "small"
weights = "random"
[train]
train_layouts = [1, 2]
[train.bc]
epochs = 3
[[train.variants]]
name = "state"
input = "state"
[[train.variants]]
name = "in-domain"
encoder = "in-domain"
[[train.variants]]
name = "out-of-domain"
encoder = "out-of-domain"
[[train.variants]]
name = "random"
encoder = "random"
[[train.variants]]
name = "no-augmentation"
encoder = "in-domain"
augmentation = false
[eval]
episodes = 2
held_out_episodes = 3
pairs_per_job = 2
"#;

    fn kinds(text: &str) -> (BTreeMap<String, usize>, crate::compile::plan::Plan) {
        let spec = CampaignSpec::parse("full.toml", text).unwrap();
        let plan = crate::compile::plan::plan(&spec, text);
        let mut k = BTreeMap::new();
        for j in &plan.jobs {
            *k.entry(j.kind.clone()).or_insert(0) += 1;
        }
        (k, plan)
    }

    #[test]
    fn canonical_train_looks_turn_off_random_looks_on_training_layouts_only() {
        let looks = |text: &str| -> Vec<(bool, bool)> {
            kinds(text)
                .1
                .jobs
                .iter()
                .filter(|j| j.kind == "eval")
                .map(|j| {
                    let p: serde_json::Value = serde_json::from_str(&j.params_json).unwrap();
                    (p["split"] == "train", p["randomize_visuals"] == true)
                })
                .collect()
        };
        let default = looks(FULL);
        assert!(default.iter().any(|&(train, random)| train && random));
        let canonical = looks(&FULL.replace("[eval]", "[eval]\ntrain_looks = \"canonical\""));
        assert!(canonical.iter().all(|&(train, random)| !train || !random));
        assert!(
            canonical.iter().any(|&(train, random)| !train && random),
            "held-out stays random"
        );
    }

    #[test]
    fn every_stage_and_variant_is_planned_and_shared() {
        let (k, plan) = kinds(FULL);
        assert_eq!(
            plan.stages,
            ["collect", "augment", "compress", "train", "eval", "probe"]
        );
        // one probe per encoder
        assert_eq!(k["probe"], 3);
        // 4 experts; 2 randomized + 2 plain shards each
        assert_eq!(k["train_expert"], 4);
        assert_eq!(k["render"], 16);
        assert_eq!(k["train_encoder"], 2);
        // in-domain on both shard sets, out-of-domain and random on the randomized ones
        assert_eq!(k["embed"], 8 + 8 + 8 + 8);
        // 5 variants x 2 sizes of the sweep
        assert_eq!(k["train_bc"], 10);
        // per policy: train pairs 2 tasks x N layouts in jobs of 2, held-out 2 tasks x 1 layout in one job
        assert_eq!(k["eval"], 5 * (1 + 2) + 5 * 2);
        let ids: std::collections::HashSet<_> = plan.jobs.iter().map(|j| &j.id).collect();
        assert_eq!(ids.len(), plan.jobs.len(), "ids are distinct");
        // MoCo reads the randomized shards of the first layout only (`layouts = 1`)
        let enc = plan
            .jobs
            .iter()
            .find(|j| j.kind == "train_encoder" && j.params_json.contains("shards"))
            .unwrap();
        assert_eq!(enc.deps.len(), 2 * 2);
        // the sweep's policies read nested subsets: N = 1 uses half of N = 2's shards
        let state: Vec<_> = plan
            .jobs
            .iter()
            .filter(|j| j.kind == "train_bc" && j.params_json.contains("\"state\""))
            .collect();
        assert_eq!(state.len(), 2);
        assert_eq!(state[0].deps.len() * 2, state[1].deps.len());
        assert!(state[0].deps.iter().all(|d| state[1].deps.contains(d)));
        // held-out pairs are drawn from the held-out seed range
        let held = plan
            .jobs
            .iter()
            .find(|j| j.kind == "eval" && j.params_json.contains("held_out"))
            .unwrap();
        let p: serde_json::Value = serde_json::from_str(&held.params_json).unwrap();
        assert!(
            p["pairs"][0]["layout_seed"].as_u64().unwrap()
                >= cacti_core::catalog::HELD_OUT_SEEDS.start
        );
        assert_eq!(p["randomize_visuals"], true);
    }

    #[test]
    fn a_larger_campaign_reuses_the_smaller_ones_jobs() {
        let small = FULL
            .replace("train_layouts = [1, 2]", "train_layouts = [1]")
            .replace("train_layouts = 2", "train_layouts = 1");
        let (_, a) = kinds(&small);
        let (_, b) = kinds(FULL);
        let big: std::collections::HashSet<_> = b.jobs.iter().map(|j| &j.id).collect();
        // the probes read the shards of the first layouts there are: those differ
        let mine: Vec<_> = a.jobs.iter().filter(|j| j.kind != "probe").collect();
        let shared = mine.iter().filter(|j| big.contains(&j.id)).count();
        // everything but the held-out eval jobs... and those are shared too: same policy, same pairs
        assert_eq!(
            shared,
            mine.len(),
            "every job of Sim-small is a job of Sim-big"
        );
    }

    #[test]
    fn a_variant_that_skips_shards_trains_on_the_others_and_one_that_skips_all_is_refused() {
        let text = FULL.replace(
            "name = \"state\"\ninput = \"state\"\n",
            "name = \"state\"\ninput = \"state\"\n[[train.variants]]\nname = \"state-late\"\ninput = \"state\"\nskip_shards = 1\n",
        );
        assert_ne!(text, FULL);
        let (_, plan) = kinds(&text);
        let params = |i: u32| -> serde_json::Value {
            serde_json::from_str(&plan.jobs[i as usize].params_json).unwrap()
        };
        let bc = |name: &str| {
            plan.jobs
                .iter()
                .find(|j| {
                    j.kind == "train_bc"
                        && serde_json::from_str::<serde_json::Value>(&j.params_json).unwrap()["variant"] == name
                })
                .unwrap()
        };
        let (all, late) = (bc("state"), bc("state-late"));
        assert!(all.deps.iter().any(|&d| params(d)["shard"] == 0));
        assert!(!late.deps.is_empty() && late.deps.iter().all(|&d| params(d)["shard"] == 1));
        assert_eq!(late.deps.len() * 2, all.deps.len());
        let e = CampaignSpec::parse(
            "c.toml",
            &text.replace("skip_shards = 1", "skip_shards = 2"),
        )
        .unwrap_err();
        assert_eq!(
            e.key.as_deref(),
            Some("train.variants[1].skip_shards"),
            "{e}"
        );
    }

    #[test]
    fn an_encoder_with_own_shards_trains_on_them_and_its_policies_on_the_others() {
        let text = FULL.replace("frames = 100\n", "frames = 100\nown_shards = 1\n");
        let (_, plan) = kinds(&text);
        let params = |i: u32| -> serde_json::Value {
            serde_json::from_str(&plan.jobs[i as usize].params_json).unwrap()
        };
        let enc = plan
            .jobs
            .iter()
            .find(|j| j.kind == "train_encoder" && j.params_json.contains("shards"))
            .unwrap();
        // the first layout's randomized shards, shard 0 of each of its 2 pairs
        assert_eq!(enc.deps.len(), 2);
        assert!(enc.deps.iter().all(|&d| params(d)["shard"] == 0));
        for j in plan
            .jobs
            .iter()
            .filter(|j| j.kind == "train_bc" && j.params_json.contains("\"name\":\"in-domain\""))
        {
            assert!(!j.deps.is_empty());
            assert!(
                j.deps.iter().all(|&d| params(d)["shard"] == 1),
                "a policy on the encoder reads none of its shards: {}",
                j.params_json
            );
        }
        // a policy on another encoder still reads every shard
        let random = plan
            .jobs
            .iter()
            .find(|j| j.kind == "train_bc" && j.params_json.contains("\"name\":\"random\""))
            .unwrap();
        assert!(random.deps.iter().any(|&d| params(d)["shard"] == 0));
        // and as many shards as pairs give leaves the policies none, which is refused
        for bad in ["own_shards = 2", "own_shards = 0"] {
            let text = FULL.replace("frames = 100\n", &format!("frames = 100\n{bad}\n"));
            let e = CampaignSpec::parse("full.toml", &text).unwrap_err();
            assert_eq!(
                e.key.as_deref(),
                Some("compress.encoders[0].own_shards"),
                "{e}"
            );
            assert!(e.to_string().contains("2 shards per (task, layout)"), "{e}");
        }
        let text = FULL.replace(
            "weights = \"photos\"",
            "weights = \"photos\"\nown_shards = 1",
        );
        let e = CampaignSpec::parse("full.toml", &text).unwrap_err();
        assert_eq!(
            e.key.as_deref(),
            Some("compress.encoders[1].own_shards"),
            "{e}"
        );
    }

    #[test]
    fn an_estimated_state_policy_reads_a_supervised_estimate_and_learns_where_its_dofs_are() {
        let supervised = FULL
            .replace(
                "weights = \"moco\"\nframes = 100\nlayouts = 1\n[compress.encoders.moco]\nepochs = 1",
                "weights = \"state\"\nframes = 100\nlayouts = 1\n[compress.encoders.moco]\nepochs = 1\nstate_targets = \"objects\"\nhead_output = true",
            )
            .replace(
                "name = \"no-augmentation\"\nencoder = \"in-domain\"",
                "name = \"estimated\"\ninput = \"estimated-state\"\nencoder = \"in-domain\"",
            );
        let (_, plan) = kinds(&supervised);
        let bc: Vec<serde_json::Value> = plan
            .jobs
            .iter()
            .filter(|j| j.kind == "train_bc")
            .map(|j| serde_json::from_str(&j.params_json).unwrap())
            .filter(|p: &serde_json::Value| p["variant"] == "estimated")
            .collect();
        assert_eq!(bc.len(), 2, "one per size of the sweep");
        assert!(
            bc.iter()
                .all(|p| p["input"] == "estimated-state" && p["dofs_at"] == 0),
            "{bc:?}"
        );
        let evals = plan
            .jobs
            .iter()
            .filter(|j| j.kind == "eval" && j.params_json.contains("\"variant\":\"estimated\""))
            .count();
        assert!(evals > 0);
        assert!(bc.iter().all(|p| p.get("estimate").is_none()), "{bc:?}");
        // the task's joint alone from the cameras, and smoothing along the episode: in the job's parameters; on
        // another input, refused naming the key
        for (line, param, key) in [
            (
                "estimate = \"target\"",
                "\"estimate\":\"target\"",
                "estimate",
            ),
            ("filter = \"ema\"", "\"filter\":\"ema\"", "filter"),
            ("filter = \"contact\"", "\"filter\":\"contact\"", "filter"),
            ("grasp = true", "\"grasp\":true", "grasp"),
        ] {
            let text = supervised.replace(
                "name = \"estimated\"\ninput = \"estimated-state\"\n",
                &format!("name = \"estimated\"\ninput = \"estimated-state\"\n{line}\n"),
            );
            assert_ne!(text, supervised);
            let (_, plan) = kinds(&text);
            assert!(
                plan.jobs
                    .iter()
                    .any(|j| j.kind == "train_bc" && j.params_json.contains(param)),
                "{param}"
            );
            let e = CampaignSpec::parse(
                "full.toml",
                &text.replace(
                    "name = \"state\"\ninput = \"state\"\n",
                    &format!("name = \"state\"\ninput = \"state\"\n{line}\n"),
                ),
            )
            .unwrap_err();
            assert_eq!(
                e.key.as_deref(),
                Some(format!("train.variants[0].{key}").as_str()),
                "{e}"
            );
        }
        let smooth = supervised.replace(
            "name = \"estimated\"\ninput = \"estimated-state\"\n",
            "name = \"estimated\"\ninput = \"estimated-state\"\nfilter = \"ema\"\n",
        );
        let e =
            CampaignSpec::parse("full.toml", &smooth.replace("\"ema\"", "\"kalman\"")).unwrap_err();
        assert!(
            e.to_string().contains("kalman")
                && e.to_string().contains("ema")
                && e.to_string().contains("contact"),
            "{e}"
        );
        // an encoder whose embedding is not a state estimate is refused, naming the variant's input
        let no_head = supervised.replace("head_output = true", "head_output = false");
        let photos = supervised.replace(
            "input = \"estimated-state\"\nencoder = \"in-domain\"",
            "input = \"estimated-state\"\nencoder = \"out-of-domain\"",
        );
        for text in [no_head, photos] {
            let e = CampaignSpec::parse("full.toml", &text).unwrap_err();
            assert_eq!(e.key.as_deref(), Some("train.variants[4].input"), "{e}");
            assert!(e.to_string().contains("head_output = true"), "{e}");
        }
    }

    #[test]
    fn malformed_sections_name_the_key() {
        let cases = [
            (
                "arch = \"small\"\nweights = \"moco\"",
                "arch = \"vgg\"\nweights = \"moco\"",
                "compress.encoders[0].arch",
            ),
            (
                "epochs = 1\n[[compress.encoders]]",
                "epochs = 1\nbogus = 2\n[[compress.encoders]]",
                "compress.encoders[0].moco.bogus",
            ),
            (
                "[train.bc]\nepochs = 3",
                "[train.bc]\nepochs = 0",
                "train.bc.epochs",
            ),
            (
                "encoder = \"random\"",
                "encoder = \"nope\"",
                "train.variants[3].encoder",
            ),
            (
                "train_layouts = [1, 2]",
                "train_layouts = [1, 7]",
                "train.train_layouts[1]",
            ),
            (
                "pairs_per_job = 2",
                "pairs_per_job = 0",
                "eval.pairs_per_job",
            ),
            (
                "held_out_episodes = 3",
                "held_out_episodes = 3\nwhat = 1",
                "what",
            ),
        ];
        for (from, to, key) in cases {
            assert!(FULL.contains(from), "{from}");
            let text = FULL.replacen(from, to, 1);
            let e = CampaignSpec::parse("full.toml", &text).unwrap_err();
            assert_eq!(e.key.as_deref(), Some(key), "{e}");
        }
    }

    #[test]
    fn validation_layouts_are_their_own_unseen_seeds_and_the_held_out_seeds_may_move_but_not_overlap()
     {
        use cacti_core::catalog::{HELD_OUT_SEEDS, TRAIN_SEEDS, VALIDATION_SEEDS};
        // the three ranges are disjoint
        assert!(
            TRAIN_SEEDS.end <= HELD_OUT_SEEDS.start && HELD_OUT_SEEDS.end <= VALIDATION_SEEDS.start
        );
        let text = FULL.replace("[eval]", "[eval]\nvalidation_layouts = 3");
        let (_, p) = kinds(&text);
        let seeds = |split: &str| -> Vec<u64> {
            p.jobs
                .iter()
                .filter(|j| j.kind == "eval")
                .map(|j| serde_json::from_str::<serde_json::Value>(&j.params_json).unwrap())
                .filter(|v| v["split"] == split)
                .flat_map(|v| {
                    v["pairs"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .map(|x| x["layout_seed"].as_u64().unwrap())
                        .collect::<Vec<_>>()
                })
                .collect()
        };
        let val = seeds("validation");
        assert!(
            !val.is_empty()
                && val
                    .iter()
                    .all(|s| VALIDATION_SEEDS.contains(s) && *s < VALIDATION_SEEDS.start + 3)
        );
        let held = seeds("held_out");
        assert!(!held.is_empty() && held.iter().all(|s| HELD_OUT_SEEDS.contains(s)));
        assert!(seeds("train").iter().all(|s| TRAIN_SEEDS.contains(s)));
        // without the key: no validation jobs, and the eval jobs are planned as before
        assert!(
            kinds(FULL)
                .1
                .jobs
                .iter()
                .all(|j| !j.params_json.contains("validation"))
        );
        // the held-out layouts may start elsewhere...
        let moved = FULL.replace("[eval]", "[eval]\nheld_out_first_seed = 5000000");
        let (_, p) = kinds(&moved);
        assert!(
            p.jobs
                .iter()
                .any(|j| j.kind == "eval" && j.params_json.contains("5000000"))
        );
        // ...but not on training or validation layouts
        for (first, what) in [("1", "training"), ("2000001", "validation")] {
            let bad = text.replace("[eval]", &format!("[eval]\nheld_out_first_seed = {first}"));
            let e = CampaignSpec::parse("c.toml", &bad).unwrap_err();
            assert_eq!(e.key.as_deref(), Some("eval.held_out_first_seed"), "{e}");
            assert!(e.message.contains(what), "{e}");
        }
    }
}
