//! The CACTI coordinator, in three parts that import downward only:
//! - [`compile`]: the campaign compiler. A `campaign.toml` parsed and validated into a `CampaignSpec`, then planned
//!   into a DAG of jobs with deterministic ids, each job's parameters typed by `cacti_core::params`.
//! - [`service`]: the running coordinator. The scheduler (a pure state machine), the owner task that alone drives
//!   it, the SQLite store, the gRPC services, the Prometheus endpoint, and the restore on start.
//! - [`client`]: everything behind the CLI that talks to a coordinator: the commands, the dashboard, the report,
//!   `coordinator up`, `preview`, and the benchmarks.
//!
//! The coordinator links no simulator, model or worker code: what it shares with the workers is `cacti-core`
//! (the vocabulary) and `cacti-proto` (the wire).

pub mod client;
pub mod compile;
pub mod service;
