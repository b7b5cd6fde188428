//! The CACTI coordinator: campaign spec, planner, scheduler, SQLite store, gRPC services and the CLI behind the
//! `coordinator` binary.

pub mod error;
pub mod job;
pub mod plan;
pub mod records;
pub mod restore;
pub mod sched;
pub mod spec;
pub mod store;
pub mod grpc;
pub mod owner;
pub mod server;
