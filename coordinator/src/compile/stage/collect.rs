//! Stage 1, collect: one NPG expert per (task, training layout, seed), kept iff its evaluation success passes the
//! filter (the gate on `success`).

use crate::compile::dag::{Gate, PlanCtx};
use crate::compile::locate::Seg;
use crate::compile::section::{CampaignFile, CollectSection, Preset};
use cacti_core::catalog::{TASKS, TRAIN_SEEDS};
use cacti_core::params::{ImportDemosParams, Job, TrainExpertParams};
use cacti_core::recipe::ExpertConfig;

/// Resolves task names against the catalogue (`cacti_core::catalog::TASKS`); absent means all 18.

pub fn collect_tasks(c: &CollectSection) -> Result<Vec<&'static str>, (usize, String)> {
    let Some(names) = &c.tasks else {
        return Ok(TASKS.to_vec());
    };
    let mut out = Vec::new();
    for (i, n) in names.iter().enumerate() {
        let Some(t) = TASKS.iter().find(|t| **t == n.as_str()) else {
            return Err((
                i,
                format!("unknown task `{n}`: the tasks are {}", TASKS.join(", ")),
            ));
        };
        if out.contains(t) {
            return Err((i, format!("task `{n}` is listed twice")));
        }
        out.push(*t);
    }
    Ok(out)
}

/// The expert recipe of a collect section: the preset with the `[collect.npg]` overrides and the filter applied.
pub fn expert_config(c: &CollectSection) -> Result<ExpertConfig, (Option<String>, String)> {
    let base = match c.preset {
        Preset::Reference => ExpertConfig::reference(),
        Preset::Fast => ExpertConfig::fast(),
    };
    let mut overrides = Vec::with_capacity(c.npg.len() + 1);
    for (key, value) in &c.npg {
        let json = serde_json::to_value(value).map_err(|e| (Some(key.clone()), e.to_string()))?;
        overrides.push((key.as_str(), json));
    }
    overrides.push(("success_filter", serde_json::json!(c.success_filter)));
    let cfg = base
        .with_overrides(overrides)
        .map_err(|e| (e.field, e.reason))?;
    Ok(cfg)
}

/// `[collect] demonstrations`: a dataset and the keys of its cameras, state and action; the simulator's stages
/// after it are refused (recorded frames cannot be re-rendered).
fn validate_demonstrations(
    c: &CollectSection,
    source: &str,
    f: &CampaignFile,
) -> Result<(), (Vec<Seg>, String)> {
    let at = |key: &str| vec![Seg::Key("collect".into()), Seg::Key(key.into())];
    if source.trim().is_empty() {
        return Err((at("demonstrations"), "names no dataset".into()));
    }
    if source.contains("://") {
        crate::compile::checks::validate_store_url(source)
            .map_err(|m| (at("demonstrations"), m))?;
    } else if !source.starts_with('/') {
        return Err((
            at("demonstrations"),
            format!(
                "`{source}`: give an absolute path or a file:// or s3:// URL (the workers read it, from wherever they run)"
            ),
        ));
    }
    for (set, key) in [
        (c.tasks.is_some(), "tasks"),
        (c.train_layouts != 0, "train_layouts"),
        (c.heldout_layouts != 0, "heldout_layouts"),
        (!c.npg.is_empty(), "npg"),
    ] {
        if set {
            return Err((
                at(key),
                format!(
                    "`{key}` is for simulated experts: with `demonstrations` the dataset's episodes are stage 1"
                ),
            ));
        }
    }
    let Some(k) = &c.keys else {
        return Err((
            at("demonstrations"),
            "needs [collect.keys]: `cameras = { left = \"observation.images...\" }`, `state` and `action`, the \
             dataset's features"
                .into(),
        ));
    };
    let keys = |key: &str| {
        vec![
            Seg::Key("collect".into()),
            Seg::Key("keys".into()),
            Seg::Key(key.into()),
        ]
    };
    if k.cameras.is_empty() || k.cameras.len() > 8 {
        return Err((keys("cameras"), "names 1 to 8 cameras".into()));
    }
    for (name, feature) in &k.cameras {
        if !crate::compile::checks::valid_name(name) || feature.is_empty() {
            return Err((
                keys("cameras"),
                format!(
                    "`{name} = \"{feature}\"`: a camera name of [A-Za-z0-9_-] and a feature name"
                ),
            ));
        }
    }
    for (v, key) in [(&k.state, "state"), (&k.action, "action")] {
        if v.is_empty() {
            return Err((keys(key), "names no feature".into()));
        }
    }
    if let Some(n) = c.held_out_every
        && n > 1000
    {
        return Err((
            at("held_out_every"),
            "must be between 0 (none held out) and 1000".into(),
        ));
    }
    for (present, section, why) in [
        (
            f.augment.is_some(),
            "augment",
            "renders simulated experts' episodes: recorded frames cannot be re-rendered (augment them with an \
             [[exec]] stage after collect, such as deploy/campaigns/exec/augment_demos.py, and name it in \
             [compress] demos_from)",
        ),
        (
            f.eval.is_some(),
            "eval",
            "rolls policies out in the simulator: on recorded demonstrations every policy is evaluated offline, \
             on the held-out episodes ([collect] held_out_every), without an [eval] section",
        ),
    ] {
        if present {
            return Err((vec![Seg::Key(section.into())], format!("[{section}] {why}")));
        }
    }
    Ok(())
}

pub(crate) fn validate(c: &CollectSection, f: &CampaignFile) -> Result<(), (Vec<Seg>, String)> {
    let at = |key: &str| vec![Seg::Key("collect".into()), Seg::Key(key.into())];
    if let Some(source) = &c.demonstrations {
        return validate_demonstrations(c, source, f);
    }
    if c.keys.is_some() {
        return Err((
            at("keys"),
            "names a dataset's features: it goes with `demonstrations`".into(),
        ));
    }
    if c.held_out_every.is_some() {
        return Err((
            at("held_out_every"),
            "holds recorded episodes out: it goes with `demonstrations` (simulated campaigns hold layouts out)"
                .into(),
        ));
    }
    if let Err((i, m)) = collect_tasks(c) {
        let mut p = at("tasks");
        p.push(Seg::Index(i));
        return Err((p, m));
    }
    if c.tasks.as_ref().is_some_and(|t| t.is_empty()) {
        return Err((
            at("tasks"),
            "lists no task (leave it out for all 18)".into(),
        ));
    }
    if c.train_layouts == 0 || c.train_layouts > 100_000 {
        return Err((at("train_layouts"), "must be between 1 and 100000".into()));
    }
    if c.heldout_layouts > 100_000 {
        return Err((at("heldout_layouts"), "must be at most 100000".into()));
    }
    if c.seeds == 0 || c.seeds > 100 {
        return Err((at("seeds"), "must be between 1 and 100".into()));
    }
    if !(0.0..=1.0).contains(&c.success_filter) {
        return Err((
            at("success_filter"),
            "must be a success rate in [0, 1]".into(),
        ));
    }
    if let Some(m) = c.max_attempts
        && !(1..=100).contains(&m)
    {
        return Err((at("max_attempts"), "must be between 1 and 100".into()));
    }
    if let Err((field, m)) = expert_config(c) {
        let mut p = at("npg");
        if let Some(f) = field.clone().filter(|f| c.npg.contains_key(f)) {
            p.push(Seg::Key(f));
        } else if let Some(f) = field {
            return Err((at("preset"), format!("recipe field `{f}`: {m}")));
        }
        return Err((p, m));
    }
    Ok(())
}

/// One `train_expert` job per (task, training layout, seed), gated on its evaluation success; or, with
/// `demonstrations`, one `import_demos` job over the dataset.
pub fn plan(c: &CollectSection, _f: &CampaignFile, ctx: &mut PlanCtx) {
    let stage = ctx.begin_stage("collect");
    if let (Some(source), Some(keys)) = (&c.demonstrations, &c.keys) {
        let job = Job::ImportDemos(ImportDemosParams {
            source: source.clone(),
            keys: keys.clone(),
            held_out_every: c.held_out_every(),
        });
        let attempts = c.max_attempts.unwrap_or(ctx.default_attempts);
        ctx.add(stage, job, vec![], attempts, None);
        return;
    }
    // validated before planning: both resolve
    let (Ok(tasks), Ok(cfg)) = (collect_tasks(c), expert_config(c)) else {
        return;
    };
    let gate = Some(Gate {
        metric: "success".into(),
        min: c.success_filter,
    });
    let max_attempts = c.max_attempts.unwrap_or(ctx.default_attempts);
    for task in tasks {
        for i in 0..c.train_layouts as u64 {
            let layout_seed = TRAIN_SEEDS.start + i;
            for seed in 0..c.seeds as u64 {
                let job = Job::TrainExpert(TrainExpertParams {
                    task: task.to_string(),
                    layout_seed,
                    seed,
                    config: cfg.clone(),
                });
                ctx.add(stage, job, vec![], max_attempts, gate.clone());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::compile::spec::CampaignSpec;

    #[test]
    fn demonstrations_plan_one_import_and_refuse_what_does_not_go_with_them() {
        let text = "[campaign]\nname = \"d\"\n[collect]\ndemonstrations = \"s3://bucket/demos\"\n[collect.keys]\n\
                    cameras = { left = \"observation.images.cam_high\" }\nstate = \"observation.state\"\naction = \"action\"\n";
        let p = crate::compile::plan::plan_campaign("d.toml", text).unwrap();
        assert_eq!(p.jobs.len(), 1);
        assert_eq!(p.jobs[0].kind, "import_demos");
        assert!(
            p.jobs[0].params_json.contains("cam_high"),
            "{}",
            p.jobs[0].params_json
        );
        for (from, to, key, says) in [
            (
                "s3://bucket/demos",
                "demos",
                "collect.demonstrations",
                "absolute path",
            ),
            (
                "s3://bucket/demos",
                "ftp://x/y",
                "collect.demonstrations",
                "not supported",
            ),
            (
                "[collect.keys]",
                "train_layouts = 2\n[collect.keys]",
                "collect.train_layouts",
                "simulated experts",
            ),
            (
                "state = \"observation.state\"\n",
                "state = \"\"\n",
                "collect.keys.state",
                "names no feature",
            ),
            (
                "cameras = { left = \"observation.images.cam_high\" }",
                "cameras = {}",
                "collect.keys.cameras",
                "1 to 8",
            ),
        ] {
            let t = text.replace(from, to);
            assert_ne!(t, text, "{from}");
            let e = CampaignSpec::parse("d.toml", &t).unwrap_err();
            assert_eq!(e.key.as_deref(), Some(key), "{e}");
            assert!(e.message.contains(says), "{e}");
        }
        let no_keys = text[..text.find("[collect.keys]").unwrap()].to_string();
        let e = CampaignSpec::parse("d.toml", &no_keys).unwrap_err();
        assert!(e.message.contains("needs [collect.keys]"), "{e}");
        let augment = format!("{text}[augment]\nepisodes = 2\n");
        let e = CampaignSpec::parse("d.toml", &augment).unwrap_err();
        assert_eq!(e.key.as_deref(), Some("augment"), "{e}");
    }

    #[test]
    fn collect_section() {
        let text = "[campaign]\nname = \"c\"\n[collect]\ntasks = [\"knob1_on\", \"light_on\"]\ntrain_layouts = 2\npreset = \"fast\"\n[collect.npg]\ntrajectories = 20\n";
        let s = CampaignSpec::parse("c.toml", text).unwrap();
        let c = s.file.collect.as_ref().unwrap();
        assert_eq!(collect_tasks(c).unwrap().len(), 2);
        let cfg = expert_config(c).unwrap();
        assert_eq!(cfg.trajectories, 20);
        assert_eq!(cfg.success_filter, 0.9);
        for (from, to, key) in [
            ("\"light_on\"]", "\"lights_on\"]", "collect.tasks[1]"),
            (
                "train_layouts = 2",
                "train_layouts = 0",
                "collect.train_layouts",
            ),
            (
                "trajectories = 20",
                "trajectories = 0",
                "collect.npg.trajectories",
            ),
            (
                "trajectories = 20",
                "trajectorys = 20",
                "collect.npg.trajectorys",
            ),
            ("preset = \"fast\"", "preset = \"slow\"", "preset"),
        ] {
            let e = CampaignSpec::parse("c.toml", &text.replace(from, to)).unwrap_err();
            assert_eq!(e.key.as_deref(), Some(key), "{e}");
            assert!(e.position.is_some(), "{e}");
        }
    }
}
