//! Where training rows come from: a shard's rows ([`Rows`]), the source of shards ([`RowSource`]), and the
//! validation split of whole episodes.

use crate::error::ModelError;
use crate::rng::mix;

/// Rows of one shard: features `x [n, in_dim]`, clean expert actions `y [n, act_dim]`, episode index per row.
#[derive(Clone, Debug, Default)]
pub struct Rows {
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub episode: Vec<u32>,
}

impl Rows {
    pub fn len(&self) -> usize {
        self.episode.len()
    }
    pub fn is_empty(&self) -> bool {
        self.episode.is_empty()
    }
}

/// The training set as shards that load on demand.
pub trait RowSource {
    fn shards(&self) -> usize;
    fn load(&self, shard: usize) -> Result<Rows, ModelError>;
    /// The feature columns that are embeddings (`BcConfig::embedding_noise` perturbs these); none by default.
    fn embedding_columns(&self) -> std::ops::Range<usize> {
        0..0
    }
    /// The feature columns that are simulator state (`BcConfig::state_noise` perturbs these); none by default.
    fn state_columns(&self) -> std::ops::Range<usize> {
        0..0
    }
}

/// Whether an episode of a shard belongs to the validation split (a hash of both, so whole episodes move).
pub fn is_validation(shard: usize, episode: u32, seed: u64, fraction: f64) -> bool {
    let h = mix(&[seed, 0x7a1d, shard as u64, episode as u64]);
    ((h >> 11) as f64 / (1u64 << 53) as f64) < fraction
}
