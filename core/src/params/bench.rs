//! `bench.*`: synthetic jobs for exercising and measuring the scheduler.

use serde::{Deserialize, Serialize};

/// What a bench job does for its duration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BenchWork {
    /// Nothing: measures the scheduler alone.
    Noop,
    /// Sleeps.
    Sleep,
    /// Spins one core.
    Busy,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct BenchParams {
    /// The campaign's seed: draws of injected failures differ between campaigns.
    pub seed: u64,
    /// The bench stage's name and the job's index in it.
    pub stage: String,
    pub index: u64,
    pub duration_ms: u64,
    /// Probability that an attempt fails (deterministic in the job id and attempt).
    pub fail_prob: f64,
    /// Size of the artifact the job writes (0: none).
    pub artifact_bytes: u64,
}
