//! `[augment]`: how every accepted expert is replayed in randomized scenes and rendered.

use cacti_core::params::{ExpertView, LookChange};
use serde::{Deserialize, Serialize};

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
    #[serde(default, skip_serializing_if = "is_default")]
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
    #[serde(default, skip_serializing_if = "is_default")]
    pub look_change: LookChange,
    /// With visual randomization: whether a random look also moves each camera by up to 2 cm. Default false: the
    /// paper varies colour, texture and lighting, and training and evaluation cameras stay where the rig puts them.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub camera_jitter: bool,
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

fn is_default<T: Default + PartialEq>(v: &T) -> bool {
    *v == T::default()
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
