//! The wire API between the coordinator, its workers and its CLI: generated from `proto/cacti.proto`.
//! Nothing here knows about scheduling or storage; it is only the contract.

#[allow(clippy::all, missing_docs)]
pub mod v1 {
    tonic::include_proto!("cacti.v1");
}

/// Encoded `FileDescriptorSet` of `cacti.proto`, served through gRPC reflection so `grpcurl` works.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/cacti_descriptor.bin"));

/// Metadata key that carries the bearer token on every RPC when the coordinator has one configured.
pub const AUTH_HEADER: &str = "authorization";

/// Largest message either side accepts (campaign texts, job listings); larger ones are refused with a clear status.
pub const MAX_MESSAGE_BYTES: usize = 16 * 1024 * 1024;
