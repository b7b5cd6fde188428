//! `[train]`: the behaviour-cloning policies (the variants, what each reads, the BC recipe, the scaling sweep).

pub use cacti_core::params::{Episodes, Estimate, Filter, FineTuneParams, Input};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrainSection {
    /// The scaling sweep: one policy per entry, on the first N training layouts of every task (default: all).
    #[serde(default)]
    pub train_layouts: Option<Vec<u32>>,
    #[serde(default)]
    pub seed: u64,
    /// Which recorded episodes the policies learn from: `successful` (the expert solved the task in them, by the
    /// reference rule) or `all`.
    #[serde(default)]
    pub episodes: Episodes,
    /// Overrides of the BC fields (hidden, epochs, batch, lr, weight_decay, warmup, final_lr_frac, val_fraction,
    /// buffer_mb, log_sigma_init, embedding_noise, state_noise).
    #[serde(default)]
    pub bc: toml::Table,
    pub variants: Vec<VariantSection>,
    /// What each policy training needs of its worker (placement only: no job id changes with them).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpus: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub memory_gb: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gpus: Option<u32>,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct VariantSection {
    pub name: String,
    #[serde(default)]
    pub input: Input,
    /// A `[[compress.encoders]]` name (embedding variants; for `fine-tuned`, the encoder it starts from).
    #[serde(default)]
    pub encoder: Option<String>,
    /// `fine-tuned` only: `last_units` (the encoder's last units that train; absent: all) and `encoder_lr` (the
    /// encoder's peak learning rate, default 1e-4). Absent: those defaults.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fine_tune: Option<FineTuneParams>,
    /// Train on the randomized shards (true) or on shards rendered without visual and semantic randomization.
    #[serde(default = "yes")]
    pub augmentation: bool,
    /// Overrides of the BC fields for this variant alone.
    #[serde(default)]
    pub bc: toml::Table,
    /// Leave out each (task, layout)'s first N shards: a policy on the same episodes as one whose cross-fitted
    /// encoder trained on those shards (`own_shards = N`), to tell what the cross-fitting's smaller share of the
    /// data costs from what the frames cost. 0 (the default) trains on every shard the variant reads.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub skip_shards: u32,
    /// `estimated-state` only: which object DoFs come from the cameras, `all` (the default) or `target` (the
    /// task's joint; the others at their goals in the context, where the objects the task does not name start):
    /// an ablation that tells what the cameras' noise on the other joints costs.
    #[serde(default, skip_serializing_if = "is_default")]
    pub estimate: Estimate,
    /// `estimated-state` only: `ema` smooths the cameras' estimate along each episode (a moving average per
    /// DoF, its gain fitted on the policy's training episodes, in training and in evaluation alike); `contact`
    /// filters it with a Kalman filter per DoF that starts at the task's start and lets a joint move while the
    /// hand is at its handle (its noises fitted likewise); `none` (the default) reads each frame on its own.
    #[serde(default, skip_serializing_if = "is_default")]
    pub filter: Filter,
    /// `estimated-state` only: the calibration also reads, per joint, the value that would put its handle at the
    /// hand and how near the hand is to it (the robot's proprioception and the kitchen's geometry), so the fit can
    /// rely on the hand where it hides the joint from the cameras. Default false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub grasp: bool,
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

fn is_default<T: Default + PartialEq>(v: &T) -> bool {
    *v == T::default()
}

fn yes() -> bool {
    true
}

impl TrainSection {
    /// The sweep's sizes, smallest first.
    /// `all`: `[collect] train_layouts`, the sweep's size when it names none.
    pub fn layouts(&self, all: u32) -> Vec<u32> {
        let mut v = self.train_layouts.clone().unwrap_or_else(|| vec![all]);
        v.sort_unstable();
        v.dedup();
        v
    }
}
