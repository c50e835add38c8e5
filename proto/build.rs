//! Generates the gRPC code from `proto/fuzzynav/v1/fuzzynav.proto` with protox (a pure-Rust
//! protobuf compiler, so no system `protoc`), and writes the encoded descriptor set for
//! gRPC reflection.

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto");
    let fds = protox::compile(["fuzzynav/v1/fuzzynav.proto"], ["proto"])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("fuzzynav_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure().compile_fds(fds)?;
    Ok(())
}
