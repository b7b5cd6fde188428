//! The coordinator's typed errors and their one mapping to gRPC status codes.

use crate::spec::SpecError;
use crate::store::StoreError;

#[derive(Debug, thiserror::Error)]
pub enum CoordError {
    #[error("invalid campaign: {0}")]
    Spec(#[from] SpecError),
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    #[error("{what} `{id}` not found")]
    NotFound { what: &'static str, id: String },
    #[error("{0}")]
    Store(#[from] StoreError),
    #[error("the coordinator is shutting down")]
    ShuttingDown,
}

impl From<CoordError> for tonic::Status {
    fn from(e: CoordError) -> Self {
        match &e {
            CoordError::Spec(_) | CoordError::InvalidArgument(_) => {
                tonic::Status::invalid_argument(e.to_string())
            }
            CoordError::NotFound { .. } => tonic::Status::not_found(e.to_string()),
            CoordError::Store(_) => tonic::Status::internal(e.to_string()),
            CoordError::ShuttingDown => tonic::Status::unavailable(e.to_string()),
        }
    }
}
