//! `eval` (stage 5): closed-loop rollouts of one policy on a slice of (task, layout) pairs.

use super::encoder::EncoderParams;
use crate::action::ActionMode;
use serde::{Deserialize, Serialize};

/// One (task, layout) an evaluation rolls out on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pair {
    pub task: String,
    pub layout_seed: u64,
}

/// Which layouts an evaluation job's pairs are of.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    /// The policy's training layouts.
    Train,
    /// Layouts no expert, shard or policy saw: the test set.
    HeldOut,
    /// Other unseen layouts, for choosing recipes (`[eval] validation_layouts`), so the held-out layouts stay a
    /// test set.
    Validation,
}

impl Split {
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::HeldOut => "held_out",
            Split::Validation => "validation",
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalParams {
    pub variant: String,
    /// Training layouts per task of the policy (the row of the scaling sweep).
    pub train_layouts: usize,
    pub split: Split,
    pub pairs: Vec<Pair>,
    /// Episodes per pair.
    pub episodes: usize,
    pub seed: u64,
    /// The variant's encoder (`null` for the policies that read the simulator).
    #[serde(default)]
    pub encoder: Option<EncoderParams>,
    pub width: u32,
    pub height: u32,
    pub cameras: usize,
    pub horizon: usize,
    pub action_mode: ActionMode,
    /// Colour, lighting and texture re-sampled every episode.
    pub randomize_visuals: bool,
    /// Whether this job records its first episodes' frames for the report.
    pub record: bool,
    /// Whether a random look also moves the cameras, as in the policy's shards. Absent means yes, as for the
    /// evaluations planned before this field.
    #[serde(default = "super::yes", skip_serializing_if = "super::is_true")]
    pub camera_jitter: bool,
}
