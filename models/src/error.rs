//! The crate's error type: what can go wrong while training, saving or loading a model.

use crate::config::ConfigError;

/// Errors of the learning code.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("invalid config: {0}")]
    Config(#[from] ConfigError),
    #[error("simulator: {0}")]
    Sim(#[from] cacti_sim::SimError),
    #[error("policy weights: {0}")]
    Weights(String),
    #[error("every rollout of the batch failed (simulator errors); nothing to learn from")]
    NoSamples,
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    #[error("cancelled at iteration {0}")]
    Cancelled(usize),
    /// A tensor operation or a data check of stage 3-4 training failed.
    #[error("{0}")]
    Train(String),
}
