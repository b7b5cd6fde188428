//! CACTI's learning code (NPG experts, encoders, the BC policy) lives here; it knows nothing of gRPC or SQLite.
//! The crate is part of the fixed layout; its contents arrive with the Collect stage (NPG) and later stages.
