//! CACTI's learning code; it knows nothing of gRPC or SQLite. Stage 1 (Collect): NPG experts as
//! in mjrl with CACTI's settings, on hand-written f64 kernels (measured faster than candle for
//! these tiny networks, see `tests/kernels.rs`), with optional demo-augmented initialisation
//! from the simulator's scripted controllers.

pub mod adam;
pub mod baseline;
pub mod bc;
pub mod bench;
pub mod cg;
pub mod config;
pub mod error;
pub mod expert;
pub mod mlp;
pub mod npg;
pub mod policy;
pub mod rng;
pub mod rollout;
pub mod weights;

pub use config::{ConfigError, ExpertActionMode, ExpertConfig};
pub use error::ModelError;
pub use expert::{ExpertResult, IterStats, train_expert};
pub use policy::Policy;
pub use weights::{load_policy, save_policy};
