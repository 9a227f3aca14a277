//! Compiles `proto/driftless/v1/*.proto` without a system `protoc` (protox parses the
//! files in Rust), generates the tonic service and the prost messages, and keeps the
//! descriptor set for gRPC reflection.

use std::path::PathBuf;

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "proto/driftless/v1/localization.proto";
    println!("cargo:rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("driftless_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        // prost's codec, with a bound on the samples a client message decodes into
        .codec_path("crate::server::codec::BoundedCodec")
        .compile_fds(fds)?;
    Ok(())
}
