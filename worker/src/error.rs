//! The worker's typed errors.

#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error("invalid coordinator address `{url}`: {detail}")]
    BadAddress { url: String, detail: String },
    #[error("coordinator refused: {0}")]
    Refused(tonic::Status),
    #[error("artifact {what}: {detail}")]
    Artifact { what: String, detail: String },
    #[error("{0}")]
    Config(String),
}

/// How a job ended when it did not succeed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JobError {
    /// Worth another attempt (a transient fault, an injected failure, a lost input).
    #[error("{0}")]
    Retryable(String),
    /// Will fail the same way again (bad parameters, unknown kind).
    #[error("{0}")]
    Fatal(String),
    /// The lease was revoked or the worker is stopping; nothing is reported.
    #[error("cancelled")]
    Cancelled,
}
