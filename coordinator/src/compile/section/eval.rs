//! `[eval]`: how every policy is rolled out on its training layouts and on held-out ones.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EvalSection {
    /// Episodes per (task, training layout) of the policy (the paper: 10 at Sim-10/50, 5 at Sim-100).
    #[serde(default = "default_episodes")]
    pub episodes: u32,
    /// Episodes per (task, held-out layout).
    #[serde(default = "default_episodes")]
    pub held_out_episodes: u32,
    /// (task, layout) pairs per eval job.
    #[serde(default = "default_pairs")]
    pub pairs_per_job: u32,
    #[serde(default)]
    pub seed: u64,
    /// Looks on the training layouts: `as_trained` (default: random looks for a policy trained on randomized
    /// shards, canonical for `augmentation = false`) or `canonical` for every variant (a diagnostic: it separates a
    /// policy's failure under random looks from its failure in closed loop).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train_looks: Option<TrainLooks>,
    /// Validation layouts per task (the first N seeds of the validation range, `cacti_core::catalog::
    /// VALIDATION_SEEDS`), evaluated like the held-out ones: choose recipes by these, and report the held-out
    /// layouts as the test set. Default 0.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub validation_layouts: u32,
    /// The first seed of the held-out layouts (default: the start of the held-out range,
    /// `cacti_core::catalog::HELD_OUT_SEEDS`); a user may evaluate any seeds that are neither training nor
    /// validation layouts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub held_out_first_seed: Option<u64>,
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

impl EvalSection {
    /// The first held-out seed.
    pub fn held_out_start(&self) -> u64 {
        self.held_out_first_seed
            .unwrap_or(cacti_core::catalog::HELD_OUT_SEEDS.start)
    }
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum TrainLooks {
    AsTrained,
    Canonical,
}

fn default_episodes() -> u32 {
    10
}
fn default_pairs() -> u32 {
    6
}
