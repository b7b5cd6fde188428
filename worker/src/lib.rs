//! The CACTI worker: the lease loop that runs jobs for a coordinator, the job kinds, and artifact transfer.

pub mod artifacts;
pub mod error;
pub mod jobs;
pub mod runtime;

pub use runtime::{Summary, WorkerConfig, run};

pub use cacti_proto::common::{init_logging, read_token, shutdown_signal};

pub mod bench;
