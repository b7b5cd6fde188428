//! The campaign file's TOML shape: one type per section, unknown keys refused, defaults as functions. The
//! file-level sections (`[campaign]`, `[storage]`, `[retry]`) are here, each stage's in its own module. Nothing
//! here validates (that is `spec`) or plans (`plan`, `stage`).
//!
//! The campaign id hashes the parsed file's JSON: a section or field added later must not serialize when absent
//! (`skip_serializing_if`), or every existing campaign's id would change.

pub mod augment;
pub mod bench;
pub mod collect;
pub mod compress;
pub mod eval;
pub mod exec;
pub mod train;

#[cfg(test)]
mod doc_keys;

pub use augment::AugmentSection;
pub use bench::{BenchSection, BenchStage, BenchWork, DepPattern};
pub use collect::{CollectSection, Preset};
pub use compress::{CompressSection, EncoderSection, Weights};
pub use eval::{EvalSection, TrainLooks};
pub use exec::{ExecSection, GateSection, JobsMode, JobsSection};
use serde::{Deserialize, Serialize};
pub use train::{TrainSection, VariantSection};

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CampaignFile {
    pub campaign: CampaignSection,
    #[serde(default)]
    pub storage: Option<StorageSection>,
    #[serde(default)]
    pub retry: RetrySection,
    #[serde(default)]
    pub collect: Option<CollectSection>,
    #[serde(default)]
    pub augment: Option<AugmentSection>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub compress: Option<CompressSection>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train: Option<TrainSection>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eval: Option<EvalSection>,
    #[serde(default)]
    pub bench: Option<BenchSection>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub exec: Vec<ExecSection>,
}

impl CampaignFile {
    /// Whether stage 1 is recorded demonstrations (`[collect] demonstrations`): stages 3 to 5 are then planned on
    /// demo files (`stage::recorded`), not on rendered shards.
    pub fn recorded(&self) -> bool {
        self.collect
            .as_ref()
            .is_some_and(|c| c.demonstrations.is_some())
    }
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CampaignSection {
    pub name: String,
    #[serde(default)]
    pub description: String,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StorageSection {
    /// Object store URL for this campaign's artifacts: `file:///abs/dir`, `file://./rel/dir`, `s3://bucket/prefix`,
    /// `memory://`. Absent: the coordinator's default store.
    pub artifacts: String,
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RetrySection {
    #[serde(default = "default_max_attempts")]
    pub max_attempts: u32,
    #[serde(default = "default_backoff_initial_ms")]
    pub backoff_initial_ms: u64,
    #[serde(default = "default_backoff_max_ms")]
    pub backoff_max_ms: u64,
}

fn default_max_attempts() -> u32 {
    3
}
fn default_backoff_initial_ms() -> u64 {
    1_000
}
fn default_backoff_max_ms() -> u64 {
    60_000
}

impl Default for RetrySection {
    fn default() -> Self {
        Self {
            max_attempts: default_max_attempts(),
            backoff_initial_ms: default_backoff_initial_ms(),
            backoff_max_ms: default_backoff_max_ms(),
        }
    }
}
