//! Stage 3, Compress: the `[compress]` section (encoders, MoCo hyperparameters, embedding dtype), its validation,
//! and its planning: one `train_encoder` job per trained encoder (MoCo on the campaign's accepted shards, or on the
//! bundled photographs), and one `embed` job per (shard, encoder) that some variant reads.

use super::PlanCtx;
use crate::spec::CampaignFile;
use crate::spec::{Seg, key_path as at};
use serde::{Deserialize, Serialize};
use serde_json::json;

pub const TRAIN_ENCODER: &str = "train_encoder";
pub const EMBED: &str = "embed";
/// Encoder architectures the workers know (`cacti_models::encoder::Arch`), each with the smallest frame side it
/// takes (`Arch::min_input`).
pub const ARCHS: [(&str, u32); 3] = [("small", 32), ("resnet18", 64), ("keypoints", 32)];

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum Dtype {
    #[default]
    F16,
    F32,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CompressSection {
    /// Storage type of the embeddings (f16 halves their size).
    #[serde(default)]
    pub dtype: Dtype,
    /// Frames per encoder call in `embed` jobs.
    #[serde(default = "default_batch")]
    pub batch: u32,
    /// zstd level of the embedding shards (0: plain safetensors).
    #[serde(default)]
    pub zstd_level: i32,
    pub encoders: Vec<EncoderSection>,
}

fn default_batch() -> u32 {
    64
}
fn default_frames() -> u32 {
    20_000
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Weights {
    /// Frozen seeded random weights.
    Random,
    /// MoCo v2 on frames of the campaign's accepted shards (in-domain).
    Moco,
    /// MoCo v2 on the natural photographs bundled with the workers (out-of-domain, never kitchen frames).
    Photos,
    /// A safetensors checkpoint at `pretrained` (torchvision names for resnet18).
    Pretrained,
    /// Supervised on the campaign's accepted shards: a head regresses the simulator state of each frame's step
    /// from the encoder's features (in-domain with privileged labels, not in the paper; MoCo's `moco` fields set
    /// its optimizer and augmentations, without flips).
    State,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EncoderSection {
    pub name: String,
    pub arch: String,
    pub weights: Weights,
    #[serde(default)]
    pub seed: u64,
    /// Object-store URL of the checkpoint (`weights = "pretrained"`).
    #[serde(default)]
    pub pretrained: Option<String>,
    #[serde(default)]
    pub pretrained_sha256: Option<String>,
    /// Frames MoCo trains on.
    #[serde(default = "default_frames")]
    pub frames: u32,
    /// Side of the photo crops (`photos`; default: the augment resolution).
    #[serde(default)]
    pub resolution: Option<u32>,
    /// MoCo's frames come from the first N training layouts (default: the smallest of `[train] train_layouts`).
    #[serde(default)]
    pub layouts: Option<u32>,
    /// Overrides of MoCo fields (queue, momentum, temperature, epochs, batch, lr, ...).
    #[serde(default)]
    pub moco: toml::Table,
    /// Cross-fitting (encoders trained on the shards, `weights = "moco"` or `"state"`): the encoder trains on the
    /// first N shards of every (task, layout) only, and every policy on it trains on the other shards, so the
    /// policy learns from the encoder's readings of episodes and looks it never saw, as at evaluation. Default:
    /// both use every shard.
    #[serde(default)]
    pub own_shards: Option<u32>,
}

impl EncoderSection {
    pub fn trained(&self) -> bool {
        matches!(
            self.weights,
            Weights::Moco | Weights::Photos | Weights::State
        )
    }

    /// The encoder as the workers' jobs name it (`EncoderParams` in the worker).
    pub fn params(&self) -> serde_json::Value {
        let weights = match self.weights {
            Weights::Random => json!({"kind": "random", "seed": self.seed}),
            Weights::Moco | Weights::Photos | Weights::State => json!({"kind": "trained"}),
            Weights::Pretrained => {
                json!({"kind": "pretrained", "uri": self.pretrained, "sha256": self.pretrained_sha256})
            }
        };
        json!({"name": self.name, "arch": self.arch, "weights": weights})
    }
}

/// MoCo hyperparameters: the defaults (small-data variant, or the supervised encoder's for `weights = "state"`)
/// with the section's overrides.
pub fn moco_config(
    e: &EncoderSection,
) -> Result<cacti_proto::learn::MocoConfig, (Option<String>, String)> {
    use cacti_proto::learn::MocoConfig;
    let base = match e.weights {
        Weights::State => MocoConfig::supervised(),
        _ => MocoConfig::default(),
    };
    let cfg: MocoConfig = super::with_overrides(&base, &e.moco)?;
    if cfg.head_output && e.weights != Weights::State {
        return Err((
            Some("head_output".into()),
            "only the supervised encoder (weights = \"state\") has a head whose output is meaningful".into(),
        ));
    }
    if e.moco.contains_key("state_targets") && e.weights != Weights::State {
        return Err((
            Some("state_targets".into()),
            "only the supervised encoder (weights = \"state\") regresses the simulator state"
                .into(),
        ));
    }
    cfg.validate().map_err(|(f, m)| (Some(f), m))?;
    Ok(cfg)
}

pub(crate) fn validate(c: &CompressSection, f: &CampaignFile) -> Result<(), (Vec<Seg>, String)> {
    if f.augment.is_none() {
        return Err((
            at(&["compress"]),
            "embeds the shards of [augment]: add an [augment] section".into(),
        ));
    }
    if c.batch == 0 || c.batch > 4096 {
        return Err((
            at(&["compress", "batch"]),
            "must be between 1 and 4096".into(),
        ));
    }
    if !(0..=19).contains(&c.zstd_level) {
        return Err((
            at(&["compress", "zstd_level"]),
            "must be between 0 (plain) and 19".into(),
        ));
    }
    if c.encoders.is_empty() {
        return Err((
            at(&["compress", "encoders"]),
            "lists no encoder: add a [[compress.encoders]] table".into(),
        ));
    }
    let res = f.augment.as_ref().map(|a| a.resolution).unwrap_or(0);
    for (i, e) in c.encoders.iter().enumerate() {
        let p = |key: &str| {
            vec![
                Seg::Key("compress".into()),
                Seg::Key("encoders".into()),
                Seg::Index(i),
                Seg::Key(key.into()),
            ]
        };
        if !super::valid_name(&e.name) {
            return Err((
                p("name"),
                "must be 1 to 64 letters, digits, `-` or `_`".into(),
            ));
        }
        if c.encoders[..i].iter().any(|o| o.name == e.name) {
            return Err((p("name"), format!("`{}` names two encoders", e.name)));
        }
        let Some(&(_, min)) = ARCHS.iter().find(|(a, _)| *a == e.arch) else {
            let known: Vec<&str> = ARCHS.iter().map(|(a, _)| *a).collect();
            return Err((
                p("arch"),
                format!(
                    "unknown architecture `{}` (known: {})",
                    e.arch,
                    known.join(", ")
                ),
            ));
        };
        if res < min {
            return Err((
                p("arch"),
                format!(
                    "{} needs frames of at least {min} pixels; [augment] resolution is {res}",
                    e.arch
                ),
            ));
        }
        match (e.weights, &e.pretrained) {
            (Weights::Pretrained, None) => {
                return Err((
                    p("pretrained"),
                    "weights = \"pretrained\" needs the checkpoint's URL here".into(),
                ));
            }
            (Weights::Pretrained, Some(url)) => {
                crate::spec::validate_store_url(url).map_err(|m| (p("pretrained"), m))?;
            }
            (_, Some(_)) => {
                return Err((
                    p("pretrained"),
                    "is only read with weights = \"pretrained\"".into(),
                ));
            }
            (_, None) => {}
        }
        if let Some(h) = &e.pretrained_sha256
            && (h.len() != 64 || !h.bytes().all(|b| b.is_ascii_hexdigit()))
        {
            return Err((p("pretrained_sha256"), "must be 64 hex digits".into()));
        }
        if e.trained() {
            if e.frames == 0 || e.frames > 10_000_000 {
                return Err((p("frames"), "must be between 1 and 10000000".into()));
            }
            if let Some(r) = e.resolution
                && !(32..=1024).contains(&r)
            {
                return Err((p("resolution"), "must be between 32 and 1024".into()));
            }
            if let Some(l) = e.layouts {
                let max = f.collect.as_ref().map(|c| c.train_layouts).unwrap_or(0);
                if l == 0 || l > max {
                    return Err((
                        p("layouts"),
                        format!("must be between 1 and [collect] train_layouts ({max})"),
                    ));
                }
            }
            if let Some(n) = e.own_shards {
                let per_pair = f
                    .augment
                    .as_ref()
                    .map_or(0, |a| a.episodes.div_ceil(a.episodes_per_shard.max(1)));
                if !matches!(e.weights, Weights::Moco | Weights::State) {
                    return Err((
                        p("own_shards"),
                        "only an encoder trained on the shards (weights = \"moco\" or \"state\") has shards \
                         of its own"
                            .into(),
                    ));
                }
                if n == 0 || n >= per_pair {
                    return Err((
                        p("own_shards"),
                        format!(
                            "must be between 1 and {} ([augment] gives {per_pair} shards per (task, layout): \
                             episodes / episodes_per_shard, and the policies need at least one)",
                            per_pair.saturating_sub(1)
                        ),
                    ));
                }
            }
            if let Err((field, m)) = moco_config(e) {
                let mut path = p("moco");
                if let Some(fl) = field.filter(|fl| e.moco.contains_key(fl)) {
                    path.push(Seg::Key(fl));
                }
                return Err((path, m));
            }
        } else if !e.moco.is_empty() {
            return Err((
                p("moco"),
                "is only read by trained encoders (weights = \"moco\", \"photos\" or \"state\")"
                    .into(),
            ));
        }
    }
    Ok(())
}

/// Which shard sets an encoder is needed on: (randomized, plain).
fn uses(f: &CampaignFile, name: &str) -> (bool, bool) {
    match &f.train {
        None => (true, false),
        Some(t) => (
            t.variants
                .iter()
                .any(|v| v.encoder.as_deref() == Some(name) && v.augmentation),
            t.variants
                .iter()
                .any(|v| v.encoder.as_deref() == Some(name) && !v.augmentation),
        ),
    }
}

pub fn plan(c: &CompressSection, f: &CampaignFile, ctx: &mut PlanCtx) {
    let stage = ctx.begin_stage("compress");
    let attempts = ctx.default_attempts;
    let res = f.augment.as_ref().map(|a| a.resolution).unwrap_or(128);
    let smallest = f
        .train
        .as_ref()
        .and_then(|t| t.layouts(f).into_iter().min())
        .or(f.collect.as_ref().map(|c| c.train_layouts))
        .unwrap_or(1);
    for e in &c.encoders {
        let (on_aug, on_plain) = uses(f, &e.name);
        if !on_aug && !on_plain {
            continue;
        }
        let encoder_job = if e.trained() {
            let Ok(moco) = moco_config(e) else { continue };
            let (source, deps) = match e.weights {
                Weights::Moco | Weights::State => {
                    let n = e.layouts.unwrap_or(smallest) as u64;
                    let source = if e.weights == Weights::State {
                        "state"
                    } else {
                        "shards"
                    };
                    let mut deps = renders(ctx, f, true, n);
                    if let Some(own) = e.own_shards {
                        deps.retain(|&r| shard_index(&ctx.params(r)) < own as u64);
                    }
                    (source, deps)
                }
                _ => ("photos", vec![]),
            };
            let params = json!({
                "name": e.name, "arch": e.arch, "source": source, "frames": e.frames,
                "resolution": e.resolution.unwrap_or(res), "seed": e.seed, "moco": moco,
            });
            Some(ctx.add_job(
                stage,
                TRAIN_ENCODER,
                params.to_string(),
                deps,
                attempts,
                None,
            ))
        } else {
            None
        };
        let enc = e.params();
        for (augmented, wanted) in [(true, on_aug), (false, on_plain)] {
            if !wanted {
                continue;
            }
            for r in renders(ctx, f, augmented, u64::MAX) {
                let rp = ctx.params(r);
                let params = json!({
                    "encoder": enc, "dtype": c.dtype, "batch": c.batch, "zstd_level": c.zstd_level,
                    "task": rp["task"], "layout_seed": rp["layout_seed"], "shard": rp["shard"], "augmented": augmented,
                });
                let mut deps = vec![r];
                deps.extend(encoder_job);
                ctx.add_job(stage, EMBED, params.to_string(), deps, attempts, None);
            }
        }
    }
}

/// A render or embed job's shard within its (task, layout).
pub fn shard_index(p: &serde_json::Value) -> u64 {
    p["shard"].as_u64().unwrap_or(u64::MAX)
}

/// Training layout index of a planned job's `layout_seed`.
pub fn layout_index(p: &serde_json::Value) -> u64 {
    p["layout_seed"]
        .as_u64()
        .unwrap_or(u64::MAX)
        .saturating_sub(cacti_proto::catalog::TRAIN_SEEDS.start)
}

/// The `render` jobs of the randomized shard set (`augmented`, as `[augment]` says) or of the plain one (no visual
/// and no semantic randomization), of the first `layouts` training layouts.
pub fn renders(ctx: &PlanCtx, f: &CampaignFile, augmented: bool, layouts: u64) -> Vec<u32> {
    let (visual, semantic) = match (&f.augment, augmented) {
        (Some(a), true) => (a.visual, a.semantic),
        _ => (false, false),
    };
    ctx.jobs_of_kind(super::augment::RENDER)
        .into_iter()
        .filter(|&i| {
            let p = ctx.params(i);
            p["visual"] == visual && p["semantic"] == semantic && layout_index(&p) < layouts
        })
        .collect()
}

/// The `embed` jobs of one encoder over one shard set, of the first `layouts` training layouts.
pub fn embeds(ctx: &PlanCtx, encoder: &str, augmented: bool, layouts: u64) -> Vec<u32> {
    ctx.jobs_of_kind(EMBED)
        .into_iter()
        .filter(|&i| {
            let p = ctx.params(i);
            p["encoder"]["name"] == encoder
                && p["augmented"] == augmented
                && layout_index(&p) < layouts
        })
        .collect()
}

/// Whether some variant trains on shards rendered without randomization (the augment stage then renders them).
pub fn needs_plain_renders(f: &CampaignFile) -> bool {
    f.train
        .as_ref()
        .is_some_and(|t| t.variants.iter().any(|v| !v.augmentation))
}
