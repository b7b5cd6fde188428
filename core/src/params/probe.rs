//! `probe` (after stage 3): a ridge probe of the object DoFs from one encoder's embeddings, fitted on some episodes
//! and scored on others, across and within episodes: the cheap measure of whether a policy on the encoder can work.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProbeParams {
    /// The campaign's name for the encoder (its `embed` jobs are the probe's inputs).
    pub encoder: String,
    /// Whether the embeddings are of the randomized shards.
    pub augmented: bool,
    /// At most this many rows are read (every k-th step of each episode, k the smallest that fits).
    pub max_rows: usize,
    /// Every this-many-th episode (by a hash of its shard and index) is scored; the others are fitted.
    pub test_every: u64,
}
