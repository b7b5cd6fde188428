//! `render` (stage 2): one shard of an accepted expert's episodes replayed in randomized scenes and rendered.

use super::is_default;
use crate::action::ActionMode;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderParams {
    pub task: String,
    pub layout_seed: u64,
    /// The shard's index among its (task, layout)'s shards.
    pub shard: u64,
    pub episodes: usize,
    pub horizon: usize,
    pub width: u32,
    pub height: u32,
    pub cameras: usize,
    /// Visual randomization: textures, colours, light, camera jitter.
    pub visual: bool,
    /// Semantic randomization: non-target joints set in their ranges.
    pub semantic: bool,
    pub max_random_joints: usize,
    /// Standard deviation of the Gaussian noise added to each executed action.
    pub action_noise: f64,
    pub action_mode: ActionMode,
    /// The expert's seed (the shard's episode seeds derive from it).
    pub seed: u64,
    /// zstd level of the written shard (0: plain safetensors).
    #[serde(default)]
    pub zstd_level: i32,
    /// What the expert is shown when semantic randomization moved non-target joints.
    #[serde(default, skip_serializing_if = "is_default")]
    pub expert_view: ExpertView,
    /// Steps per episode (evenly spaced) rendered again under a second random look: MoCo's positive pairs.
    #[serde(default, skip_serializing_if = "is_default")]
    pub look_pairs: usize,
    /// How often visual randomization draws a new look: once per episode (the paper), or every step.
    #[serde(default, skip_serializing_if = "is_default")]
    pub look_change: LookChange,
    /// Whether a random look also moves the cameras (up to 2 cm). Absent means yes: the shards planned before this
    /// field had jittered cameras, and their ids stay as they were.
    #[serde(default = "super::yes", skip_serializing_if = "super::is_true")]
    pub camera_jitter: bool,
}

impl RenderParams {
    /// Whether the shard was rendered with visual and semantic randomization as `[augment]` asks (`visual`,
    /// `semantic`), rather than as the plain shard set of the no-augmentation variants.
    pub fn randomized_as(&self, visual: bool, semantic: bool) -> bool {
        self.visual == visual && self.semantic == semantic
    }
}

/// When a shard's episodes change looks. `Episode`: one look per episode, as the paper replays its experts.
/// `Step`: a fresh look every step (every camera shares it), so an encoder trained on the shard sees as many
/// looks as frames and cannot tell an episode by its colours; the physics and records are the same.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LookChange {
    #[default]
    Episode,
    Step,
}

/// The observation an expert acts on during replay. Stage-1 experts were trained in the nominal arrangement, where
/// every non-target joint rests at its start; shown joints moved away from it (inputs they never saw vary), they
/// fail almost always. `Nominal` shows them the start values of the joints the randomization moved (the scene, the
/// physics and the recorded states keep the moved joints); `Full` shows the true state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ExpertView {
    #[default]
    Full,
    Nominal,
}
