//! The CACTI coordinator: campaign spec, planner, scheduler, SQLite store, gRPC services and the CLI behind the
//! `coordinator` binary.

pub mod bench;
pub mod cli;
pub mod dash;
pub mod error;
pub mod fleet;
pub mod grpc;
pub mod job;
pub mod metrics;
pub mod owner;
pub mod plan;
pub mod preview;
mod rawsql;
pub mod records;
pub mod render;
pub mod report;
pub mod restore;
pub mod sched;
#[cfg(test)]
mod sched_recovery_tests;
#[cfg(test)]
mod sched_tests;
pub mod server;
pub mod spec;
pub mod stage;
pub mod store;
pub mod up;
