//! Stage 3, Compress: the `[compress]` section (encoders, MoCo hyperparameters, embedding dtype), its validation,
//! and its planning: one `train_encoder` job per trained encoder (MoCo on the campaign's accepted shards, or on the
//! bundled photographs), and one `embed` job per (shard, encoder) that some variant reads.

use crate::compile::checks::{valid_name, with_overrides};
use crate::compile::dag::PlanCtx;
use crate::compile::locate::{Seg, key_path as at};
use crate::compile::section::{
    CampaignFile, CompressSection, EncoderSection, ExecSection, JobsMode, JobsSection, Weights,
};
use cacti_core::catalog::TRAIN_SEEDS;
use cacti_core::params::{
    Arch, EmbedParams, EncoderParams, ExecParams, Input, Job, ProbeParams, RenderParams, Source,
    TrainBcParams, TrainEncoderParams, WeightsParams,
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
/// pretrained checkpoint (given exactly when the weights are pretrained, with a well-formed hash; an `exec:` one
/// names a stage of `f` that can write it: [`validate_exec_weights`]).
pub(crate) fn validate_identity(
    f: &CampaignFile,
    c: &CompressSection,
    i: usize,
) -> Result<u32, (Vec<Seg>, String)> {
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
        (Weights::Pretrained, Some(url))
            if url.starts_with(cacti_core::params::EXEC_WEIGHTS_SCHEME) =>
        {
            validate_exec_weights(f, &e.name, url).map_err(|m| (p("pretrained"), m))?;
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
                crate::compile::checks::validate_store_url(url)
                    .map_err(|m| (p("pretrained"), m))?;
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

/// An `exec:<stage>/<file>` checkpoint: `<stage>` is an `[[exec]]` stage of the file with exactly one job, planned
/// before compress (its `after` is none, `collect`, `augment` or another stage planned before compress), and
/// `<file>` a plain relative path (the artifact's name: its path under the job's `CACTI_OUTPUTS`).
fn validate_exec_weights(f: &CampaignFile, encoder: &str, url: &str) -> Result<(), String> {
    let (stage, file) = cacti_core::params::exec_weights(url).unwrap_or(Err(String::new()))?;
    let Some(e) = f.exec.iter().find(|e| e.name == stage) else {
        let known: Vec<&str> = f.exec.iter().map(|e| e.name.as_str()).collect();
        return Err(format!(
            "`{stage}` is not an [[exec]] stage of this file (its stages: {}): add one named `{stage}` whose \
             command writes `{file}` under $CACTI_OUTPUTS",
            if known.is_empty() {
                "none".to_string()
            } else {
                known.join(", ")
            }
        ));
    };
    let plain = file.len() <= 255
        && !file.contains('\\')
        && file
            .split('/')
            .all(|c| !c.is_empty() && c != "." && c != ".." && !c.chars().any(char::is_control));
    if !plain {
        return Err(format!(
            "`{file}` must be the checkpoint's path relative to the stage's $CACTI_OUTPUTS (the name of its \
             artifact): `/` between its parts, none of them empty, `.` or `..`, at most 255 characters"
        ));
    }
    if RESERVED_INPUTS.contains(&file)
        || file.starts_with(cacti_core::params::DEMO_PREFIX)
        || file.starts_with(cacti_core::params::HELD_OUT_PREFIX)
    {
        return Err(format!(
            "`{file}` is the name of an artifact the jobs applying encoder `{encoder}` read from their other \
             inputs: name the checkpoint otherwise (e.g. `encoder.safetensors`)"
        ));
    }
    let one = match (e.jobs, e.after.is_some()) {
        (Some(JobsSection::Mode(JobsMode::One)) | Some(JobsSection::Count(1)), _) => None,
        (None, false) => None,
        (None, true) | (Some(JobsSection::Mode(JobsMode::Each)), _) => {
            Some("one job per input job (`each`, the default with `after`)".to_string())
        }
        (Some(JobsSection::Count(n)), _) => Some(format!("{n} jobs")),
    };
    if let Some(plans) = one {
        return Err(format!(
            "[[exec]] `{stage}` plans {plans}; encoder `{encoder}`'s weights come from one job: set `jobs = \"one\"` \
             (or 1) on that stage"
        ));
    }
    let early = weight_stages_before_compress(f);
    match e.after.as_deref() {
        None | Some("collect" | "augment") => Ok(()),
        Some(after) if after != stage && early.iter().any(|x| x == after) => Ok(()),
        Some(after) => Err(format!(
            "[[exec]] `{stage}` runs after `{after}`, but the stage that writes encoder `{encoder}`'s weights is \
             planned before compress (the encoder's embeddings, probes, fine-tunings and evaluations depend on it): \
             its `after` must be none, \"collect\", \"augment\" or another [[exec]] stage planned before compress"
        )),
    }
}

/// Artifact names that the jobs applying an encoder read by name from their inputs (beside the `demo-*` and
/// `heldout-*` files of recorded demonstrations): an `exec:` checkpoint, one of those inputs, may not take one.
const RESERVED_INPUTS: [&str; 4] = ["shard", "policy", "encoder", "embeddings"];

/// The `[[exec]]` stages whose output is an encoder's checkpoint (`pretrained = "exec:<stage>/<file>"`), once
/// each, in the order of the file's stages.
pub(crate) fn weight_stages(f: &CampaignFile) -> Vec<String> {
    let named: Vec<&str> = f
        .compress
        .iter()
        .flat_map(|c| c.encoders.iter())
        .filter(|e| e.weights == Weights::Pretrained)
        .filter_map(|e| e.pretrained.as_deref())
        .filter_map(|u| cacti_core::params::exec_weights(u)?.ok())
        .map(|(stage, _)| stage)
        .collect();
    f.exec
        .iter()
        .filter(|e| named.contains(&e.name.as_str()))
        .map(|e| e.name.clone())
        .collect()
}

/// Every `[[exec]]` stage planned before compress: those `[compress] demos_from` names (recorded demonstrations)
/// and those that write an encoder's weights.
pub(crate) fn weight_stages_before_compress(f: &CampaignFile) -> Vec<String> {
    let mut v: Vec<String> = match &f.compress {
        Some(c) if f.recorded() => c.demos_from.clone(),
        _ => Vec::new(),
    };
    for s in weight_stages(f) {
        if !v.contains(&s) {
            v.push(s);
        }
    }
    v
}

/// Plans, in file order, the stages of `names` not yet in `planned` (the stages that write encoders' weights,
/// before compress); returns `planned` with them.
pub(crate) fn plan_weight_stages(
    f: &CampaignFile,
    files: &super::exec::WorkingFiles,
    mut planned: Vec<String>,
    ctx: &mut PlanCtx,
) -> Vec<String> {
    let names = weight_stages(f);
    let stages: Vec<&ExecSection> = f
        .exec
        .iter()
        .filter(|e| names.contains(&e.name) && !planned.contains(&e.name))
        .collect();
    for e in stages {
        super::exec::plan_one(e, files, ctx);
        planned.push(e.name.clone());
    }
    planned
}

/// The jobs that produce the weights of the encoder a job applies, each of which that job depends on: the
/// `train_encoder` job of its name (weights the campaign trains), or the one job of the `[[exec]]` stage whose
/// output its `exec:<stage>/<file>` checkpoint is; none for random weights or a checkpoint at a URL.
pub fn weights_jobs(ctx: &PlanCtx, enc: &EncoderParams) -> Vec<u32> {
    match (&enc.weights, enc.exec_weights()) {
        (WeightsParams::Trained, _) => ctx
            .jobs_of::<TrainEncoderParams>()
            .filter(|(_, j)| j.name == enc.name)
            .map(|(i, _)| i)
            .collect(),
        (WeightsParams::Pretrained { .. }, Some((stage, _))) => ctx
            .jobs_of::<ExecParams>()
            .filter(|(_, j)| j.stage == stage)
            .map(|(i, _)| i)
            .collect(),
        _ => Vec::new(),
    }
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
        let min = validate_identity(f, c, i)?;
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

/// The encoder a fine-tuning starts from, as the job names it, and the jobs that produce its weights (its training
/// if the campaign trains it, the `[[exec]]` job that writes it: [`weights_jobs`]).
pub(crate) fn init_of(
    c: &CompressSection,
    e: &EncoderSection,
    ctx: &PlanCtx,
) -> (Option<EncoderParams>, Vec<u32>) {
    let Some(start) = e
        .init
        .as_ref()
        .and_then(|name| c.encoders.iter().find(|o| &o.name == name))
    else {
        return (None, Vec::new());
    };
    let start = start.params();
    let jobs = weights_jobs(ctx, &start);
    (Some(start), jobs)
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
    let used = |name: &str| {
        let (a, p) = uses(f, name);
        a || p || tuned_from(f, name)
    };
    for e in &c.encoders {
        let (on_aug, on_plain) = uses(f, &e.name);
        if !needed(c, &e.name, &used) {
            continue;
        }
        if e.trained() {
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
            let (init, init_jobs) = init_of(c, e, ctx);
            let mut deps = deps;
            deps.extend(init_jobs);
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
            // validated: the needs are in range
            let needs = super::exec::needs(c.cpus, c.memory_gb, c.gpus).unwrap_or_default();
            ctx.set_needs(ix, needs);
        }
        let encoder = e.params();
        // its training job, or the exec job that writes its checkpoint
        let producers = weights_jobs(ctx, &encoder);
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
                deps.extend(&producers);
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

/// Encoders whose checkpoint an `[[exec]]` stage of the campaign writes (`pretrained = "exec:<stage>/<file>"`).
#[cfg(test)]
mod exec_weights {
    use crate::compile::plan::{Plan, plan_campaign};
    use crate::compile::spec::CampaignSpec;

    const TEXT: &str = r#"
[campaign]
name = "xw"
[collect]
tasks = ["sdoor_open"]
train_layouts = 1
heldout_layouts = 1
preset = "fast"
[augment]
episodes = 2
episodes_per_shard = 1
resolution = 64
[[exec]]
name = "moco"
after = "augment"
kind = "render"
jobs = "one"
command = "python3 torch_moco.py --train 10 --frames-from $CACTI_INPUTS --save $CACTI_OUTPUTS/encoder.safetensors"
gpus = 1
[compress]
[[compress.encoders]]
name = "mine"
arch = "small"
weights = "pretrained"
pretrained = "exec:moco/encoder.safetensors"
[[compress.encoders]]
name = "tuned"
arch = "small"
weights = "moco"
frames = 100
init = "mine"
[train]
[[train.variants]]
name = "mine"
encoder = "mine"
[[train.variants]]
name = "mine-bc"
input = "fine-tuned"
encoder = "mine"
[[train.variants]]
name = "tuned"
encoder = "tuned"
[eval]
episodes = 1
held_out_episodes = 1
[[exec]]
name = "after-all"
after = "compress"
kind = "embed"
jobs = "one"
command = "true"
"#;

    fn plan(text: &str) -> Plan {
        plan_campaign("xw.toml", text).unwrap()
    }

    fn params(p: &Plan, i: usize) -> serde_json::Value {
        serde_json::from_str(&p.jobs[i].params_json).unwrap()
    }

    /// Whether job `i` depends on job `on`, directly or through its dependencies.
    fn reaches(p: &Plan, i: usize, on: usize) -> bool {
        p.jobs[i]
            .deps
            .iter()
            .any(|&d| d as usize == on || reaches(p, d as usize, on))
    }

    #[test]
    fn the_exec_stage_that_writes_an_encoder_runs_before_compress_and_every_job_applying_it_depends_on_it()
     {
        let p = plan(TEXT);
        assert_eq!(
            p.stages,
            [
                "collect",
                "augment",
                "moco",
                "compress",
                "train",
                "eval",
                "probe",
                "after-all"
            ]
        );
        let of = |kind: &str| -> Vec<usize> {
            (0..p.jobs.len())
                .filter(|&i| p.jobs[i].kind == kind)
                .collect()
        };
        let exec = of("exec");
        assert_eq!(exec.len(), 2);
        let (producer, after_all) = (exec[0], exec[1]);
        assert_eq!(p.stages[p.jobs[producer].stage as usize], "moco");
        // its inputs: every randomized render (`kind = "render"`), one job; its needs are its own
        let renders = of("render");
        assert_eq!(p.jobs[producer].deps.len(), renders.len());
        assert!(
            p.jobs[producer]
                .deps
                .iter()
                .all(|d| renders.contains(&(*d as usize)))
        );
        assert_eq!(p.jobs[producer].needs.gpus, 1);
        // the embeddings by the exec encoder: its shard and the exec job; the URL is in their parameters
        let mine: Vec<usize> = of("embed")
            .into_iter()
            .filter(|&i| params(&p, i)["encoder"]["name"] == "mine")
            .collect();
        assert!(!mine.is_empty());
        for &e in &mine {
            let v = params(&p, e);
            assert_eq!(v["encoder"]["weights"]["kind"], "pretrained");
            assert_eq!(
                v["encoder"]["weights"]["uri"],
                "exec:moco/encoder.safetensors"
            );
            assert_eq!(p.jobs[e].deps.len(), 2);
            assert_eq!(p.jobs[e].deps[1] as usize, producer);
            assert_eq!(p.jobs[p.jobs[e].deps[0] as usize].kind, "render");
        }
        // the MoCo fine-tuning that starts from its weights: the shards and the exec job
        let tune = of("train_encoder");
        assert_eq!(tune.len(), 1);
        assert_eq!(
            params(&p, tune[0])["init"]["weights"]["uri"],
            "exec:moco/encoder.safetensors"
        );
        assert!(p.jobs[tune[0]].deps.contains(&(producer as u32)));
        // BC fine-tuning through it: the frames and the exec job (no embedding shard)
        let bc: Vec<(usize, serde_json::Value)> = of("train_bc")
            .into_iter()
            .map(|i| (i, params(&p, i)))
            .collect();
        let (tuned_bc, _) = bc.iter().find(|(_, v)| v["variant"] == "mine-bc").unwrap();
        let kinds: Vec<&str> = p.jobs[*tuned_bc]
            .deps
            .iter()
            .map(|&d| p.jobs[d as usize].kind.as_str())
            .collect();
        assert!(
            kinds.contains(&"exec") && kinds.contains(&"render"),
            "{kinds:?}"
        );
        assert!(!kinds.contains(&"embed"), "{kinds:?}");
        // the frozen policy on it: its embeddings; its evaluations embed frames online, so they read the exec job
        let (frozen_bc, _) = bc.iter().find(|(_, v)| v["variant"] == "mine").unwrap();
        assert!(
            p.jobs[*frozen_bc]
                .deps
                .iter()
                .all(|d| mine.contains(&(*d as usize)))
        );
        let evals: Vec<usize> = of("eval")
            .into_iter()
            .filter(|&i| params(&p, i)["variant"] == "mine")
            .collect();
        assert!(!evals.is_empty());
        for &e in &evals {
            assert_eq!(
                p.jobs[e].deps,
                vec![*frozen_bc as u32, producer as u32],
                "the policy, then the exec job"
            );
        }
        // the fine-tuned policy's evaluations read its own encoder (the policy's output), not the start's
        for e in of("eval")
            .into_iter()
            .filter(|&i| params(&p, i)["variant"] == "mine-bc")
        {
            assert_eq!(p.jobs[e].deps, vec![*tuned_bc as u32]);
        }
        // the probe of the exec encoder reads its embeddings, which depend on the exec job
        let probe = of("probe")
            .into_iter()
            .find(|&i| params(&p, i)["encoder"] == "mine")
            .unwrap();
        assert!(
            p.jobs[probe]
                .deps
                .iter()
                .all(|d| mine.contains(&(*d as usize)))
        );
        assert!(reaches(&p, probe, producer));
        // an exec stage after compress still comes after every built-in stage
        assert!(
            p.jobs[after_all]
                .deps
                .iter()
                .all(|&d| p.jobs[d as usize].kind == "embed")
        );
        // the exec job's command is in the embeddings' ids: another script is another encoder
        let q = plan(&TEXT.replace("--train 10", "--train 20"));
        assert_ne!(q.jobs[mine[0]].id, p.jobs[mine[0]].id);
        assert_eq!(q.jobs[renders[0]].id, p.jobs[renders[0]].id);
    }

    #[test]
    fn an_exec_checkpoint_names_a_one_job_stage_planned_before_compress_and_a_plain_file() {
        let at = "compress.encoders[0].pretrained";
        for (from, to, says) in [
            (
                "exec:moco/encoder.safetensors",
                "exec:nope/encoder.safetensors",
                "`nope` is not an [[exec]] stage of this file (its stages: moco, after-all)",
            ),
            (
                "exec:moco/encoder.safetensors",
                "exec:moco",
                "the form is `exec:<stage>/<file>`",
            ),
            (
                "exec:moco/encoder.safetensors",
                "exec:moco/",
                "the form is `exec:<stage>/<file>`",
            ),
            (
                "exec:moco/encoder.safetensors",
                "exec:moco/../encoder.safetensors",
                "`..`",
            ),
            (
                "exec:moco/encoder.safetensors",
                "exec:moco//encoder.safetensors",
                "empty",
            ),
            (
                "exec:moco/encoder.safetensors",
                "exec:moco/shard",
                "name the checkpoint otherwise",
            ),
            (
                "exec:moco/encoder.safetensors",
                "exec:moco/demo-0",
                "name the checkpoint otherwise",
            ),
            (
                "kind = \"render\"\njobs = \"one\"",
                "kind = \"render\"",
                "plans one job per input job (`each`, the default with `after`)",
            ),
            (
                "kind = \"render\"\njobs = \"one\"",
                "kind = \"render\"\njobs = 2",
                "plans 2 jobs; encoder `mine`'s weights come from one job: set `jobs = \"one\"`",
            ),
            (
                "after = \"augment\"\nkind = \"render\"",
                "after = \"compress\"\nkind = \"embed\"",
                "runs after `compress`, but the stage that writes encoder `mine`'s weights is planned before compress",
            ),
            (
                "after = \"augment\"\nkind = \"render\"",
                "after = \"train\"",
                "its `after` must be none, \"collect\", \"augment\"",
            ),
        ] {
            let t = TEXT.replacen(from, to, 1);
            assert_ne!(t, TEXT, "{from}");
            let e = CampaignSpec::parse("xw.toml", &t).unwrap_err();
            assert_eq!(e.key.as_deref(), Some(at), "{to}: {e}");
            assert!(e.message.contains(says), "{says}: {e}");
        }
        // `pretrained_sha256` still applies
        let t = TEXT.replace(
            "pretrained = \"exec:moco/encoder.safetensors\"",
            "pretrained = \"exec:moco/encoder.safetensors\"\npretrained_sha256 = \"abc\"",
        );
        let e = CampaignSpec::parse("xw.toml", &t).unwrap_err();
        assert_eq!(
            e.key.as_deref(),
            Some("compress.encoders[0].pretrained_sha256"),
            "{e}"
        );
        let pinned = t.replace("\"abc\"", &format!("\"{}\"", "ab".repeat(32)));
        let p = plan(&pinned);
        assert!(
            p.jobs
                .iter()
                .any(|j| j.params_json.contains(&"ab".repeat(32)))
        );
        // one job by count, without inputs, or after collect (the experts' outputs) or another early exec stage
        for (from, to) in [
            ("jobs = \"one\"", "jobs = 1"),
            (
                "after = \"augment\"\nkind = \"render\"\njobs = \"one\"\n",
                "",
            ),
            (
                "after = \"augment\"\nkind = \"render\"",
                "after = \"collect\"",
            ),
        ] {
            let t = TEXT.replacen(from, to, 1);
            assert_ne!(t, TEXT, "{from}");
            let p = plan(&t);
            assert_eq!(p.stages[2], "moco", "{to}");
        }
        let chained = TEXT.replacen(
            "[[exec]]\nname = \"moco\"",
            "[[exec]]\nname = \"frames\"\nafter = \"augment\"\njobs = \"one\"\ncommand = \"true\"\n[[exec]]\nname = \"moco\"",
            1,
        );
        // a stage the producer follows must itself be planned before compress: `frames` is not
        let t = chained.replacen(
            "after = \"augment\"\nkind = \"render\"",
            "after = \"frames\"",
            1,
        );
        let e = CampaignSpec::parse("xw.toml", &t).unwrap_err();
        assert_eq!(e.key.as_deref(), Some(at), "{e}");
        assert!(e.message.contains("runs after `frames`"), "{e}");
        // ... and is, when it writes an encoder's weights too
        let both = t.replacen(
            "[train]",
            "[[compress.encoders]]\nname = \"frames-enc\"\narch = \"small\"\nweights = \"pretrained\"\n\
             pretrained = \"exec:frames/e.safetensors\"\n[train]",
            1,
        );
        let p = plan(&both);
        assert_eq!(&p.stages[2..5], ["frames", "moco", "compress"]);
    }

    /// On recorded demonstrations the exec stage that writes an encoder is planned before compress too (beside
    /// those `demos_from` names), and every `embed_demos` job of the encoder depends on it.
    #[test]
    fn recorded_demonstrations_embed_with_an_exec_checkpoint() {
        let text = r#"
[campaign]
name = "rx"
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
[[exec]]
name = "moco"
after = "collect"
jobs = "one"
command = "true"
[compress]
demos_from = ["aug"]
[[compress.encoders]]
name = "mine"
arch = "small"
weights = "pretrained"
pretrained = "exec:moco/encoder.safetensors"
[train]
[[train.variants]]
name = "m"
encoder = "mine"
"#;
        let p = plan_campaign("rx.toml", text).unwrap();
        assert_eq!(
            p.stages,
            ["collect", "aug", "moco", "compress", "train", "eval"]
        );
        let producer = p
            .jobs
            .iter()
            .position(|j| p.stages[j.stage as usize] == "moco")
            .unwrap() as u32;
        let embeds: Vec<_> = p.jobs.iter().filter(|j| j.kind == "embed_demos").collect();
        assert_eq!(embeds.len(), 2, "the import and its copy");
        assert!(
            embeds
                .iter()
                .all(|j| j.deps.len() == 2 && j.deps[1] == producer)
        );
        let bad = text.replace("jobs = \"one\"\n", "");
        let e = CampaignSpec::parse("rx.toml", &bad).unwrap_err();
        assert_eq!(
            e.key.as_deref(),
            Some("compress.encoders[0].pretrained"),
            "{e}"
        );
    }
}
