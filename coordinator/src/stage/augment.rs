//! Stage 2, augment: every expert of [collect] replayed in randomized scenes and rendered, in shards of episodes
//! (`render` jobs, each depending on its expert; an expert the filter rejects has its shards filtered out).

use super::PlanCtx;
use super::collect::{TRAIN_EXPERT, expert_config};
use crate::spec::{CampaignFile, Seg, key_path};
use serde::{Deserialize, Serialize};
use serde_json::json;

/// Kind of the stage-2 jobs.
pub const RENDER: &str = "render";

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum ExpertView {
    #[default]
    Full,
    Nominal,
}

impl ExpertView {
    fn is_full(&self) -> bool {
        *self == ExpertView::Full
    }
}

/// How often visual randomization draws a new look: `episode` (one per episode, as the paper replays its
/// experts) or `step` (a fresh look every step, both cameras sharing it: as many looks as frames, so an encoder
/// trained on the shards cannot key its readings on an episode's colours).
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum LookChange {
    #[default]
    Episode,
    Step,
}

impl LookChange {
    fn is_episode(&self) -> bool {
        *self == LookChange::Episode
    }
}

/// Stage 2: every accepted expert replayed in randomized scenes and rendered, in shards of episodes.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AugmentSection {
    /// Episodes per (task, layout) (the paper: 50).
    #[serde(default = "default_episodes")]
    pub episodes: u32,
    /// Episodes per render job (one shard each).
    #[serde(default = "default_episodes_per_shard")]
    pub episodes_per_shard: u32,
    #[serde(default = "default_horizon")]
    pub horizon: u32,
    /// 1 (left), 2 (left and right: the paper's two views) or 3 (and ours over the layout's island, which sees
    /// its knobs and light switch about three times closer).
    #[serde(default = "default_cameras")]
    pub cameras: u32,
    /// Square frames of this many pixels (the paper: 224).
    #[serde(default = "default_resolution")]
    pub resolution: u32,
    /// Visual randomization: textures, colours, light, camera jitter.
    #[serde(default = "yes")]
    pub visual: bool,
    /// Semantic randomization: non-target joints set in their ranges (goals follow).
    #[serde(default = "yes")]
    pub semantic: bool,
    #[serde(default = "default_random_joints")]
    pub max_random_joints: u32,
    /// Standard deviation of the Gaussian noise added to each executed action.
    #[serde(default = "default_action_noise")]
    pub action_noise: f64,
    /// What the experts see during replay when semantic randomization moved non-target joints: `full` (the true
    /// state) or `nominal` (those joints at their start, as in the experts' training; scene and records unchanged).
    #[serde(default, skip_serializing_if = "ExpertView::is_full")]
    pub expert_view: ExpertView,
    /// zstd level the shards are compressed with (1..=19; 0 writes plain safetensors).
    #[serde(default = "default_zstd_level")]
    pub zstd_level: i32,
    /// With visual randomization: steps per episode also rendered under a second random look, as positive pairs
    /// for the in-domain MoCo encoder (the same scene in two looks), so its features follow the scene rather than
    /// its colours and textures. 0 (the default) is plain MoCo, as in the paper; the shipped campaigns say 10.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub look_pairs: u32,
    /// With visual randomization: a new look per `episode` (the default, the paper) or per `step`.
    #[serde(default, skip_serializing_if = "LookChange::is_episode")]
    pub look_change: LookChange,
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

fn default_zstd_level() -> i32 {
    3
}

fn default_episodes() -> u32 {
    50
}
fn default_episodes_per_shard() -> u32 {
    10
}
fn default_horizon() -> u32 {
    50
}
fn default_cameras() -> u32 {
    2
}
fn default_resolution() -> u32 {
    128
}
fn yes() -> bool {
    true
}
fn default_random_joints() -> u32 {
    // the paper randomizes up to 10 of 15 object DoFs; our kitchen has 9 jointed objects, one the target's
    8
}
fn default_action_noise() -> f64 {
    0.1
}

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
    // the simulator's name of the action space (`cacti_sim::ActionMode` as serialized; models tests they agree)
    let action_mode = json!(cfg.action_mode.sim_name());
    let experts = ctx.jobs_of_kind(TRAIN_EXPERT);
    let shards = a.episodes.div_ceil(a.episodes_per_shard);
    for e in experts {
        let p = ctx.params(e);
        for shard in 0..shards {
            let episodes = a
                .episodes_per_shard
                .min(a.episodes - shard * a.episodes_per_shard);
            let mut params = json!({
                "task": p["task"], "layout_seed": p["layout_seed"], "shard": shard, "episodes": episodes,
                "horizon": a.horizon, "width": a.resolution, "height": a.resolution, "cameras": a.cameras,
                "visual": a.visual, "semantic": a.semantic, "max_random_joints": a.max_random_joints,
                "action_noise": a.action_noise, "action_mode": action_mode, "seed": p["seed"],
                "zstd_level": a.zstd_level,
            });
            if a.visual && a.look_pairs > 0 {
                // absent means none: the ids of campaigns written before this field stay as they were
                params["look_pairs"] = json!(a.look_pairs);
            }
            if a.visual && a.look_change != LookChange::Episode {
                // absent means `episode`: the ids of campaigns written before this field stay as they were
                params["look_change"] = json!(a.look_change);
            }
            if a.expert_view != ExpertView::Full {
                // absent means `full`: the ids of campaigns written before this field stay as they were
                params["expert_view"] = json!(a.expert_view);
            }
            let params = params.to_string();
            ctx.add_job(stage, RENDER, params, vec![e], ctx.default_attempts, None);
        }
    }
    // the no-augmentation variant's shards: the same episodes without visual or semantic randomization
    if super::compress::needs_plain_renders(f) && (a.visual || a.semantic) {
        let randomized = ctx.jobs_of_kind(RENDER);
        for r in randomized {
            let mut p = ctx.params(r);
            p["visual"] = false.into();
            p["semantic"] = false.into();
            if let Some(o) = p.as_object_mut() {
                o.remove("look_pairs");
                o.remove("look_change");
            }
            let dep = ctx.jobs[r as usize].deps.clone();
            ctx.add_job(
                stage,
                RENDER,
                p.to_string(),
                dep,
                ctx.default_attempts,
                None,
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::spec::CampaignSpec;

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
            let p = crate::plan::plan(&s, text);
            p.jobs
                .iter()
                .filter(|j| j.kind == super::RENDER)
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
}
