//! Content-addressed artifacts in an object store (`file://`, `s3://`, `memory://`): `cacti_proto::artifacts`, the
//! one client both the worker and the coordinator use; its errors become `WorkerError::Artifact`.

pub use cacti_proto::artifacts::{ArtifactError, Artifacts, InputFile, sha256_hex};

impl From<ArtifactError> for crate::error::WorkerError {
    fn from(e: ArtifactError) -> Self {
        crate::error::WorkerError::Artifact {
            what: e.what,
            detail: e.detail,
        }
    }
}
