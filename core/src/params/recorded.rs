//! Stages 3 to 5 on recorded demonstrations (`[collect] demonstrations`): `embed_demos` puts one stage-1 job's
//! (or one augmentation job's) demo files through one frozen encoder, and `eval_offline` scores a policy's
//! actions on the held-out recorded episodes (there is no simulator to roll it out in).

use super::embed::Dtype;
use super::encoder::EncoderParams;
use serde::{Deserialize, Serialize};

/// Artifact name prefixes of recorded episodes: the episodes the policies learn from, and those held out for the
/// offline evaluation (`[collect] held_out_every`). An augmentation stage's copies keep their source's prefix.
pub const DEMO_PREFIX: &str = "demo-";
pub const HELD_OUT_PREFIX: &str = "heldout-";

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EmbedDemosParams {
    pub encoder: EncoderParams,
    /// The stage whose job made the demo files (`collect` for the import, else an `[[exec]]` stage) and the
    /// job's index in it: carried into the result and the shard's metadata.
    pub from: String,
    pub index: u32,
    /// The side the encoder was trained at: frames of another size are refused (`None`: any size, for encoders
    /// not trained by the campaign).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resolution: Option<usize>,
    pub dtype: Dtype,
    pub batch: usize,
    pub zstd_level: i32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalOfflineParams {
    /// The campaign's name for the variant whose policy is scored.
    pub variant: String,
    /// The encoder whose held-out embedding shards it reads.
    pub encoder: String,
}
