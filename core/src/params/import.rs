//! `import_demos` (stage 1 from recorded data): the episodes of a LeRobot dataset become stage-1 artifacts, each
//! checked (shapes, finite values, lengths); bad episodes are refused by name, the rest keep their lineage to the
//! source file and its hash.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Which of the dataset's features are what the campaign calls cameras, state and action.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemoKeys {
    /// The campaign's camera name -> the dataset's image feature (`left = "observation.images.cam_high"`).
    pub cameras: BTreeMap<String, String>,
    /// The dataset's proprioception feature (float vector).
    pub state: String,
    /// The dataset's action feature (float vector).
    pub action: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImportDemosParams {
    /// A LeRobot dataset: a local directory, `file:///abs/dir` or `s3://bucket/prefix`.
    pub source: String,
    pub keys: DemoKeys,
    /// Every this-many-th episode of each task (in the dataset's order) is held out for the offline evaluation
    /// (`heldout-*` artifacts); 0 holds none out.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub held_out_every: u32,
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}
