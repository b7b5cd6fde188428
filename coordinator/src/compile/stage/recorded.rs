//! Stages 3 to 5 on recorded demonstrations (`[collect] demonstrations`): the `[compress]` and `[train]` sections
//! as they read on recorded data, their validation and their planning. There is no simulator: encoders train on
//! the imported frames (`moco`) or do not need them (`photos`, `pretrained`, `random`); `embed_demos` embeds each
//! import or augmentation job's demo files; each variant's policy trains on the training episodes and their
//! augmented copies; and an `eval_offline` job scores it on the held-out episodes. A blind control (task and
//! proprioception, no camera) is planned beside the camera variants, so the offline table has its floor.

use super::compress::{init_of, moco_config, needed, weights_jobs};
use super::exec::WorkingFiles;
use super::train::{BLIND_CONTROL, bc_config, variant_key};
use crate::compile::checks::valid_name;
use crate::compile::dag::PlanCtx;
use crate::compile::locate::{Seg, key_path as at};
use crate::compile::section::{
    CampaignFile, CompressSection, EncoderSection, TrainSection, Weights,
};
use cacti_core::params::{
    EmbedDemosParams, Episodes, Estimate, EvalOfflineParams, Filter, ImportDemosParams, Input, Job,
    Source, TrainBcParams, TrainEncoderParams,
};

type Refusal = (Vec<Seg>, String);

pub(crate) fn validate(f: &CampaignFile) -> Result<(), Refusal> {
    if let Some(c) = &f.compress {
        validate_compress(c, f)?;
    }
    if let Some(t) = &f.train {
        validate_train(t, f)?;
    }
    Ok(())
}

fn encoder_at(i: usize, key: &str) -> Vec<Seg> {
    vec![
        Seg::Key("compress".into()),
        Seg::Key("encoders".into()),
        Seg::Index(i),
        Seg::Key(key.into()),
    ]
}

fn validate_compress(c: &CompressSection, f: &CampaignFile) -> Result<(), Refusal> {
    super::exec::needs(c.cpus, c.memory_gb, c.gpus).map_err(|(k, m)| (at(&["compress", k]), m))?;
    super::compress::validate_storage(c)?;
    for (i, e) in c.encoders.iter().enumerate() {
        validate_encoder(f, c, i, e)?;
    }
    for (i, name) in c.demos_from.iter().enumerate() {
        let mut p = at(&["compress", "demos_from"]);
        p.push(Seg::Index(i));
        match f.exec.iter().find(|e| &e.name == name) {
            Some(e) if e.after.as_deref() == Some("collect") => {}
            Some(_) => {
                return Err((
                    p,
                    format!(
                        "[[exec]] `{name}` must run `after = \"collect\"`: it augments the imported episodes"
                    ),
                ));
            }
            None => {
                let known: Vec<&str> = f.exec.iter().map(|e| e.name.as_str()).collect();
                return Err((
                    p,
                    format!(
                        "`{name}` is not an [[exec]] stage of this file (its stages: {})",
                        if known.is_empty() {
                            "none".to_string()
                        } else {
                            known.join(", ")
                        }
                    ),
                ));
            }
        }
    }
    Ok(())
}

fn validate_encoder(
    f: &CampaignFile,
    c: &CompressSection,
    i: usize,
    e: &EncoderSection,
) -> Result<(), Refusal> {
    let p = |key: &str| encoder_at(i, key);
    if e.weights == Weights::State {
        return Err((
            p("weights"),
            "\"state\" regresses the simulator's state, which recorded demonstrations do not have: use \
             \"moco\" (in-domain, on the imported frames), \"photos\", \"pretrained\" or \"random\""
                .into(),
        ));
    }
    super::compress::validate_identity(f, c, i)?;
    for (set, key) in [
        (e.layouts.is_some(), "layouts"),
        (e.own_shards.is_some(), "own_shards"),
    ] {
        if set {
            return Err((
                p(key),
                format!(
                    "`{key}` reads simulated layouts and shards: recorded demonstrations have neither"
                ),
            ));
        }
    }
    if !e.trained() {
        if !e.moco.is_empty() {
            return Err((
                p("moco"),
                "is only read by trained encoders (weights = \"moco\" or \"photos\")".into(),
            ));
        }
        return Ok(());
    }
    if e.frames == 0 || e.frames > 10_000_000 {
        return Err((p("frames"), "must be between 1 and 10000000".into()));
    }
    let Some(res) = e.resolution else {
        return Err((
            p("resolution"),
            format!(
                "encoder `{}` is trained by the campaign: give the side of the dataset's frames (`resolution = 128`); \
                 it trains on crops of that side and `embed_demos` refuses frames of any other size",
                e.name
            ),
        ));
    };
    let min = e.arch().min_input() as u32;
    if !(min.max(32)..=1024).contains(&res) {
        return Err((
            p("resolution"),
            format!("must be between {} and 1024 for {}", min.max(32), e.arch),
        ));
    }
    moco_config(e, res).map_err(|(field, m)| {
        let mut path = p("moco");
        if let Some(fl) = field.filter(|fl| e.moco.contains_key(fl)) {
            path.push(Seg::Key(fl));
        }
        (path, m)
    })?;
    Ok(())
}

fn validate_train(t: &TrainSection, f: &CampaignFile) -> Result<(), Refusal> {
    super::exec::needs(t.cpus, t.memory_gb, t.gpus).map_err(|(k, m)| (at(&["train", k]), m))?;
    if f.collect.as_ref().is_some_and(|c| c.held_out_every() == 0) {
        return Err((
            at(&["collect", "held_out_every"]),
            "is 0: the policies of [train] are evaluated offline on held-out episodes, so hold some out".into(),
        ));
    }
    if t.train_layouts.is_some() {
        return Err((
            at(&["train", "train_layouts"]),
            "sweeps simulated training layouts: a recorded dataset has none".into(),
        ));
    }
    if t.variants.is_empty() {
        return Err((
            at(&["train", "variants"]),
            "lists no variant: add a [[train.variants]] table".into(),
        ));
    }
    let encoders: Vec<&str> = f
        .compress
        .as_ref()
        .map(|c| c.encoders.iter().map(|e| e.name.as_str()).collect())
        .unwrap_or_default();
    for (i, v) in t.variants.iter().enumerate() {
        let p = |key: &str| variant_key(i, key);
        if !valid_name(&v.name) || v.name == BLIND_CONTROL {
            return Err((
                p("name"),
                format!(
                    "must be 1 to 64 letters, digits, `-` or `_`, and not `{BLIND_CONTROL}` (the planner's control)"
                ),
            ));
        }
        if t.variants[..i].iter().any(|o| o.name == v.name) {
            return Err((p("name"), format!("`{}` names two variants", v.name)));
        }
        match (v.input, &v.encoder) {
            (Input::Embeddings, Some(e)) if encoders.contains(&e.as_str()) => {}
            (Input::Embeddings, Some(e)) => {
                return Err((
                    p("encoder"),
                    format!(
                        "`{e}` is not a [[compress.encoders]] name (known: {})",
                        encoders.join(", ")
                    ),
                ));
            }
            (Input::Embeddings, None) => {
                return Err((
                    p("encoder"),
                    "names no encoder: a camera variant reads one encoder's embeddings".into(),
                ));
            }
            (Input::FineTuned, _) => {
                return Err((
                    p("input"),
                    "`fine-tuned` (BC through the encoder) is built for the simulated campaigns' episode shards, not \
                     yet for recorded demonstrations: fine-tune the encoder by MoCo (`init`) and read its embeddings"
                        .into(),
                ));
            }
            (other, _) => {
                return Err((
                    p("input"),
                    format!(
                        "`{}` reads the simulator: on recorded demonstrations a variant reads the cameras' embeddings \
                         (the blind control, task and proprioception alone, is planned beside them)",
                        serde_json::to_value(other)
                            .ok()
                            .and_then(|v| v.as_str().map(String::from))
                            .unwrap_or_default()
                    ),
                ));
            }
        }
        for (set, key) in [
            (!v.augmentation, "augmentation"),
            (v.skip_shards > 0, "skip_shards"),
            (v.estimate != Estimate::All, "estimate"),
            (v.filter != Filter::None, "filter"),
            (v.grasp, "grasp"),
            (v.fine_tune.is_some(), "fine_tune"),
        ] {
            if set {
                return Err((
                    p(key),
                    format!(
                        "`{key}` is for simulated shards: on recorded data a variant trains on the training episodes \
                         and the copies [compress] demos_from makes of them"
                    ),
                ));
            }
        }
        if let Err((_, m)) = bc_config(t, v) {
            return Err((p("bc"), m));
        }
    }
    Ok(())
}

/// Plans stages 3 to 5 on recorded data, and first the `[[exec]]` stages `[compress] demos_from` names (their
/// copies are embedded) and those that write an encoder's weights (`exec:` checkpoints). Returns those stages'
/// names: the caller plans the other exec stages after.
pub fn plan(f: &CampaignFile, files: &WorkingFiles, ctx: &mut PlanCtx) -> Vec<String> {
    let Some(c) = &f.compress else {
        return Vec::new();
    };
    // (stage name, index in it, job) of every job whose outputs are demo files
    let mut sources: Vec<(String, u32, u32)> = ctx
        .jobs_of::<ImportDemosParams>()
        .map(|(j, _)| ("collect".to_string(), 0, j))
        .collect();
    for name in &c.demos_from {
        if let Some(e) = f.exec.iter().find(|e| &e.name == name) {
            super::exec::plan_one(e, files, ctx);
            let st = ctx.stages.len() - 1;
            let jobs: Vec<u32> = (0..ctx.jobs.len() as u32)
                .filter(|&j| ctx.jobs[j as usize].stage as usize == st)
                .collect();
            sources.extend(
                jobs.into_iter()
                    .enumerate()
                    .map(|(k, j)| (name.clone(), k as u32, j)),
            );
        }
    }
    let planned = super::compress::plan_weight_stages(f, files, c.demos_from.clone(), ctx);
    let stage = ctx.begin_stage("compress");
    let attempts = ctx.default_attempts;
    let needs = super::exec::needs(c.cpus, c.memory_gb, c.gpus).unwrap_or_default();
    let used = |name: &str| {
        f.train.as_ref().is_none_or(|t| {
            t.variants
                .iter()
                .any(|v| v.encoder.as_deref() == Some(name))
        })
    };
    // per encoder: (name, embed_demos jobs, whose held-out shards: the import's)
    let mut embedded: Vec<(String, Vec<u32>, Vec<u32>)> = Vec::new();
    for e in c.encoders.iter().filter(|e| needed(c, &e.name, &used)) {
        let res = e.resolution;
        let encoder_job = match (e.weights, res.map(|r| moco_config(e, r))) {
            (Weights::Moco | Weights::Photos, Some(Ok(moco))) => {
                let (source, mut deps): (Source, Vec<u32>) = if e.weights == Weights::Moco {
                    (Source::Shards, sources.iter().map(|s| s.2).collect())
                } else {
                    (Source::Photos, vec![])
                };
                let (init, init_jobs) = init_of(c, e, ctx);
                deps.extend(init_jobs);
                let params = TrainEncoderParams {
                    name: e.name.clone(),
                    arch: e.arch(),
                    source,
                    frames: e.frames as usize,
                    resolution: res.unwrap_or_default() as usize,
                    seed: e.seed,
                    moco,
                    init,
                };
                let ix = ctx.add(stage, Job::TrainEncoder(params), deps, attempts, None);
                ctx.set_needs(ix, needs);
                Some(ix)
            }
            _ => None,
        };
        // its training job, or the exec job that writes its checkpoint
        let producers = match encoder_job {
            Some(ix) => vec![ix],
            None => weights_jobs(ctx, &e.params()),
        };
        if !used(&e.name) {
            continue; // only the start of another's fine-tuning
        }
        let (mut all, mut held_out) = (Vec::new(), Vec::new());
        for (from, index, job) in &sources {
            let params = EmbedDemosParams {
                encoder: e.params(),
                from: from.clone(),
                index: *index,
                resolution: if e.trained() {
                    res.map(|r| r as usize)
                } else {
                    None
                },
                dtype: c.dtype,
                batch: c.batch as usize,
                zstd_level: c.zstd_level,
            };
            let mut deps = vec![*job];
            deps.extend(&producers);
            let ix = ctx.add(stage, Job::EmbedDemos(params), deps, attempts, None);
            all.push(ix);
            if from == "collect" {
                held_out.push(ix);
            }
        }
        embedded.push((e.name.clone(), all, held_out));
    }
    if let Some(t) = &f.train {
        plan_train(t, c, &embedded, ctx);
    }
    planned
}

/// One policy per variant and the blind control, each over its encoder's embedding shards; then one offline
/// evaluation of each on the import's held-out episodes.
fn plan_train(
    t: &TrainSection,
    c: &CompressSection,
    embedded: &[(String, Vec<u32>, Vec<u32>)],
    ctx: &mut PlanCtx,
) {
    let stage = ctx.begin_stage("train");
    let attempts = ctx.default_attempts;
    let needs = super::exec::needs(t.cpus, t.memory_gb, t.gpus).unwrap_or_default();
    let mut policies: Vec<(u32, String, String)> = Vec::new();
    for v in &t.variants {
        let (Ok(bc), Some(name)) = (bc_config(t, v), &v.encoder) else {
            continue;
        };
        let (Some(e), Some((_, deps, _))) = (
            c.encoders.iter().find(|e| &e.name == name),
            embedded.iter().find(|(n, ..)| n == name),
        ) else {
            continue;
        };
        let params = recorded_bc(&v.name, Input::Embeddings, Some(e), t, bc);
        let ix = ctx.add(stage, Job::TrainBc(params), deps.clone(), attempts, None);
        ctx.set_needs(ix, needs);
        policies.push((ix, v.name.clone(), name.clone()));
    }
    // the blind control: the first camera variant's shards, their embeddings unread
    if let Some((_, _, first)) = policies.first().cloned()
        && let (Some(v), Some((_, deps, _))) = (
            t.variants.first(),
            embedded.iter().find(|(n, ..)| *n == first),
        )
        && let Ok(bc) = bc_config(t, v)
    {
        let params = recorded_bc(BLIND_CONTROL, Input::Proprio, None, t, bc);
        let ix = ctx.add(stage, Job::TrainBc(params), deps.clone(), attempts, None);
        ctx.set_needs(ix, needs);
        policies.push((ix, BLIND_CONTROL.to_string(), first));
    }
    let stage = ctx.begin_stage("eval");
    for (policy, variant, encoder) in policies {
        let Some((_, _, held_out)) = embedded.iter().find(|(n, ..)| *n == encoder) else {
            continue;
        };
        let mut deps = vec![policy];
        deps.extend(held_out);
        let params = EvalOfflineParams { variant, encoder };
        ctx.add(stage, Job::EvalOffline(params), deps, attempts, None);
    }
}

fn recorded_bc(
    variant: &str,
    input: Input,
    e: Option<&EncoderSection>,
    t: &TrainSection,
    bc: cacti_core::learn::BcConfig,
) -> TrainBcParams {
    TrainBcParams {
        variant: variant.to_string(),
        train_layouts: 0,
        input,
        encoder: e.map(EncoderSection::params),
        augmentation: true,
        // recorded demonstrations are the operator's: every one is learnt from
        episodes: Episodes::All,
        seed: t.seed,
        bc,
        dofs_at: None,
        estimate: Estimate::All,
        filter: Filter::None,
        grasp: false,
        fine_tune: None,
        cameras: true,
    }
}

#[cfg(test)]
mod tests {
    use crate::compile::plan::plan_with_files;
    use crate::compile::spec::CampaignSpec;

    const TEXT: &str = r#"
[campaign]
name = "r"
[collect]
demonstrations = "/data/demos"
[collect.keys]
cameras = { left = "observation.images.cam_high" }
state = "observation.state"
action = "action"
[[exec]]
name = "aug"
after = "collect"
command = "true"
[compress]
demos_from = ["aug"]
[[compress.encoders]]
name = "photos"
arch = "small"
weights = "photos"
resolution = 64
[[compress.encoders]]
name = "random"
arch = "small"
weights = "random"
[[compress.encoders]]
name = "unused"
arch = "small"
weights = "random"
[train]
[[train.variants]]
name = "p"
encoder = "photos"
[[train.variants]]
name = "r"
encoder = "random"
"#;

    #[test]
    fn plans_embeddings_of_the_import_and_its_copies_then_policies_the_blind_control_and_offline_evals()
     {
        let p = plan_with_files("r.toml", TEXT, &Default::default()).unwrap();
        let kinds: Vec<(&str, &str)> = p
            .jobs
            .iter()
            .map(|j| (p.stages[j.stage as usize].as_str(), j.kind.as_str()))
            .collect();
        assert_eq!(
            kinds,
            [
                ("collect", "import_demos"),
                ("aug", "exec"),
                ("compress", "train_encoder"),
                ("compress", "embed_demos"),
                ("compress", "embed_demos"),
                ("compress", "embed_demos"),
                ("compress", "embed_demos"),
                ("train", "train_bc"),
                ("train", "train_bc"),
                ("train", "train_bc"),
                ("eval", "eval_offline"),
                ("eval", "eval_offline"),
                ("eval", "eval_offline"),
            ]
        );
        // the photos encoder's embeddings of the import (and its training job), then of the exec job's copies
        assert_eq!(p.jobs[3].deps, vec![0, 2]);
        assert_eq!(p.jobs[4].deps, vec![1, 2]);
        assert!(
            p.jobs[3].params_json.contains("\"resolution\":64"),
            "{}",
            p.jobs[3].params_json
        );
        assert!(
            !p.jobs[5].params_json.contains("resolution"),
            "{}",
            p.jobs[5].params_json
        );
        // policies over both embedding jobs of their encoder; the blind control on the first variant's
        assert_eq!(p.jobs[7].deps, vec![3, 4]);
        assert_eq!(p.jobs[8].deps, vec![5, 6]);
        assert!(
            p.jobs[9].params_json.contains("blind-control"),
            "{}",
            p.jobs[9].params_json
        );
        assert!(p.jobs[9].params_json.contains("\"input\":\"proprio\""));
        assert_eq!(p.jobs[9].deps, vec![3, 4]);
        assert!(p.jobs[7].params_json.contains("\"episodes\":\"all\""));
        // each offline evaluation: its policy and the import's held-out embeddings of its encoder
        assert_eq!(p.jobs[10].deps, vec![7, 3]);
        assert_eq!(p.jobs[11].deps, vec![8, 5]);
        assert_eq!(p.jobs[12].deps, vec![9, 3]);
        assert!(p.jobs[0].params_json.contains("\"held_out_every\":5"));
    }

    #[test]
    fn an_exec_stage_after_the_offline_evaluation_reads_its_jobs() {
        let text = format!(
            "{TEXT}[[exec]]\nname = \"post\"\nafter = \"eval\"\njobs = \"one\"\ncommand = \"true\"\n"
        );
        let p = plan_with_files("r.toml", &text, &Default::default()).unwrap();
        let last = p.jobs.last().unwrap();
        assert_eq!(last.kind, "exec");
        assert_eq!(last.deps, vec![10, 11, 12]);
        let bad = text.replace("after = \"eval\"", "after = \"probe\"");
        assert!(CampaignSpec::parse("r.toml", &bad).is_err());
    }

    #[test]
    fn what_recorded_data_cannot_have_is_refused_by_key() {
        for (from, to, key, says) in [
            (
                "weights = \"photos\"",
                "weights = \"state\"",
                "compress.encoders[0].weights",
                "simulator's state",
            ),
            (
                "resolution = 64\n",
                "",
                "compress.encoders[0].resolution",
                "side of the dataset's frames",
            ),
            (
                "demos_from = [\"aug\"]",
                "demos_from = [\"nope\"]",
                "compress.demos_from[0]",
                "not an [[exec]] stage",
            ),
            (
                "after = \"collect\"\n",
                "",
                "compress.demos_from[0]",
                "must run `after = \"collect\"`",
            ),
            (
                "action = \"action\"\n",
                "action = \"action\"\n[eval]\n",
                "eval",
                "evaluated offline",
            ),
            (
                "action = \"action\"\n",
                "action = \"action\"\n[augment]\n",
                "augment",
                "cannot be re-rendered",
            ),
            (
                "[collect.keys]",
                "held_out_every = 0\n[collect.keys]",
                "collect.held_out_every",
                "hold some out",
            ),
            (
                "encoder = \"random\"",
                "encoder = \"nope\"",
                "train.variants[1].encoder",
                "not a [[compress.encoders]]",
            ),
            (
                "encoder = \"random\"",
                "input = \"state\"",
                "train.variants[1].input",
                "reads the simulator",
            ),
            (
                "name = \"r\"\nencoder",
                "name = \"blind-control\"\nencoder",
                "train.variants[1].name",
                "control",
            ),
            (
                "[train]\n",
                "[train]\ntrain_layouts = [1]\n",
                "train.train_layouts",
                "a recorded dataset has none",
            ),
        ] {
            let t = TEXT.replacen(from, to, 1);
            assert_ne!(t, TEXT, "{from}");
            let e = CampaignSpec::parse("r.toml", &t).unwrap_err();
            assert_eq!(e.key.as_deref(), Some(key), "{from}: {e}");
            assert!(e.to_string().contains(says), "{says}: {e}");
        }
        let t = "[campaign]\nname = \"s\"\n[collect]\ntrain_layouts = 1\nheld_out_every = 3\n";
        let e = CampaignSpec::parse("r.toml", t).unwrap_err();
        assert_eq!(e.key.as_deref(), Some("collect.held_out_every"), "{e}");
    }
}

#[cfg(test)]
mod fine_tuning {
    use crate::compile::plan::plan_campaign;
    use crate::compile::spec::CampaignSpec;

    const TEXT: &str = r#"
[campaign]
name = "ft"
[collect]
demonstrations = "/data/demos"
[collect.keys]
cameras = { left = "observation.images.cam_high" }
state = "observation.state"
action = "action"
[compress]
[[compress.encoders]]
name = "photos"
arch = "small"
weights = "photos"
resolution = 64
[[compress.encoders]]
name = "tuned"
arch = "small"
weights = "moco"
resolution = 64
init = "photos"
[train]
[[train.variants]]
name = "t"
encoder = "tuned"
"#;

    #[test]
    fn a_fine_tuning_starts_from_an_earlier_encoder_trained_even_when_no_variant_reads_it() {
        let p = plan_campaign("ft.toml", TEXT).unwrap();
        let kinds: Vec<&str> = p.jobs.iter().map(|j| j.kind.as_str()).collect();
        assert_eq!(
            kinds,
            [
                "import_demos",
                "train_encoder",
                "train_encoder",
                "embed_demos",
                "train_bc",
                "train_bc",
                "eval_offline",
                "eval_offline"
            ]
        );
        // the photos encoder: no inputs; the tuned one: the import's frames and the photos encoder's checkpoint
        assert!(p.jobs[1].deps.is_empty());
        assert_eq!(p.jobs[2].deps, vec![0, 1]);
        assert!(
            p.jobs[2]
                .params_json
                .contains("\"init\":{\"arch\":\"small\",\"name\":\"photos\""),
            "{}",
            p.jobs[2].params_json
        );
        assert!(!p.jobs[1].params_json.contains("init"));
        assert_eq!(p.jobs[3].deps, vec![0, 2]);
    }

    #[test]
    fn a_fine_tuning_names_an_earlier_trained_encoder_of_its_architecture() {
        for (from, to, says) in [
            (
                "init = \"photos\"",
                "init = \"nope\"",
                "not an encoder listed before",
            ),
            (
                "name = \"photos\"\narch = \"small\"\nweights = \"photos\"",
                "name = \"photos\"\narch = \"small\"\nweights = \"random\"",
                "random weights",
            ),
            (
                "name = \"photos\"\narch = \"small\"",
                "name = \"photos\"\narch = \"resnet18\"",
                "keeps the architecture",
            ),
            (
                "weights = \"moco\"\nresolution = 64\ninit",
                "weights = \"random\"\ninit",
                "fine-tunes an encoder the campaign trains",
            ),
        ] {
            let t = TEXT.replacen(from, to, 1);
            assert_ne!(t, TEXT, "{from}");
            let e = CampaignSpec::parse("ft.toml", &t).unwrap_err();
            assert_eq!(
                e.key.as_deref(),
                Some("compress.encoders[1].init"),
                "{from}: {e}"
            );
            assert!(e.to_string().contains(says), "{says}: {e}");
        }
    }
}
