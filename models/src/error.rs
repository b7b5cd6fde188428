//! The crate's error type: what can go wrong while training, saving or loading a model.

use cacti_core::recipe::ConfigError;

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
    /// An encoder checkpoint that cannot be read at all (not safetensors, bad header).
    #[error("encoder checkpoint: {0}")]
    Checkpoint(String),
    /// One tensor of an encoder checkpoint is missing, unexpected, of the wrong shape or dtype.
    #[error("encoder checkpoint: tensor `{tensor}`: {problem}")]
    CheckpointTensor { tensor: String, problem: String },
    /// Frames or buffers handed to an encoder that do not fit it (sizes, lengths).
    #[error("encoder input: {0}")]
    EncoderInput(String),
    /// A MoCo hyperparameter out of range: the field and what is wrong.
    #[error("moco config: `{0}`: {1}")]
    MocoConfig(String, String),
    /// Bundled data (the photographs) that cannot be decoded.
    #[error("bundled data: {0}")]
    Data(String),
}
