//! CACTI's learning code; it knows nothing of gRPC or SQLite.
//!
//! Stage 1 (Collect) lives here: NPG experts as in mjrl with CACTI's settings
//! ([`ExpertConfig::reference`], the serde defaults), and a faster demo-initialised preset
//! ([`ExpertConfig::fast`]): scripted-controller demos with action noise, behaviour cloning,
//! then NPG with the DAPG demo term.
//!
//! Entry points for the worker:
//! - [`train_expert`]`(cfg, task, layout_seed, seed, progress) -> Result<ExpertResult, ModelError>`
//! - [`load_policy`]`(bytes) -> Result<Policy, ModelError>` and [`Policy::act`]`(obs) -> action`
//!   (the deterministic mean) to roll an expert out later;
//! - [`bench::run_expert_bench`] and [`bench::default_pairs`] for `worker bench expert`.
//!
//! Stage 3 (Compress) is [`encoder`]: the `small` and `resnet18` visual encoders (frozen inference on our own
//! CPU kernels, checkpoints by torchvision names) and MoCo v2 training ([`encoder::train_moco`]).
//!
//! Kernels: the networks are tiny (54-64-64-9 policy, 58-128-128-1 baseline), so NPG runs on
//! hand-written f64 kernels ([`mlp`]) with forward-mode JVPs for the exact Gauss-Newton Fisher
//! product, which candle (reverse mode only) does not offer; `tests/kernels.rs` times both.
//! Measured single-threaded (2026-12-13, shared 2-core machine): policy fwd+bwd on 2000 rows
//! 15.9 ms hand f64 vs 9.1 ms candle f32 vs 16.4 ms candle f64; baseline minibatch of 64
//! 0.75 ms vs 0.28 ms vs 0.43 ms. So candle f32 is faster (1.7-2.7x) on these shapes; the f64
//! kernels stay for the JVP and bitwise determinism, and the behaviour-cloning and baseline
//! fits are where a candle f32 port would pay.
//! Work on a batch is chunked and reduced in a fixed order, so training is deterministic for a
//! seed whatever the thread count.

pub mod adam;
pub mod baseline;
pub mod bc;
pub mod bc_bench;
pub mod bcnet;
pub mod bench;
pub mod cg;
pub mod contact_filter;
pub mod cores;
pub mod dof_filter;
pub mod dof_track;
pub mod encoder;
pub mod error;
pub mod estimate;
pub mod expert;
pub mod mlp;
pub mod npg;
pub mod policy;
pub mod probe;
pub mod rng;
pub mod rollout;
pub mod tune_bench;
pub mod weights;

pub use cacti_core::ActionMode;
pub use cacti_core::recipe::{ConfigError, ExpertConfig, OverrideError};
pub use error::ModelError;
pub use expert::{ExpertResult, IterStats, train_expert};
pub use policy::Policy;
pub use weights::{load_policy, save_policy};
