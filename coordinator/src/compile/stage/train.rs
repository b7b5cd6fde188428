//! Stage 4, Train: the `[train]` section (variants, the BC network and optimizer, the scaling sweep), its
//! validation, and its planning: one `train_bc` job per (variant, number of training layouts), fed by the
//! embedding shards of its encoder (or, for the state-based reference, the episode shards) of the first N layouts.

use super::compress::{embeds, moco_config, renders, shard_of, train_layouts_of};
use crate::compile::checks::{valid_name, with_overrides};
use crate::compile::dag::PlanCtx;
use crate::compile::locate::{Seg, key_path as at};
use crate::compile::section::{
    CampaignFile, EncoderSection, TrainSection, VariantSection, Weights,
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

pub(crate) fn validate(t: &TrainSection, f: &CampaignFile) -> Result<(), (Vec<Seg>, String)> {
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
        let p = |key: &str| {
            vec![
                Seg::Key("train".into()),
                Seg::Key("variants".into()),
                Seg::Index(i),
                Seg::Key(key.into()),
            ]
        };
        if !valid_name(&v.name) {
            return Err((
                p("name"),
                "must be 1 to 64 letters, digits, `-` or `_`".into(),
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
            (Input::Embeddings | Input::EstimatedState, None) => {
                return Err((
                    p("encoder"),
                    "names no encoder: one of [[compress.encoders]] (or input = \"state\")".into(),
                ));
            }
            (Input::Embeddings | Input::EstimatedState, Some(e))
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
            let (encoder, mut deps, dofs_at) = if v.input.reads_embeddings() {
                let Some(e) = v
                    .encoder
                    .as_ref()
                    .and_then(|name| encoders.iter().find(|e| &e.name == name))
                else {
                    continue;
                };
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
            };
            ctx.add(stage, Job::TrainBc(params), deps, attempts, None);
        }
    }
}

/// The side of the shards' frames (`[augment] resolution`).
fn frames_of(f: &CampaignFile) -> u32 {
    f.augment.as_ref().map(|a| a.resolution).unwrap_or(0)
}

fn estimated_dofs_at(e: &EncoderSection, res: u32) -> Option<usize> {
    let cfg = moco_config(e, res).ok()?;
    (e.weights == Weights::State && cfg.head_output).then(|| cfg.state_targets.object_dofs_at())
}
