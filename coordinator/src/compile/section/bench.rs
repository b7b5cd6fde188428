//! `[bench]`: DAGs of synthetic jobs for exercising and measuring the scheduler.

pub use cacti_core::params::BenchWork;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BenchSection {
    /// Varies every job id: the same file with another seed is a new set of jobs.
    #[serde(default)]
    pub seed: u64,
    pub stages: Vec<BenchStage>,
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Hash, Default)]
#[serde(rename_all = "snake_case")]
pub enum DepPattern {
    /// Job i depends on job i mod n of each named stage.
    #[default]
    Each,
    /// Every job depends on every job of each named stage (fan-in).
    All,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BenchStage {
    pub name: String,
    pub count: u64,
    #[serde(default = "default_work")]
    pub work: BenchWork,
    #[serde(default)]
    pub duration_ms: u64,
    /// Probability that one attempt fails (retryably); drawn deterministically from (job id, attempt).
    #[serde(default)]
    pub fail_prob: f64,
    #[serde(default)]
    pub depends_on: Vec<String>,
    #[serde(default)]
    pub deps: DepPattern,
    /// Each job writes an artifact of this many bytes; dependents download and verify it.
    #[serde(default)]
    pub artifact_bytes: u64,
    /// Gate: a job is accepted iff its result's `score` (uniform in [0, 1), drawn from its id) is >= this.
    #[serde(default)]
    pub gate_min_score: Option<f64>,
    #[serde(default)]
    pub max_attempts: Option<u32>,
}

fn default_work() -> BenchWork {
    BenchWork::Sleep
}
