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
