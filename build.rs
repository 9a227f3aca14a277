//! Compiles `proto/driftless/v1/*.proto` without a system `protoc` (protox parses the
//! files in Rust), generates the tonic service and the prost messages, and keeps the
//! descriptor set for gRPC reflection.

use std::path::PathBuf;

use prost::Message;

/// The messages the REST API answers with, serialized as they are: its JSON has the
/// proto's field names by construction, and its OpenAPI schemas the proto's comments.
const REST_ANSWERS: &[&str] = &[
    ".driftless.v1.Vector3",
    ".driftless.v1.Geodetic",
    ".driftless.v1.VirtualVelocity",
    ".driftless.v1.RejectionCount",
    ".driftless.v1.SourceMonitor",
    ".driftless.v1.Status",
    ".driftless.v1.Pose",
    ".driftless.v1.PoseBatch",
    ".driftless.v1.SessionInfo",
    ".driftless.v1.ListSessionsResponse",
    ".driftless.v1.SourceCalibration",
    ".driftless.v1.VehicleCalibration",
];

/// Their `optional` fields: absent from the JSON when unset, as proto3's JSON mapping
/// leaves them.
const OPTIONAL: &[&str] = &[
    ".driftless.v1.SessionInfo.acknowledged_t",
    ".driftless.v1.PoseBatch.acknowledged_t",
    ".driftless.v1.PoseBatch.stored_t",
    ".driftless.v1.PoseBatch.aligning_since_s",
];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "proto/driftless/v1/localization.proto";
    println!("cargo:rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("driftless_descriptor.bin"), fds.encode_to_vec())?;
    let mut build = tonic_prost_build::configure();
    for m in REST_ANSWERS {
        build = build.message_attribute(m, "#[derive(serde::Serialize, utoipa::ToSchema)]");
    }
    for f in OPTIONAL {
        build = build.field_attribute(f, "#[serde(skip_serializing_if = \"Option::is_none\")]");
    }
    build
        .build_client(true)
        .build_server(true)
        // prost's codec, with a bound on the samples a client message decodes into
        .codec_path("crate::server::codec::BoundedCodec")
        .compile_fds(fds)?;
    Ok(())
}
