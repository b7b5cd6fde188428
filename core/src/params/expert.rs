//! `train_expert` (stage 1): NPG on one (task, layout, seed) from simulator state.

use crate::recipe::ExpertConfig;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainExpertParams {
    /// A task of [`crate::catalog::TASKS`].
    pub task: String,
    pub layout_seed: u64,
    pub seed: u64,
    /// The recipe, with the campaign's overrides applied.
    pub config: ExpertConfig,
}
