//! `[compress]`: the encoders (architecture, where their weights come from, their training) and how embeddings
//! are stored.

pub use cacti_core::params::Dtype;
use cacti_core::params::{Arch, EncoderParams, Pool, WeightsParams};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CompressSection {
    /// Storage type of the embeddings (f16 halves their size).
    #[serde(default)]
    pub dtype: Dtype,
    /// Frames per encoder call in `embed` jobs.
    #[serde(default = "default_batch")]
    pub batch: u32,
    /// zstd level of the embedding shards (0: plain safetensors).
    #[serde(default)]
    pub zstd_level: i32,
    pub encoders: Vec<EncoderSection>,
    /// With `[collect] demonstrations`: `[[exec]]` stages (each `after = "collect"`) whose outputs are augmented
    /// copies of the imported episodes (`cacti-demo-v1` files named `demo-*`), embedded beside the imported ones
    /// for the policies.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub demos_from: Vec<String>,
    /// What each encoder training needs of its worker (a mixed fleet places them on the machines that have it);
    /// placement only: no job id changes with them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpus: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub memory_gb: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gpus: Option<u32>,
}

fn default_batch() -> u32 {
    64
}
fn default_frames() -> u32 {
    20_000
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Weights {
    /// Frozen seeded random weights.
    Random,
    /// MoCo v2 on frames of the campaign's accepted shards (in-domain).
    Moco,
    /// MoCo v2 on the natural photographs bundled with the workers (out-of-domain, never kitchen frames).
    Photos,
    /// A safetensors checkpoint at `pretrained` (torchvision names for resnet18).
    Pretrained,
    /// Supervised on the campaign's accepted shards: a head regresses the simulator state of each frame's step
    /// from the encoder's features (in-domain with privileged labels, not in the paper; MoCo's `moco` fields set
    /// its optimizer and augmentations, without flips).
    State,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EncoderSection {
    pub name: String,
    pub arch: String,
    pub weights: Weights,
    #[serde(default)]
    pub seed: u64,
    /// Object-store URL of the checkpoint (`weights = "pretrained"`).
    #[serde(default)]
    pub pretrained: Option<String>,
    #[serde(default)]
    pub pretrained_sha256: Option<String>,
    /// Frames MoCo trains on.
    #[serde(default = "default_frames")]
    pub frames: u32,
    /// Side of the photo crops (`photos`; default: the augment resolution).
    #[serde(default)]
    pub resolution: Option<u32>,
    /// MoCo's frames come from the first N training layouts (default: the smallest of `[train] train_layouts`).
    #[serde(default)]
    pub layouts: Option<u32>,
    /// Overrides of MoCo fields (queue, momentum, temperature, epochs, batch, lr, ...).
    #[serde(default)]
    pub moco: toml::Table,
    /// Cross-fitting (encoders trained on the shards, `weights = "moco"` or `"state"`): the encoder trains on the
    /// first N shards of every (task, layout) only, and every policy on it trains on the other shards, so the
    /// policy learns from the encoder's readings of episodes and looks it never saw, as at evaluation. Default:
    /// both use every shard.
    #[serde(default)]
    pub own_shards: Option<u32>,
    /// Fine-tuning: MoCo starts from the weights of this earlier encoder of the list (trained by the campaign, or
    /// pretrained) instead of random ones, e.g. an out-of-domain encoder continued on the campaign's frames.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<String>,
    /// The unit whose output is embedded, counting the stem as 1 (default: the last; efficientnet_lite0: 17 is
    /// the last MBConv block, 18 the head).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layer: Option<u32>,
    /// How that unit's map becomes the vector: `average`, `grid2`, `grid4` or `spatial_softmax` (default: the
    /// architecture's own: spatial softmax for keypoints, the average otherwise).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pool: Option<Pool>,
}

impl EncoderSection {
    pub fn trained(&self) -> bool {
        matches!(
            self.weights,
            Weights::Moco | Weights::Photos | Weights::State
        )
    }

    /// The encoder as the jobs that apply it name it (validated: `arch` is known, a pretrained encoder has its URL).
    pub fn params(&self) -> EncoderParams {
        let weights = match self.weights {
            Weights::Random => WeightsParams::Random { seed: self.seed },
            Weights::Moco | Weights::Photos | Weights::State => WeightsParams::Trained,
            Weights::Pretrained => WeightsParams::Pretrained {
                uri: self.pretrained.clone().unwrap_or_default(),
                sha256: self.pretrained_sha256.clone(),
            },
        };
        EncoderParams {
            name: self.name.clone(),
            arch: self.arch(),
            weights,
            layer: self.layer.map(|l| l as usize),
            pool: self.pool,
        }
    }

    /// The architecture (validated to be one the workers know; the small encoder otherwise).
    pub fn arch(&self) -> Arch {
        Arch::parse(&self.arch).unwrap_or(Arch::Small)
    }
}
