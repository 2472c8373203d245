//! Compiles the gRPC protocol definitions in pure Rust (protox), so building needs no `protoc`,
//! and writes their file descriptor set for gRPC server reflection.

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = ["proto/unidwm.proto", "proto/open_inference.proto"];
    for p in protos.iter().chain(&["proto/triton_extensions.proto"]) {
        println!("cargo:rerun-if-changed={p}");
    }
    let fds = protox::compile(protos, ["proto"])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("unidwm_descriptor.bin"), fds.encode_to_vec())?;
    // unidwm.proto alone, as the Python client ships it (clients/python/.../unidwm.desc): a
    // test compares the two, so the client's messages cannot drift from the server's.
    let mut world_model = fds.clone();
    world_model.file.retain(|f| f.name() == "unidwm.proto");
    std::fs::write(
        out.join("unidwm_world_model.desc"),
        world_model.encode_to_vec(),
    )?;
    tonic_prost_build::configure().compile_fds(fds)?;
    Ok(())
}
