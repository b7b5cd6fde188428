//! `[collect]`: the stage-1 experts, their recipe and the 90% filter.

use serde::{Deserialize, Serialize};

/// Stage 1: one NPG expert per (task, training layout, seed), kept iff its evaluation success passes the filter.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CollectSection {
    /// Task names (`knob1_on`, ...); absent: all 18.
    #[serde(default)]
    pub tasks: Option<Vec<String>>,
    /// Training layouts per task: the first N seeds of the training range (not with `demonstrations`).
    #[serde(default)]
    pub train_layouts: u32,
    /// Held-out layouts per task (the first N seeds of the held-out range), kept for evaluation; not trained on.
    #[serde(default)]
    pub heldout_layouts: u32,
    /// Experts trained per (task, layout), with different seeds.
    #[serde(default = "default_seeds")]
    pub seeds: u32,
    /// Base recipe: `reference` (mjrl NPG with CACTI's settings) or `fast` (scripted demos + BC + NPG).
    #[serde(default)]
    pub preset: Preset,
    /// The 90% filter: an expert is accepted iff its evaluation success is at least this.
    #[serde(default = "default_success_filter")]
    pub success_filter: f64,
    #[serde(default)]
    pub max_attempts: Option<u32>,
    /// Overrides of any expert-recipe field on top of the preset (see `cacti_core::recipe::ExpertConfig`).
    #[serde(default)]
    pub npg: toml::Table,
    /// Recorded demonstrations instead of experts: a LeRobot dataset (a directory, `file:///...` or `s3://...`),
    /// whose episodes become the stage's artifacts (with `[collect.keys]` naming its cameras, state and action).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub demonstrations: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub keys: Option<cacti_core::params::DemoKeys>,
    /// With `demonstrations`: every this-many-th episode of each task is held out of training, for the offline
    /// evaluation (default 5, a fifth; 0 holds none out).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub held_out_every: Option<u32>,
}

/// `[collect] held_out_every` when the section leaves it out.
pub const DEFAULT_HELD_OUT_EVERY: u32 = 5;

impl CollectSection {
    /// Every how-many-th recorded episode of each task is held out (0: none).
    pub fn held_out_every(&self) -> u32 {
        self.held_out_every.unwrap_or(DEFAULT_HELD_OUT_EVERY)
    }
}

fn default_seeds() -> u32 {
    1
}
fn default_success_filter() -> f64 {
    0.90
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    #[default]
    Reference,
    Fast,
}
