//! The generated `driftless.v1` messages and service (build.rs, from `proto/`).

#![allow(missing_docs, clippy::all, clippy::pedantic)]

tonic::include_proto!("driftless.v1");

/// The encoded descriptor set, for gRPC reflection.
pub const DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("driftless_descriptor");
