//! Stage 4, Train: the `[train]` section (variants, the BC network and optimizer, the scaling sweep), its
//! validation, and its planning: one `train_bc` job per (variant, number of training layouts), fed by the
//! embedding shards of its encoder (or, for the state-based reference, the episode shards) of the first N layouts.

use super::PlanCtx;
use crate::spec::CampaignFile;
use crate::spec::{Seg, key_path as at};
use serde::{Deserialize, Serialize};
use serde_json::json;

pub const TRAIN_BC: &str = "train_bc";

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum Input {
    /// Every camera's embedding (the variant names its encoder).
    #[default]
    Embeddings,
    /// The simulator state (the paper's state-based upper reference).
    State,
    /// Nothing of the scene: the 43-dim context and the robot's proprioception alone (the blind ablation, the floor
    /// a visual policy must beat).
    Proprio,
    /// The part of the simulator state a frame shows (robot q, object DoFs, TCP), the joint velocities and the
    /// context: the ceiling of a policy on a perfect visible-state encoder (`state_targets = "visible"`).
    #[serde(rename = "visible-state")]
    VisibleState,
    /// `visible-state` and each object's goal error (its goal, in the context, minus its DoF): the ceiling of a
    /// visible-state encoder's policy that is handed that subtraction; the state input without the target
    /// handle's offset from the TCP.
    #[serde(rename = "visible-goals")]
    VisibleGoals,
    /// The state input rebuilt from the cameras: a supervised encoder's estimate of the object DoFs (`weights =
    /// "state"`, `head_output = true`), calibrated on the policy's training rows, with the proprioception and
    /// the context through the kitchen's geometry (goal errors, the TCP, the target handle's offset): the state
    /// policy's input, where only the DoFs come from the frames.
    #[serde(rename = "estimated-state")]
    EstimatedState,
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum Episodes {
    #[default]
    Successful,
    All,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrainSection {
    /// The scaling sweep: one policy per entry, on the first N training layouts of every task (default: all).
    #[serde(default)]
    pub train_layouts: Option<Vec<u32>>,
    #[serde(default)]
    pub seed: u64,
    /// Which recorded episodes the policies learn from: `successful` (the expert solved the task in them, by the
    /// reference rule) or `all`.
    #[serde(default)]
    pub episodes: Episodes,
    /// Overrides of the BC fields (hidden, epochs, batch, lr, weight_decay, warmup, final_lr_frac, val_fraction,
    /// buffer_mb, log_sigma_init, embedding_noise, state_noise).
    #[serde(default)]
    pub bc: toml::Table,
    pub variants: Vec<VariantSection>,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct VariantSection {
    pub name: String,
    #[serde(default)]
    pub input: Input,
    /// A `[[compress.encoders]]` name (embedding variants).
    #[serde(default)]
    pub encoder: Option<String>,
    /// Train on the randomized shards (true) or on shards rendered without visual and semantic randomization.
    #[serde(default = "yes")]
    pub augmentation: bool,
    /// Overrides of the BC fields for this variant alone.
    #[serde(default)]
    pub bc: toml::Table,
    /// Leave out each (task, layout)'s first N shards: a policy on the same episodes as one whose cross-fitted
    /// encoder trained on those shards (`own_shards = N`), to tell what the cross-fitting's smaller share of the
    /// data costs from what the frames cost. 0 (the default) trains on every shard the variant reads.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub skip_shards: u32,
    /// `estimated-state` only: which object DoFs come from the cameras, `all` (the default) or `target` (the
    /// task's joint; the others at their goals in the context, where the objects the task does not name start):
    /// an ablation that tells what the cameras' noise on the other joints costs.
    #[serde(default, skip_serializing_if = "Estimate::is_all")]
    pub estimate: Estimate,
    /// `estimated-state` only: `ema` smooths the cameras' estimate along each episode (a moving average per
    /// DoF, its gain fitted on the policy's training episodes, in training and in evaluation alike); `contact`
    /// filters it with a Kalman filter per DoF that starts at the task's start and lets a joint move while the
    /// hand is at its handle (its noises fitted likewise); `none` (the default) reads each frame on its own.
    #[serde(default, skip_serializing_if = "Filter::is_none")]
    pub filter: Filter,
    /// `estimated-state` only: the calibration also reads, per joint, the value that would put its handle at the
    /// hand and how near the hand is to it (the robot's proprioception and the kitchen's geometry), so the fit can
    /// rely on the hand where it hides the joint from the cameras. Default false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub grasp: bool,
}

/// Whether an `estimated-state` input smooths the cameras' estimate along the episode.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum Filter {
    #[default]
    None,
    Ema,
    Contact,
}

impl Filter {
    fn is_none(&self) -> bool {
        *self == Filter::None
    }
}

/// Which object DoFs an `estimated-state` input takes from the cameras.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum Estimate {
    #[default]
    All,
    Target,
}

impl Estimate {
    fn is_all(&self) -> bool {
        *self == Estimate::All
    }
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

fn yes() -> bool {
    true
}

impl Input {
    /// The name a `train_bc` job's parameters give it (as in the campaign file).
    pub fn name(self) -> &'static str {
        match self {
            Input::Embeddings => "embeddings",
            Input::State => "state",
            Input::Proprio => "proprio",
            Input::VisibleState => "visible-state",
            Input::VisibleGoals => "visible-goals",
            Input::EstimatedState => "estimated-state",
        }
    }
}

impl TrainSection {
    /// The sweep's sizes, smallest first.
    pub fn layouts(&self, f: &CampaignFile) -> Vec<u32> {
        let all = f.collect.as_ref().map(|c| c.train_layouts).unwrap_or(0);
        let mut v = self.train_layouts.clone().unwrap_or_else(|| vec![all]);
        v.sort_unstable();
        v.dedup();
        v
    }
}

/// The BC hyperparameters of a variant: defaults, the section's overrides, the variant's.
pub fn bc_config(
    t: &TrainSection,
    v: &VariantSection,
) -> Result<cacti_proto::learn::BcConfig, (Vec<String>, String)> {
    let base = cacti_proto::learn::BcConfig::default();
    let cfg = super::with_overrides(&base, &t.bc)
        .map_err(|(f, m)| (vec!["bc".to_string()].into_iter().chain(f).collect(), m))?;
    let cfg = super::with_overrides(&cfg, &v.bc).map_err(|(f, m)| {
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
        if !super::valid_name(&v.name) {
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
                    .and_then(estimated_dofs_at)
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
    for n in t.layouts(f) {
        for v in &t.variants {
            let Ok(bc) = bc_config(t, v) else { continue };
            let (input, encoder, mut deps, dofs_at) = match (v.input, &v.encoder) {
                (Input::State | Input::Proprio | Input::VisibleState | Input::VisibleGoals, _) => (
                    v.input.name(),
                    serde_json::Value::Null,
                    super::compress::renders(ctx, f, v.augmentation, n as u64),
                    None,
                ),
                (Input::Embeddings | Input::EstimatedState, Some(name)) => {
                    let Some(e) = encoders.iter().find(|e| &e.name == name) else {
                        continue;
                    };
                    let mut deps = super::compress::embeds(ctx, name, v.augmentation, n as u64);
                    // cross-fitting: not the episodes the encoder trained on
                    if let Some(own) = e.own_shards {
                        deps.retain(|&j| {
                            super::compress::shard_index(&ctx.params(j)) >= own as u64
                        });
                    }
                    let dofs_at = (v.input == Input::EstimatedState)
                        .then(|| estimated_dofs_at(e))
                        .flatten();
                    (v.input.name(), e.params(), deps, dofs_at)
                }
                (Input::Embeddings | Input::EstimatedState, None) => continue,
            };
            if v.skip_shards > 0 {
                deps.retain(|&j| {
                    super::compress::shard_index(&ctx.params(j)) >= v.skip_shards as u64
                });
            }
            let mut params = json!({
                "variant": v.name, "train_layouts": n, "input": input, "encoder": encoder,
                "augmentation": v.augmentation, "episodes": t.episodes, "seed": t.seed, "bc": bc,
            });
            if v.input == Input::EstimatedState {
                params["dofs_at"] = json!(dofs_at);
                if v.estimate != Estimate::All {
                    params["estimate"] = json!(v.estimate);
                }
                if v.filter != Filter::None {
                    params["filter"] = json!(v.filter);
                }
                if v.grasp {
                    params["grasp"] = json!(true);
                }
            }
            ctx.add_job(stage, TRAIN_BC, params.to_string(), deps, attempts, None);
        }
    }
}

/// Where a supervised encoder's state estimate holds the object DoFs, per camera; None for an encoder whose
/// embedding is no state estimate (not `weights = "state"` with `head_output = true`).
fn estimated_dofs_at(e: &super::compress::EncoderSection) -> Option<usize> {
    let cfg = super::compress::moco_config(e).ok()?;
    (e.weights == super::compress::Weights::State && cfg.head_output)
        .then(|| cfg.state_targets.object_dofs_at())
}
