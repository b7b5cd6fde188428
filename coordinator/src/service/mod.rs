//! The running coordinator: the scheduler's state machine ([`sched`], over [`job`] states, emitting [`records`]),
//! the owner task that alone drives it ([`owner`]), the SQLite store and its writer ([`store`], [`rawsql`]), the
//! rebuild on start ([`restore`]), the gRPC services ([`grpc`]), starting and stopping it all ([`server`]) with the
//! Prometheus endpoint ([`metrics`], [`metrics_http`]), and the one mapping of its errors to gRPC codes ([`error`]).

pub mod error;
pub mod grpc;
pub mod job;
pub mod metrics;
pub mod metrics_http;
pub mod owner;
mod rawsql;
pub mod records;
pub mod restore;
pub mod sched;
#[cfg(test)]
mod sched_recovery_tests;
#[cfg(test)]
mod sched_tests;
pub mod server;
pub mod store;
