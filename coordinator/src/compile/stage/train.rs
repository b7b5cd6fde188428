//! Stage 4, Train: the `[train]` section (variants, the BC network and optimizer, the scaling sweep), its
//! validation, and its planning: one `train_bc` job per (variant, number of training layouts), fed by the
//! embedding shards of its encoder (or, for the state-based reference, the episode shards) of the first N layouts.

use super::compress::{embeds, moco_config, renders, shard_of, train_layouts_of};
use crate::compile::checks::{valid_name, with_overrides};
use crate::compile::dag::PlanCtx;
use crate::compile::locate::{Seg, key_path as at};
use crate::compile::section::{
    CampaignFile, EncoderSection, EvalSection, TrainSection, VariantSection, Weights,
};
use cacti_core::params::{Estimate, Filter, Input, Job, TrainBcParams};

/// The BC hyperparameters of a variant: defaults, the section's overrides, the variant's.
pub fn bc_config(
    t: &TrainSection,
    v: &VariantSection,
) -> Result<cacti_core::learn::BcConfig, (Vec<String>, String)> {
    let base = cacti_core::learn::BcConfig::default();
    let cfg = with_overrides(&base, &t.bc)
        .map_err(|(f, m)| (vec!["bc".to_string()].into_iter().chain(f).collect(), m))?;
    let cfg = with_overrides(&cfg, &v.bc).map_err(|(f, m)| {
        (
            vec!["variant-bc".to_string()]
                .into_iter()
                .chain(f)
                .collect(),
            m,
        )
    })?;
    cfg.validate()
        .map_err(|(f, m)| (vec!["bc".to_string(), f], m))?;
    Ok(cfg)
}

/// The key path of a field of the `i`-th `[[train.variants]]` table.
pub(crate) fn variant_key(i: usize, key: &str) -> Vec<Seg> {
    vec![
        Seg::Key("train".into()),
        Seg::Key("variants".into()),
        Seg::Index(i),
        Seg::Key(key.into()),
    ]
}

pub(crate) fn validate(t: &TrainSection, f: &CampaignFile) -> Result<(), (Vec<Seg>, String)> {
    super::exec::needs(t.cpus, t.memory_gb, t.gpus).map_err(|(k, m)| (at(&["train", k]), m))?;
    let Some(c) = &f.collect else {
        return Err((
            at(&["train"]),
            "trains on the campaign's experts' data: add [collect] and [augment]".into(),
        ));
    };
    if f.augment.is_none() {
        return Err((
            at(&["train"]),
            "trains on rendered shards: add an [augment] section".into(),
        ));
    }
    if let Some(sizes) = &t.train_layouts {
        if sizes.is_empty() {
            return Err((
                at(&["train", "train_layouts"]),
                "lists no size (leave it out for all layouts)".into(),
            ));
        }
        for (i, &n) in sizes.iter().enumerate() {
            if n == 0 || n > c.train_layouts {
                let mut p = at(&["train", "train_layouts"]);
                p.push(Seg::Index(i));
                return Err((
                    p,
                    format!(
                        "must be between 1 and [collect] train_layouts ({})",
                        c.train_layouts
                    ),
                ));
            }
        }
    }
    if t.variants.is_empty() {
        return Err((
            at(&["train", "variants"]),
            "lists no variant: add a [[train.variants]] table".into(),
        ));
    }
    let sections = f
        .compress
        .as_ref()
        .map(|c| c.encoders.as_slice())
        .unwrap_or_default();
    let encoders: Vec<&str> = sections.iter().map(|e| e.name.as_str()).collect();
    for (i, v) in t.variants.iter().enumerate() {
        let p = |key: &str| variant_key(i, key);
        if !valid_name(&v.name) {
            return Err((
                p("name"),
                "must be 1 to 64 letters, digits, `-` or `_`".into(),
            ));
        }
        if v.name.ends_with(NO_CAMERAS) || v.name == BLIND_CONTROL {
            return Err((
                p("name"),
                format!(
                    "`{BLIND_CONTROL}` and names ending in `{NO_CAMERAS}` are the controls the planner adds beside \
                     every estimated-state variant: choose another name"
                ),
            ));
        }
        // fields that read the cameras' estimate: `estimated-state` alone has one
        for (set, key, what) in [
            (
                v.estimate != Estimate::All,
                "estimate",
                "which DoFs come from the cameras",
            ),
            (v.grasp, "grasp", "it calibrates the cameras' estimate"),
            (
                v.filter != Filter::None,
                "filter",
                "it smooths the cameras' estimate",
            ),
        ] {
            if set && v.input != Input::EstimatedState {
                return Err((
                    p(key),
                    format!("applies to `input = \"estimated-state\"` alone ({what})"),
                ));
            }
        }
        if v.fine_tune.is_some() && v.input != Input::FineTuned {
            return Err((
                p("fine_tune"),
                "applies to `input = \"fine-tuned\"` alone (how the encoder trains through the BC loss)".into(),
            ));
        }
        if v.input == Input::FineTuned {
            validate_fine_tune(v, sections, frames_of(f)).map_err(|(k, m)| (p(k), m))?;
        }
        if let Some(a) = &f.augment {
            let shards = a.episodes.div_ceil(a.episodes_per_shard.max(1));
            if v.skip_shards >= shards {
                return Err((
                    p("skip_shards"),
                    format!(
                        "leaves no shard: each (task, layout) has {shards} ([augment] episodes / episodes_per_shard)"
                    ),
                ));
            }
        }
        if t.variants[..i].iter().any(|o| o.name == v.name) {
            return Err((p("name"), format!("`{}` names two variants", v.name)));
        }
        match (v.input, &v.encoder) {
            (Input::State, Some(_)) => {
                return Err((
                    p("encoder"),
                    "a state-based variant reads no encoder".into(),
                ));
            }
            (Input::Proprio | Input::VisibleState | Input::VisibleGoals, Some(_)) => {
                return Err((
                    p("encoder"),
                    format!(
                        "a variant with input = \"{}\" reads no encoder",
                        v.input.name()
                    ),
                ));
            }
            (Input::Embeddings | Input::EstimatedState | Input::FineTuned, None) => {
                return Err((
                    p("encoder"),
                    "names no encoder: one of [[compress.encoders]] (or input = \"state\")".into(),
                ));
            }
            (Input::Embeddings | Input::EstimatedState | Input::FineTuned, Some(e))
                if !encoders.contains(&e.as_str()) =>
            {
                let known = if encoders.is_empty() {
                    "none: add a [compress] section".to_string()
                } else {
                    encoders.join(", ")
                };
                return Err((
                    p("encoder"),
                    format!("unknown encoder `{e}` (known: {known})"),
                ));
            }
            (Input::EstimatedState, Some(e)) => {
                let estimates = sections
                    .iter()
                    .find(|s| &s.name == e)
                    .and_then(|e| estimated_dofs_at(e, frames_of(f)))
                    .is_some();
                if !estimates {
                    return Err((
                        p("input"),
                        format!(
                            "\"estimated-state\" rebuilds the state from an encoder's estimate of the object DoFs: \
                             encoder `{e}` must be supervised (weights = \"state\") with head_output = true"
                        ),
                    ));
                }
            }
            _ => {}
        }
        if let Err((path, m)) = bc_config(t, v) {
            let (head, rest) = path
                .split_first()
                .map(|(h, r)| (h.as_str(), r))
                .unwrap_or(("bc", &[]));
            let mut loc = if head == "variant-bc" {
                p("bc")
            } else {
                at(&["train", "bc"])
            };
            if let Some(field) = rest.first() {
                let table = if head == "variant-bc" { &v.bc } else { &t.bc };
                if table.contains_key(field) {
                    loc.push(Seg::Key(field.clone()));
                }
            }
            return Err((loc, m));
        }
    }
    Ok(())
}

pub fn plan(t: &TrainSection, f: &CampaignFile, ctx: &mut PlanCtx) {
    let stage = ctx.begin_stage("train");
    let attempts = ctx.default_attempts;
    let encoders = f
        .compress
        .as_ref()
        .map(|c| c.encoders.clone())
        .unwrap_or_default();
    for n in t.layouts(train_layouts_of(f)) {
        for v in &t.variants {
            let Ok(bc) = bc_config(t, v) else { continue };
            let section = v
                .encoder
                .as_ref()
                .and_then(|name| encoders.iter().find(|e| &e.name == name));
            let (encoder, mut deps, dofs_at) = if v.input == Input::FineTuned {
                let Some(e) = section else { continue };
                // the episode shards' frames, and the start's checkpoint where the campaign trains it
                let mut deps = renders(ctx, f, v.augmentation, n as u64);
                let start = e.params();
                deps.extend(super::compress::weights_jobs(ctx, &start));
                (Some(start), deps, None)
            } else if v.input.reads_embeddings() {
                let Some(e) = section else { continue };
                let mut deps = embeds(ctx, &e.name, v.augmentation, n as u64);
                if let Some(own) = e.own_shards {
                    deps.retain(|&j| shard_of(ctx, j) >= own as u64);
                }
                let dofs_at = (v.input == Input::EstimatedState)
                    .then(|| estimated_dofs_at(e, frames_of(f)))
                    .flatten();
                (Some(e.params()), deps, dofs_at)
            } else {
                (None, renders(ctx, f, v.augmentation, n as u64), None)
            };
            if v.skip_shards > 0 {
                deps.retain(|&j| shard_of(ctx, j) >= v.skip_shards as u64);
            }
            // the estimate's source, filter and grasp cues are the estimated state's alone
            let estimated = v.input == Input::EstimatedState;
            let params = TrainBcParams {
                variant: v.name.clone(),
                train_layouts: n as usize,
                input: v.input,
                encoder,
                augmentation: v.augmentation,
                episodes: t.episodes,
                seed: t.seed,
                bc,
                dofs_at,
                estimate: if estimated { v.estimate } else { Estimate::All },
                filter: if estimated { v.filter } else { Filter::None },
                grasp: estimated && v.grasp,
                fine_tune: (v.input == Input::FineTuned)
                    .then(|| v.fine_tune.clone().unwrap_or_default()),
                cameras: true,
            };
            let ix = ctx.add(stage, Job::TrainBc(params), deps, attempts, None);
            // validated: the needs are in range
            ctx.set_needs(
                ix,
                super::exec::needs(t.cpus, t.memory_gb, t.gpus).unwrap_or_default(),
            );
        }
    }
}

/// The suffix of the control that ignores an estimated-state variant's cameras, and the name of the blind control.
pub const NO_CAMERAS: &str = "-no-cameras";
pub const BLIND_CONTROL: &str = "blind-control";

/// The `controls` stage, planned after the others: beside every state estimation from the cameras
/// (`estimated-state`), at its scale, the same filter, prior and grasp cues with the cameras ignored
/// (`<variant>-no-cameras`), and the blind policy (`blind-control`: context and proprioception alone, unless a
/// variant already is one), each evaluated like the variants. What the estimate gains from the cameras is the
/// estimator row's lead over the first; what the state estimation gains at all, over the second.
pub fn plan_controls(
    t: &TrainSection,
    e: Option<&EvalSection>,
    f: &CampaignFile,
    ctx: &mut PlanCtx,
) {
    let estimators: Vec<(u32, TrainBcParams)> = ctx
        .jobs_of::<TrainBcParams>()
        .filter(|(_, p)| p.input == Input::EstimatedState)
        .map(|(i, p)| (i, p.clone()))
        .collect();
    if estimators.is_empty() {
        return;
    }
    let stage = ctx.begin_stage("controls");
    let attempts = ctx.default_attempts;
    let has_blind = t.variants.iter().any(|v| v.input == Input::Proprio);
    let mut blind_at = std::collections::BTreeSet::new();
    let mut controls = Vec::new();
    for (ix, p) in estimators {
        let deps = ctx.jobs[ix as usize].deps.clone();
        let ignored = TrainBcParams {
            variant: format!("{}{NO_CAMERAS}", p.variant),
            cameras: false,
            ..p.clone()
        };
        controls.push((
            ctx.add(stage, Job::TrainBc(ignored.clone()), deps, attempts, None),
            ignored,
        ));
        if !has_blind && blind_at.insert((p.train_layouts, p.augmentation)) {
            let blind = TrainBcParams {
                variant: BLIND_CONTROL.into(),
                input: Input::Proprio,
                encoder: None,
                fine_tune: None,
                dofs_at: None,
                estimate: Estimate::All,
                filter: Filter::None,
                grasp: false,
                ..p.clone()
            };
            let deps = renders(ctx, f, p.augmentation, p.train_layouts as u64);
            controls.push((
                ctx.add(stage, Job::TrainBc(blind.clone()), deps, attempts, None),
                blind,
            ));
        }
    }
    let needs = super::exec::needs(t.cpus, t.memory_gb, t.gpus).unwrap_or_default();
    for (ix, _) in &controls {
        ctx.set_needs(*ix, needs);
    }
    if let Some(e) = e {
        super::eval::plan_policies(e, f, ctx, stage, &controls);
    }
}

/// A `fine-tuned` variant's settings: its start is an encoder of the backbone's features (not a state estimate
/// through its head), and its trained units and learning rate are in range. Returns the key at fault.
fn validate_fine_tune(
    v: &VariantSection,
    sections: &[EncoderSection],
    res: u32,
) -> Result<(), (&'static str, String)> {
    if let Some(e) = sections
        .iter()
        .find(|e| Some(&e.name) == v.encoder.as_ref())
        && e.weights == Weights::State
    {
        return Err((
            "encoder",
            format!(
                "encoder `{}` is supervised on the simulator's state (privileged labels): fine-tuning starts from \
                 an encoder of the paper's kinds (moco, photos, pretrained or random)",
                e.name
            ),
        ));
    }
    if let Some(e) = sections
        .iter()
        .find(|e| Some(&e.name) == v.encoder.as_ref())
    {
        let arch = e.arch();
        if !arch.trainable() {
            return Err((
                "encoder",
                format!(
                    "encoder `{}` is an {arch}, which embeds frozen and has no training path here: fine-tune a \
                     small, keypoints or resnet18 encoder",
                    e.name
                ),
            ));
        }
        if e.layer.is_some_and(|l| l as usize != arch.units())
            || e.pool.is_some_and(|p| p != arch.default_pool())
        {
            return Err((
                "encoder",
                format!(
                    "encoder `{}` sets `layer` or `pool`: fine-tuning trains through the architecture's own \
                     readout (the last unit, its pool); start from an encoder without them",
                    e.name
                ),
            ));
        }
    }
    let Some(ft) = &v.fine_tune else {
        return Ok(());
    };
    if !(ft.encoder_lr.is_finite() && ft.encoder_lr >= 0.0) {
        return Err((
            "fine_tune",
            format!(
                "encoder_lr = {}: must be a finite number >= 0",
                ft.encoder_lr
            ),
        ));
    }
    if 2 * ft.shift as u64 >= res as u64 {
        return Err((
            "fine_tune",
            format!(
                "shift = {}: the frames are {res} px ([augment] resolution); a shift must stay under half of it",
                ft.shift
            ),
        ));
    }
    let units = sections
        .iter()
        .find(|e| Some(&e.name) == v.encoder.as_ref())
        .and_then(|e| cacti_core::params::Arch::parse(&e.arch))
        .map_or(cacti_core::params::Arch::Small.units(), |a| a.units());
    if let Some(n) = ft.last_units
        && (n == 0 || n > units)
    {
        return Err((
            "fine_tune",
            format!(
                "last_units = {n}: the encoder has {units} units (the stem and {} more); leave it out to train \
                 all of them",
                units - 1
            ),
        ));
    }
    Ok(())
}

/// The side of the shards' frames (`[augment] resolution`).
fn frames_of(f: &CampaignFile) -> u32 {
    f.augment.as_ref().map(|a| a.resolution).unwrap_or(0)
}

fn estimated_dofs_at(e: &EncoderSection, res: u32) -> Option<usize> {
    let cfg = moco_config(e, res).ok()?;
    (e.weights == Weights::State && cfg.head_output).then(|| cfg.state_targets.object_dofs_at())
}

#[cfg(test)]
mod tests {
    use crate::compile::spec::CampaignSpec;

    const TEXT: &str = r#"
[campaign]
name = "c"
[collect]
tasks = ["sdoor_open"]
train_layouts = 1
heldout_layouts = 1
[augment]
resolution = 64
[compress]
[[compress.encoders]]
name = "sup"
arch = "small"
weights = "state"
frames = 100
[compress.encoders.moco]
head_output = true
[train]
[[train.variants]]
name = "state"
input = "state"
[[train.variants]]
name = "est"
input = "estimated-state"
encoder = "sup"
filter = "contact"
[eval]
episodes = 2
held_out_episodes = 2
"#;

    #[test]
    fn every_state_estimation_gets_its_no_cameras_and_blind_controls_evaluated_beside_it() {
        let s = CampaignSpec::parse("c.toml", TEXT).unwrap();
        let p = crate::compile::plan::plan(&s, TEXT);
        let controls = p.stages.iter().position(|x| x == "controls").unwrap() as u16;
        let params = |kind: &str| -> Vec<serde_json::Value> {
            p.jobs
                .iter()
                .filter(|j| j.stage == controls && j.kind == kind)
                .map(|j| serde_json::from_str(&j.params_json).unwrap())
                .collect()
        };
        let bc = params("train_bc");
        assert_eq!(bc.len(), 2, "{bc:?}");
        let ignored = bc
            .iter()
            .find(|v| v["variant"] == "est-no-cameras")
            .unwrap();
        assert_eq!(ignored["cameras"], false);
        assert_eq!(
            (ignored["input"].as_str(), ignored["filter"].as_str()),
            (Some("estimated-state"), Some("contact"))
        );
        let blind = bc.iter().find(|v| v["variant"] == "blind-control").unwrap();
        assert_eq!(blind["input"], "proprio");
        assert!(blind.get("cameras").is_none() && blind["encoder"].is_null());
        // both evaluated on the training and the held-out layouts
        let evals = params("eval");
        for v in ["est-no-cameras", "blind-control"] {
            for split in ["train", "held_out"] {
                assert!(
                    evals
                        .iter()
                        .any(|e| e["variant"] == v && e["split"] == split),
                    "{v} {split}"
                );
            }
        }
        // the estimator's own policy reads the cameras, as before the controls (`cameras` absent)
        let own = p
            .jobs
            .iter()
            .find(|j| j.kind == "train_bc" && j.params_json.contains("\"variant\":\"est\""))
            .unwrap();
        assert!(!own.params_json.contains("cameras"));
        // the controls' names are the planner's
        let bad = TEXT.replace("name = \"est\"", "name = \"x-no-cameras\"");
        let e = CampaignSpec::parse("c.toml", &bad).unwrap_err();
        assert_eq!(e.key.as_deref(), Some("train.variants[1].name"), "{e}");
    }

    const TUNED: &str = r#"
[campaign]
name = "t"
[collect]
tasks = ["sdoor_open"]
train_layouts = 1
heldout_layouts = 1
[augment]
resolution = 64
[compress]
[[compress.encoders]]
name = "moco"
arch = "small"
weights = "moco"
frames = 100
[[compress.encoders]]
name = "sup"
arch = "small"
weights = "state"
frames = 100
[train]
[[train.variants]]
name = "tuned"
input = "fine-tuned"
encoder = "moco"
[train.variants.fine_tune]
last_units = 2
[eval]
episodes = 2
held_out_episodes = 2
"#;

    #[test]
    fn a_fine_tuned_variant_trains_on_the_frames_from_its_start_and_is_evaluated_with_its_own_encoder()
     {
        let s = CampaignSpec::parse("t.toml", TUNED).unwrap();
        let p = crate::compile::plan::plan(&s, TUNED);
        let of = |kind: &str| -> Vec<(usize, serde_json::Value)> {
            p.jobs
                .iter()
                .enumerate()
                .filter(|(_, j)| j.kind == kind)
                .map(|(i, j)| (i, serde_json::from_str(&j.params_json).unwrap()))
                .collect()
        };
        let bc = of("train_bc");
        assert_eq!(bc.len(), 1);
        let (ix, params) = &bc[0];
        assert_eq!(params["input"], "fine-tuned");
        assert_eq!(params["fine_tune"]["last_units"], 2);
        assert_eq!(params["encoder"]["name"], "moco");
        // its inputs: the episode shards and the start's training, no embedding shard
        let deps: Vec<&str> = p.jobs[*ix]
            .deps
            .iter()
            .map(|&d| p.jobs[d as usize].kind.as_str())
            .collect();
        assert!(
            deps.contains(&"render") && deps.contains(&"train_encoder"),
            "{deps:?}"
        );
        assert!(!deps.contains(&"embed"), "{deps:?}");
        // the start is trained, but no variant reads its embeddings (nor the unused supervised encoder's); the
        // probe stage embeds with the fine-tuned encoder alone, after the policy's training, and probes it
        assert_eq!(of("train_encoder").len(), 1);
        let embeds = of("embed");
        assert!(!embeds.is_empty());
        for (e, ep) in &embeds {
            assert_eq!(ep["encoder"]["name"], "tuned (fine-tuned by BC)");
            assert!(p.jobs[*e].deps.contains(&(*ix as u32)));
        }
        let probes = of("probe");
        assert_eq!(probes.len(), 1);
        assert_eq!(probes[0].1["encoder"], "tuned (fine-tuned by BC)");
        // every evaluation reads the policy's own (fine-tuned) encoder, from the training job alone
        let evals = of("eval");
        assert!(!evals.is_empty());
        for (e, ep) in &evals {
            assert_eq!(p.jobs[*e].deps, vec![*ix as u32]);
            assert_eq!(ep["encoder"]["weights"]["kind"], "trained");
            assert_ne!(ep["encoder"]["name"], "moco");
        }
    }

    #[test]
    fn fine_tuning_settings_are_refused_where_they_do_not_apply() {
        let cases = [
            // fine_tune on a frozen variant
            (
                TUNED.replace("input = \"fine-tuned\"\n", ""),
                "train.variants[0].fine_tune",
                "applies to",
            ),
            // a supervised start
            (
                TUNED.replace(
                    "encoder = \"moco\"\n[train.variants.fine_tune]",
                    "encoder = \"sup\"\n[train.variants.fine_tune]",
                ),
                "train.variants[0].encoder",
                "supervised",
            ),
            (
                TUNED.replace("last_units = 2", "last_units = 5"),
                "train.variants[0].fine_tune",
                "4 units",
            ),
            (
                TUNED.replace("last_units = 2", "encoder_lr = -1.0"),
                "train.variants[0].fine_tune",
                "encoder_lr",
            ),
            (
                TUNED.replace("last_units = 2", "shift = 32"),
                "train.variants[0].fine_tune",
                "64 px",
            ),
        ];
        for (text, key, says) in cases {
            let e = CampaignSpec::parse("t.toml", &text).unwrap_err();
            assert_eq!(e.key.as_deref(), Some(key), "{e}");
            assert!(e.to_string().contains(says), "{e}");
        }
    }
}
