//! `embed` (stage 3): one episode shard through one frozen encoder.

use super::encoder::EncoderParams;
use serde::{Deserialize, Serialize};

/// Storage type of the embeddings (f16 halves their size).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Dtype {
    #[default]
    F16,
    F32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EmbedParams {
    pub encoder: EncoderParams,
    /// Where the shard comes from (also in its metadata): carried into the result.
    pub task: String,
    pub layout_seed: u64,
    pub shard: u64,
    /// Whether the shard was rendered with visual and semantic randomization.
    pub augmented: bool,
    pub dtype: Dtype,
    /// Frames per encoder call.
    #[serde(default = "default_batch")]
    pub batch: usize,
    #[serde(default)]
    pub zstd_level: i32,
}

fn default_batch() -> usize {
    64
}
