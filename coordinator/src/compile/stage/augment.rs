//! Stage 2, augment: every expert of [collect] replayed in randomized scenes and rendered, in shards of episodes
//! (`render` jobs, each depending on its expert; an expert the filter rejects has its shards filtered out).

use super::collect::expert_config;
use crate::compile::dag::PlanCtx;
use crate::compile::locate::{Seg, key_path};
use crate::compile::section::{AugmentSection, CampaignFile};
use cacti_core::params::{Job, LookChange, RenderParams, TrainExpertParams};

pub(crate) fn validate(a: &AugmentSection, f: &CampaignFile) -> Result<(), (Vec<Seg>, String)> {
    let k = key_path;
    if f.collect.is_none() {
        return Err((
            k(&["augment"]),
            "replays the experts of [collect]: add a [collect] section".into(),
        ));
    }
    let at = |key: &str| k(&["augment", key]);
    if a.episodes == 0 || a.episodes > 10_000 {
        return Err((at("episodes"), "must be between 1 and 10000".into()));
    }
    if a.episodes_per_shard == 0 || a.episodes_per_shard > a.episodes {
        return Err((
            at("episodes_per_shard"),
            "must be between 1 and `episodes`".into(),
        ));
    }
    if a.horizon == 0 || a.horizon > 1000 {
        return Err((at("horizon"), "must be between 1 and 1000".into()));
    }
    if !(1..=3).contains(&a.cameras) {
        return Err((
            at("cameras"),
            "must be 1 (left), 2 (left and right: the paper's views) or 3 (and one over the island)".into(),
        ));
    }
    if !(16..=512).contains(&a.resolution) {
        return Err((at("resolution"), "must be between 16 and 512 pixels".into()));
    }
    if a.look_pairs > a.horizon {
        return Err((
            at("look_pairs"),
            format!(
                "must be at most `horizon` ({}): steps per episode rendered twice",
                a.horizon
            ),
        ));
    }
    if a.look_change == LookChange::Step && !a.visual {
        return Err((
            at("look_change"),
            "\"step\" re-draws the visual randomization's look every step: it needs `visual = true`".into(),
        ));
    }
    if a.max_random_joints > 8 {
        return Err((
            at("max_random_joints"),
            "must be at most 8 (the non-target joints)".into(),
        ));
    }
    if !(0.0..=1.0).contains(&a.action_noise) {
        return Err((
            at("action_noise"),
            "must be in [0, 1] (actions live in [-1, 1])".into(),
        ));
    }
    if !(0..=19).contains(&a.zstd_level) {
        return Err((
            at("zstd_level"),
            "must be 0 (uncompressed) to 19; 1-3 are fast, higher levels trade time for size"
                .into(),
        ));
    }
    let frames = a.episodes_per_shard as u64
        * a.horizon as u64
        * a.cameras as u64
        * (a.resolution as u64).pow(2)
        * 3;
    if frames > 1 << 31 {
        return Err((
            at("episodes_per_shard"),
            format!(
                "a shard would hold {} MiB of images: use smaller shards",
                frames >> 20
            ),
        ));
    }
    Ok(())
}

/// One `render` job per shard of each expert's episodes, depending on that expert.
pub fn plan(a: &AugmentSection, f: &CampaignFile, ctx: &mut PlanCtx) {
    let stage = ctx.begin_stage("augment");
    let Some(Ok(cfg)) = f.collect.as_ref().map(expert_config) else {
        return;
    };
    let experts: Vec<(u32, TrainExpertParams)> = ctx
        .jobs_of::<TrainExpertParams>()
        .map(|(i, p)| (i, p.clone()))
        .collect();
    let shards = a.episodes.div_ceil(a.episodes_per_shard);
    for (e, p) in experts {
        for shard in 0..shards {
            let episodes = a
                .episodes_per_shard
                .min(a.episodes - shard * a.episodes_per_shard);
            let params = RenderParams {
                task: p.task.clone(),
                layout_seed: p.layout_seed,
                shard: shard as u64,
                episodes: episodes as usize,
                horizon: a.horizon as usize,
                width: a.resolution,
                height: a.resolution,
                cameras: a.cameras as usize,
                visual: a.visual,
                semantic: a.semantic,
                max_random_joints: a.max_random_joints as usize,
                action_noise: a.action_noise,
                action_mode: cfg.action_mode,
                seed: p.seed,
                zstd_level: a.zstd_level,
                expert_view: a.expert_view,
                // look pairs and per-step looks are visual randomization's: without it they are left out
                look_pairs: if a.visual { a.look_pairs as usize } else { 0 },
                look_change: if a.visual {
                    a.look_change
                } else {
                    LookChange::Episode
                },
                // without random looks there is nothing to jitter: written as before (absent)
                camera_jitter: a.camera_jitter || !a.visual,
            };
            ctx.add(
                stage,
                Job::Render(params),
                vec![e],
                ctx.default_attempts,
                None,
            );
        }
    }
    // the no-augmentation variant's shards: the same episodes without visual or semantic randomization
    if super::compress::needs_plain_renders(f) && (a.visual || a.semantic) {
        let randomized: Vec<(u32, RenderParams)> = ctx
            .jobs_of::<RenderParams>()
            .map(|(i, p)| (i, p.clone()))
            .collect();
        for (r, p) in randomized {
            let plain = RenderParams {
                visual: false,
                semantic: false,
                look_pairs: 0,
                look_change: LookChange::Episode,
                camera_jitter: true,
                ..p
            };
            let dep = ctx.jobs[r as usize].deps.clone();
            ctx.add(stage, Job::Render(plain), dep, ctx.default_attempts, None);
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::compile::spec::CampaignSpec;

    #[test]
    fn augment_zstd_level_is_checked() {
        let base = "[campaign]\nname = \"c\"\n[collect]\ntasks = [\"knob1_on\"]\ntrain_layouts = 1\n[augment]\n";
        let s = CampaignSpec::parse("c.toml", base).unwrap();
        assert_eq!(s.file.augment.as_ref().unwrap().zstd_level, 3);
        let e = CampaignSpec::parse("c.toml", &format!("{base}zstd_level = 25\n")).unwrap_err();
        assert_eq!(e.key.as_deref(), Some("augment.zstd_level"), "{e}");
    }

    #[test]
    fn look_change_reaches_the_render_jobs_and_needs_visual_randomization() {
        let base = "[campaign]\nname = \"c\"\n[collect]\ntasks = [\"knob1_on\"]\ntrain_layouts = 1\n[augment]\n";
        let renders = |text: &str| -> Vec<serde_json::Value> {
            let s = CampaignSpec::parse("c.toml", text).unwrap();
            let p = crate::compile::plan::plan(&s, text);
            p.jobs
                .iter()
                .filter(|j| j.kind == "render")
                .map(|j| serde_json::from_str(&j.params_json).unwrap())
                .collect()
        };
        // absent by default: the ids of earlier campaigns stay as they were
        let plain = renders(base);
        assert!(!plain.is_empty());
        assert!(plain.iter().all(|p| p.get("look_change").is_none()));
        let step = renders(&format!("{base}look_change = \"step\"\n"));
        assert!(step.iter().all(|p| p["look_change"] == "step"), "{step:?}");
        let e = CampaignSpec::parse(
            "c.toml",
            &format!("{base}look_change = \"step\"\nvisual = false\n"),
        )
        .unwrap_err();
        assert_eq!(e.key.as_deref(), Some("augment.look_change"), "{e}");
        let e =
            CampaignSpec::parse("c.toml", &format!("{base}look_change = \"frame\"\n")).unwrap_err();
        assert!(e.to_string().contains("look_change"), "{e}");
    }

    #[test]
    fn random_looks_keep_the_cameras_still_unless_asked() {
        let base = "[campaign]\nname = \"c\"\n[collect]\ntasks = [\"knob1_on\"]\ntrain_layouts = 1\n[augment]\n";
        let renders = |text: &str| -> Vec<serde_json::Value> {
            let s = CampaignSpec::parse("c.toml", text).unwrap();
            crate::compile::plan::plan(&s, text)
                .jobs
                .iter()
                .filter(|j| j.kind == "render")
                .map(|j| serde_json::from_str(&j.params_json).unwrap())
                .collect()
        };
        // off by default: written, so these shards are not taken for the jittered ones planned before the knob
        assert!(renders(base).iter().all(|p| p["camera_jitter"] == false));
        // asked for: absent, as the jittered shards were planned
        let on = renders(&format!("{base}camera_jitter = true\n"));
        assert!(on.iter().all(|p| p.get("camera_jitter").is_none()));
        // no random looks: nothing to jitter, planned as before
        let plain = renders(&format!("{base}visual = false\n"));
        assert!(plain.iter().all(|p| p.get("camera_jitter").is_none()));
    }
}
