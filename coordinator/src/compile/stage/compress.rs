//! Stage 3, Compress: the `[compress]` section (encoders, MoCo hyperparameters, embedding dtype), its validation,
//! and its planning: one `train_encoder` job per trained encoder (MoCo on the campaign's accepted shards, or on the
//! bundled photographs), and one `embed` job per (shard, encoder) that some variant reads.

use crate::compile::checks::{valid_name, with_overrides};
use crate::compile::dag::PlanCtx;
use crate::compile::locate::{Seg, key_path as at};
use crate::compile::section::{CampaignFile, CompressSection, EncoderSection, Weights};
use cacti_core::catalog::TRAIN_SEEDS;
use cacti_core::params::{
    Arch, EmbedParams, Input, Job, ProbeParams, RenderParams, Source, TrainBcParams,
    TrainEncoderParams,
};

/// MoCo hyperparameters: the defaults (small-data variant, or the supervised encoder's for `weights = "state"`)
/// with the section's overrides.
///
/// One geometry for training and use: `embed` applies an encoder to whole frames of the shards' resolution `res`
/// (`[augment] resolution`), so the encoder trains on crops resized to that side (`input` follows `res` unless the
/// section names it), and an `input` that differs from `res` is refused: the objects' scale and the batch-norm
/// statistics would differ between training and use.
pub fn moco_config(
    e: &EncoderSection,
    res: u32,
) -> Result<cacti_core::learn::MocoConfig, (Option<String>, String)> {
    use cacti_core::learn::MocoConfig;
    let mut base = match e.weights {
        Weights::State => MocoConfig::supervised(),
        _ => MocoConfig::default(),
    };
    base.input = res as usize;
    let cfg: MocoConfig = with_overrides(&base, &e.moco)?;
    if cfg.input != res as usize {
        return Err((
            Some("input".into()),
            format!(
                "encoder `{}` would train on {} px crops but embeds whole {res} px frames ([augment] resolution): \
                 leave `input` out (it follows the frames) or set [augment] resolution = {}",
                e.name, cfg.input, cfg.input
            ),
        ));
    }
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

/// The section's rules that do not depend on where the frames come from: the embedding jobs' batch, the shards'
/// zstd level, at least one encoder.
pub(crate) fn validate_storage(c: &CompressSection) -> Result<(), (Vec<Seg>, String)> {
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
    Ok(())
}

/// An encoder's name (valid, unique), its `init`, its architecture (known: returns its smallest input) and its
/// pretrained checkpoint (given exactly when the weights are pretrained, with a well-formed hash).
pub(crate) fn validate_identity(c: &CompressSection, i: usize) -> Result<u32, (Vec<Seg>, String)> {
    let e = &c.encoders[i];
    let p = |key: &str| {
        vec![
            Seg::Key("compress".into()),
            Seg::Key("encoders".into()),
            Seg::Index(i),
            Seg::Key(key.into()),
        ]
    };
    if !valid_name(&e.name) {
        return Err((
            p("name"),
            "must be 1 to 64 letters, digits, `-` or `_`".into(),
        ));
    }
    if c.encoders[..i].iter().any(|o| o.name == e.name) {
        return Err((p("name"), format!("`{}` names two encoders", e.name)));
    }
    validate_init(c, i)?;
    let Some(arch) = Arch::parse(&e.arch) else {
        let known: Vec<&str> = Arch::ALL.iter().map(|a| a.name()).collect();
        return Err((
            p("arch"),
            format!(
                "unknown architecture `{}` (known: {})",
                e.arch,
                known.join(", ")
            ),
        ));
    };
    let min = arch.min_input() as u32;
    validate_readout(e, arch).map_err(|(k, m)| (p(k), m))?;
    match (e.weights, &e.pretrained) {
        (Weights::Pretrained, None) => {
            return Err((
                p("pretrained"),
                "weights = \"pretrained\" needs the checkpoint's URL here".into(),
            ));
        }
        (Weights::Pretrained, Some(url)) => match cacti_core::params::named_weights(url) {
            Some(Err(m)) => return Err((p("pretrained"), m)),
            Some(Ok((_, a))) if a != arch => {
                return Err((
                    p("pretrained"),
                    format!("`{url}` holds {a} weights; this encoder's arch is {arch}"),
                ));
            }
            Some(Ok(_)) => {}
            None => {
                crate::compile::checks::validate_store_url(url).map_err(|m| (p("pretrained"), m))?;
            }
        },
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
    Ok(min)
}

/// The encoder's `layer` (a unit of its architecture) and whether its architecture can be trained as asked:
/// EfficientNet-Lite0 only embeds; a supervised encoder's head reads the default readout.
fn validate_readout(e: &EncoderSection, arch: Arch) -> Result<(), (&'static str, String)> {
    if let Some(l) = e.layer
        && (l == 0 || l as usize > arch.units())
    {
        return Err((
            "layer",
            format!(
                "{} has units 1 (the stem) to {}; {l} is none of them",
                arch,
                arch.units()
            ),
        ));
    }
    if e.trained() && !arch.trainable() {
        return Err((
            "weights",
            format!(
                "{arch} is frozen here (inference only, no training path): use weights = \"pretrained\" (its \
                 ImageNet checkpoint: `bash deploy/tools/fetch-weights.sh efficientnet-lite0 DIR`) or \"random\""
            ),
        ));
    }
    let default = e.layer.is_none_or(|l| l as usize == arch.units())
        && e.pool.is_none_or(|p| p == arch.default_pool());
    if e.weights == Weights::State && !default {
        return Err((
            if e.layer.is_some() { "layer" } else { "pool" },
            "a supervised encoder (weights = \"state\") embeds its head's estimate of the state, read off the \
             last unit with the architecture's pool: remove `layer` and `pool`"
                .into(),
        ));
    }
    Ok(())
}

pub(crate) fn validate(c: &CompressSection, f: &CampaignFile) -> Result<(), (Vec<Seg>, String)> {
    super::exec::needs(c.cpus, c.memory_gb, c.gpus).map_err(|(k, m)| (at(&["compress", k]), m))?;
    if f.augment.is_none() {
        return Err((
            at(&["compress"]),
            "embeds the shards of [augment]: add an [augment] section".into(),
        ));
    }
    validate_storage(c)?;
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
        let min = validate_identity(c, i)?;
        if res < min {
            return Err((
                p("arch"),
                format!(
                    "{} needs frames of at least {min} pixels; [augment] resolution is {res}",
                    e.arch
                ),
            ));
        }
        let multiple = e.arch().side_multiple() as u32;
        if res % multiple != 0 {
            return Err((
                p("arch"),
                format!(
                    "{} needs frames whose side is a multiple of {multiple}; [augment] resolution is {res}",
                    e.arch
                ),
            ));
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
            if let Err((field, m)) = moco_config(e, res) {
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

/// `init`: an earlier encoder of the list, of the same architecture, with weights to start from.
pub(crate) fn validate_init(c: &CompressSection, i: usize) -> Result<(), (Vec<Seg>, String)> {
    let e = &c.encoders[i];
    let Some(name) = &e.init else {
        return Ok(());
    };
    let path = vec![
        Seg::Key("compress".into()),
        Seg::Key("encoders".into()),
        Seg::Index(i),
        Seg::Key("init".into()),
    ];
    if !matches!(e.weights, Weights::Moco | Weights::Photos | Weights::State) {
        return Err((
            path,
            "fine-tunes an encoder the campaign trains (weights = \"moco\", \"photos\" or \"state\")".into(),
        ));
    }
    match c.encoders[..i].iter().find(|o| &o.name == name) {
        None => Err((
            path,
            format!(
                "`{name}` is not an encoder listed before `{}`: a fine-tuning starts from an earlier one",
                e.name
            ),
        )),
        Some(o) if o.arch() != e.arch() => Err((
            path,
            format!(
                "`{name}` is a {}, `{}` a {}: a fine-tuning keeps the architecture",
                o.arch, e.name, e.arch
            ),
        )),
        Some(o) if o.weights == Weights::Random => Err((
            path,
            format!("`{name}` has random weights, where MoCo starts anyway: leave `init` out"),
        )),
        Some(_) => Ok(()),
    }
}

/// The encoder a fine-tuning starts from, as the job names it, and its training job (if the campaign trains it).
pub(crate) fn init_of(
    c: &CompressSection,
    e: &EncoderSection,
    trained: &[(String, u32)],
) -> (Option<cacti_core::params::EncoderParams>, Option<u32>) {
    let Some(name) = &e.init else {
        return (None, None);
    };
    let start = c.encoders.iter().find(|o| &o.name == name);
    let job = trained.iter().find(|(n, _)| n == name).map(|(_, j)| *j);
    (start.map(EncoderSection::params), job)
}

/// Whether an encoder is needed: `wanted` itself, or the start of a needed encoder's fine-tuning.
pub(crate) fn needed(c: &CompressSection, name: &str, wanted: &dyn Fn(&str) -> bool) -> bool {
    wanted(name)
        || c.encoders.iter().any(|o| {
            o.init.as_deref() == Some(name) && o.name != name && needed(c, &o.name, wanted)
        })
}

/// Which shard sets an encoder's embeddings are needed on: (randomized, plain). A `fine-tuned` variant reads
/// frames, not its start's embeddings.
fn uses(f: &CampaignFile, name: &str) -> (bool, bool) {
    match &f.train {
        None => (true, false),
        Some(t) => {
            let reads = |augmented: bool| {
                t.variants.iter().any(|v| {
                    v.encoder.as_deref() == Some(name)
                        && v.input.reads_embeddings()
                        && v.augmentation == augmented
                })
            };
            (reads(true), reads(false))
        }
    }
}

/// Whether a `fine-tuned` variant starts from encoder `name` (so its training is needed, its embeddings not).
fn tuned_from(f: &CampaignFile, name: &str) -> bool {
    f.train.as_ref().is_some_and(|t| {
        t.variants
            .iter()
            .any(|v| v.input == Input::FineTuned && v.encoder.as_deref() == Some(name))
    })
}

pub fn plan(c: &CompressSection, f: &CampaignFile, ctx: &mut PlanCtx) {
    let stage = ctx.begin_stage("compress");
    let attempts = ctx.default_attempts;
    let res = f.augment.as_ref().map(|a| a.resolution).unwrap_or(128);
    let smallest = f
        .train
        .as_ref()
        .and_then(|t| t.layouts(train_layouts_of(f)).into_iter().min())
        .or(f.collect.as_ref().map(|c| c.train_layouts))
        .unwrap_or(1);
    let mut trained: Vec<(String, u32)> = Vec::new();
    let used = |name: &str| {
        let (a, p) = uses(f, name);
        a || p || tuned_from(f, name)
    };
    for e in &c.encoders {
        let (on_aug, on_plain) = uses(f, &e.name);
        if !needed(c, &e.name, &used) {
            continue;
        }
        let encoder_job = if e.trained() {
            let Ok(moco) = moco_config(e, res) else {
                continue;
            };
            let (source, deps) = match e.weights {
                Weights::Moco | Weights::State => {
                    let n = e.layouts.unwrap_or(smallest) as u64;
                    let source = if e.weights == Weights::State {
                        Source::State
                    } else {
                        Source::Shards
                    };
                    let mut deps = renders(ctx, f, true, n);
                    if let Some(own) = e.own_shards {
                        deps.retain(|&r| shard_of(ctx, r) < own as u64);
                    }
                    (source, deps)
                }
                _ => (Source::Photos, vec![]),
            };
            let (init, init_job) = init_of(c, e, &trained);
            let mut deps = deps;
            deps.extend(init_job);
            let params = TrainEncoderParams {
                name: e.name.clone(),
                arch: e.arch(),
                source,
                frames: e.frames as usize,
                resolution: e.resolution.unwrap_or(res) as usize,
                seed: e.seed,
                moco,
                init,
            };
            let ix = ctx.add(stage, Job::TrainEncoder(params), deps, attempts, None);
            trained.push((e.name.clone(), ix));
            // validated: the needs are in range
            let needs = super::exec::needs(c.cpus, c.memory_gb, c.gpus).unwrap_or_default();
            ctx.set_needs(ix, needs);
            Some(ix)
        } else {
            None
        };
        let encoder = e.params();
        for (augmented, wanted) in [(true, on_aug), (false, on_plain)] {
            if !wanted {
                continue;
            }
            for r in renders(ctx, f, augmented, u64::MAX) {
                let Some(rp) = ctx.params::<RenderParams>(r) else {
                    continue;
                };
                let params = embed_params(c, &encoder, rp, augmented);
                let mut deps = vec![r];
                deps.extend(encoder_job);
                ctx.add(stage, Job::Embed(params), deps, attempts, None);
            }
        }
    }
}

/// The `embed` job of one rendered shard by `encoder`, at the section's storage settings.
fn embed_params(
    c: &CompressSection,
    encoder: &cacti_core::params::EncoderParams,
    rp: &RenderParams,
    augmented: bool,
) -> EmbedParams {
    EmbedParams {
        encoder: encoder.clone(),
        task: rp.task.clone(),
        layout_seed: rp.layout_seed,
        shard: rp.shard,
        augmented,
        dtype: c.dtype,
        batch: c.batch as usize,
        zstd_level: c.zstd_level,
    }
}

/// Rows a probe reads at most, and how many of the first training layouts' shards it reads them from.
const PROBE_ROWS: usize = 20_000;
const PROBE_LAYOUTS: u64 = 2;

/// The `probe` stage, planned after every other: one ridge probe of the object DoFs per encoder, on the embeddings
/// of the first training layouts' shards (of the randomized set where some variant reads it), the shards an
/// encoder trained on (`own_shards`) left out; and of each fine-tuned policy's own encoder, on those layouts' shards
/// embedded by it (shards its BC training read). Its own stage at the end, so that adding it moved no other job.
pub fn plan_probes(c: &CompressSection, f: &CampaignFile, ctx: &mut PlanCtx) {
    let wanted: Vec<(&EncoderSection, bool)> = c
        .encoders
        .iter()
        .filter_map(|e| match uses(f, &e.name) {
            (true, _) => Some((e, true)),
            (false, true) => Some((e, false)),
            _ => None,
        })
        .collect();
    // each fine-tuned policy's own encoder (the largest of its sweep), on the shards it was trained on
    let mut tuned: Vec<(u32, TrainBcParams)> = Vec::new();
    for (ix, p) in ctx.jobs_of::<TrainBcParams>() {
        if p.input != Input::FineTuned {
            continue;
        }
        match tuned.iter_mut().find(|(_, q)| q.variant == p.variant) {
            Some(t) if t.1.train_layouts < p.train_layouts => *t = (ix, p.clone()),
            Some(_) => {}
            None => tuned.push((ix, p.clone())),
        }
    }
    if wanted.is_empty() && tuned.is_empty() {
        return;
    }
    let stage = ctx.begin_stage("probe");
    for (bc, p) in tuned {
        let Some(encoder) = p.tuned_encoder() else {
            continue;
        };
        let mut deps = Vec::new();
        for r in renders(ctx, f, p.augmentation, PROBE_LAYOUTS) {
            let Some(rp) = ctx.params::<RenderParams>(r) else {
                continue;
            };
            let params = embed_params(c, &encoder, rp, p.augmentation);
            deps.push(ctx.add(
                stage,
                Job::Embed(params),
                vec![r, bc],
                ctx.default_attempts,
                None,
            ));
        }
        if deps.is_empty() {
            continue;
        }
        let params = ProbeParams {
            encoder: encoder.name.clone(),
            augmented: p.augmentation,
            max_rows: PROBE_ROWS,
            test_every: 5,
        };
        ctx.add(stage, Job::Probe(params), deps, ctx.default_attempts, None);
    }
    for (e, augmented) in wanted {
        let mut deps = embeds(ctx, &e.name, augmented, PROBE_LAYOUTS);
        if let Some(own) = e.own_shards {
            deps.retain(|&j| shard_of(ctx, j) >= own as u64);
        }
        if deps.is_empty() {
            continue;
        }
        let params = ProbeParams {
            encoder: e.name.clone(),
            augmented,
            max_rows: PROBE_ROWS,
            test_every: 5,
        };
        ctx.add(stage, Job::Probe(params), deps, ctx.default_attempts, None);
    }
}

/// `[collect] train_layouts` (0 without a collect section).
pub fn train_layouts_of(f: &CampaignFile) -> u32 {
    f.collect.as_ref().map(|c| c.train_layouts).unwrap_or(0)
}

/// The shard index of a planned `render` or `embed` job (within its task and layout).
pub fn shard_of(ctx: &PlanCtx, ix: u32) -> u64 {
    match (
        ctx.params::<RenderParams>(ix),
        ctx.params::<EmbedParams>(ix),
    ) {
        (Some(r), _) => r.shard,
        (_, Some(e)) => e.shard,
        // the stages ask this of render and embed jobs only
        _ => unreachable!("job {ix} is neither a render nor an embed job"),
    }
}

/// Training layout index of a `layout_seed`.
fn layout_index(layout_seed: u64) -> u64 {
    layout_seed.saturating_sub(TRAIN_SEEDS.start)
}

/// The `render` jobs of the randomized shard set (`augmented`, as `[augment]` says) or of the plain one (no visual
/// and no semantic randomization), of the first `layouts` training layouts.
pub fn renders(ctx: &PlanCtx, f: &CampaignFile, augmented: bool, layouts: u64) -> Vec<u32> {
    let (visual, semantic) = match (&f.augment, augmented) {
        (Some(a), true) => (a.visual, a.semantic),
        _ => (false, false),
    };
    ctx.jobs_of::<RenderParams>()
        .filter(|(_, p)| p.randomized_as(visual, semantic) && layout_index(p.layout_seed) < layouts)
        .map(|(i, _)| i)
        .collect()
}

/// The `embed` jobs of one encoder over one shard set, of the first `layouts` training layouts.
pub fn embeds(ctx: &PlanCtx, encoder: &str, augmented: bool, layouts: u64) -> Vec<u32> {
    ctx.jobs_of::<EmbedParams>()
        .filter(|(_, p)| {
            p.encoder.name == encoder
                && p.augmented == augmented
                && layout_index(p.layout_seed) < layouts
        })
        .map(|(i, _)| i)
        .collect()
}

/// Whether some variant trains on shards rendered without randomization (the augment stage then renders them).
pub fn needs_plain_renders(f: &CampaignFile) -> bool {
    f.train
        .as_ref()
        .is_some_and(|t| t.variants.iter().any(|v| !v.augmentation))
}

#[cfg(test)]
mod tests {
    use crate::compile::spec::CampaignSpec;

    const TEXT: &str = r#"
[campaign]
name = "g"
[collect]
tasks = ["sdoor_open"]
train_layouts = 1
[augment]
resolution = 96
[compress]
[[compress.encoders]]
name = "in-domain"
arch = "small"
weights = "moco"
frames = 100
[train]
[[train.variants]]
name = "in-domain"
encoder = "in-domain"
"#;

    #[test]
    fn an_encoder_trains_at_the_side_of_the_frames_it_embeds_and_a_mismatch_is_refused() {
        let s = CampaignSpec::parse("g.toml", TEXT).unwrap();
        let p = crate::compile::plan::plan(&s, TEXT);
        let enc = p.jobs.iter().find(|j| j.kind == "train_encoder").unwrap();
        let v: serde_json::Value = serde_json::from_str(&enc.params_json).unwrap();
        assert_eq!(v["moco"]["input"], 96, "input follows [augment] resolution");
        let bad = TEXT.replace(
            "frames = 100",
            "frames = 100\n[compress.encoders.moco]\ninput = 64",
        );
        let e = CampaignSpec::parse("g.toml", &bad).unwrap_err();
        assert_eq!(
            e.key.as_deref(),
            Some("compress.encoders[0].moco.input"),
            "{e}"
        );
        assert!(
            e.message.contains("64 px crops") && e.message.contains("96 px frames"),
            "{e}"
        );
        let same = TEXT.replace(
            "frames = 100",
            "frames = 100\n[compress.encoders.moco]\ninput = 96",
        );
        assert!(CampaignSpec::parse("g.toml", &same).is_ok());
    }
}
