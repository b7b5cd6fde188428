//! `train_encoder` (stage 3), and the encoder as every job that applies one names it.

use crate::learn::MocoConfig;
use serde::{Deserialize, Serialize};

/// An encoder architecture (`cacti_models::encoder` holds each one's layers).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Arch {
    /// Ours, for CPU fleets: a stride-4 4x4 patchify stem (3 -> 32) and three stride-2 3x3 stages
    /// (32 -> 48 -> 96 -> 256), each conv + batch norm + ReLU, then global average pooling: 256 dims,
    /// about 11 M multiply-adds a frame at 128 x 128.
    Small,
    /// torchvision's ResNet-18 without its final layer: 512 dims.
    Resnet18,
    /// Ours, for reading where things are: the small encoder's stem, three 3x3 stages, then 64 keypoint maps and
    /// a spatial softmax (each map's expected (x, y) in [-1, 1], as Levine et al. 2016 and robomimic): 128 dims,
    /// about 9 M multiply-adds a frame at 64 x 64.
    Keypoints,
}

impl Arch {
    pub const ALL: [Arch; 3] = [Arch::Small, Arch::Resnet18, Arch::Keypoints];

    /// Output size (`cacti_models` tests that its layers give this).
    pub fn dim(self) -> usize {
        match self {
            Arch::Small => 256,
            Arch::Resnet18 => 512,
            Arch::Keypoints => 128,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Arch::Small => "small",
            Arch::Resnet18 => "resnet18",
            Arch::Keypoints => "keypoints",
        }
    }

    pub fn parse(s: &str) -> Option<Arch> {
        Arch::ALL.into_iter().find(|a| a.name() == s)
    }

    /// Units a fine-tuning can train, counting from the stem: the stem, then each stage (small: 3; keypoints: 4)
    /// or residual block (resnet18: 8). `cacti_models` tests that its layers have this many.
    pub fn units(self) -> usize {
        match self {
            Arch::Small => 4,
            Arch::Resnet18 => 9,
            Arch::Keypoints => 5,
        }
    }

    /// Smallest input height and width.
    pub fn min_input(self) -> usize {
        match self {
            Arch::Small | Arch::Keypoints => 32,
            Arch::Resnet18 => 64,
        }
    }
}

impl std::fmt::Display for Arch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Where an encoder's weights come from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "lowercase")]
pub enum WeightsParams {
    /// Frozen seeded random weights.
    Random { seed: u64 },
    /// Trained in the campaign: the job's `encoder` input artifact.
    Trained,
    /// A safetensors checkpoint at an object-store URL (checked against `sha256` when given).
    Pretrained {
        uri: String,
        #[serde(default)]
        sha256: Option<String>,
    },
}

/// The encoder a job applies.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderParams {
    /// The campaign's name for this encoder.
    pub name: String,
    pub arch: Arch,
    pub weights: WeightsParams,
}

/// What an encoder trains on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    /// The campaign's rendered shards (the job's `shard` inputs): MoCo in-domain.
    Shards,
    /// The bundled natural photographs: MoCo out-of-domain.
    Photos,
    /// The campaign's rendered shards, each frame with the simulator state of its step: a supervised in-domain
    /// encoder (the head regresses the state) instead of MoCo.
    State,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainEncoderParams {
    pub name: String,
    pub arch: Arch,
    pub source: Source,
    /// Frames to train on (sampled without replacement across shards; photo crops for `photos`).
    pub frames: usize,
    /// Side of the photo crops (`photos` only; shards keep their resolution).
    pub resolution: usize,
    pub seed: u64,
    pub moco: MocoConfig,
    /// Fine-tuning: MoCo starts from this encoder's weights (an earlier encoder of the campaign, whose checkpoint
    /// is an input, or pretrained weights) instead of random ones.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<EncoderParams>,
}
