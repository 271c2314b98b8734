//! Generated code for the `ope.v1` gRPC API, and its file descriptor sets.
//!
//! No hand-written logic lives here: conversions to domain types belong to the crates that use them.
#![allow(missing_docs, clippy::all)]

/// The `ope.v1` package: messages, clients and servers. Every message is `serde::Serialize` and
/// `Deserialize` in the proto3 JSON mapping (lowerCamelCase names, enums by name, 64-bit integers
/// as strings), the JSON grpcurl prints.
pub mod v1 {
    tonic::include_proto!("ope.v1");
    include!(concat!(env!("OUT_DIR"), "/ope.v1.serde.rs"));
}

/// Serialized `FileDescriptorSet` of the whole API, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("ope_descriptor");

/// Serialized `FileDescriptorSet` holding only `ope/v1/step.proto`: the schema data of an MCAP
/// channel of `ope.v1.Step` messages.
pub const STEP_FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("step_descriptor");
