//! Compiles `proto/monodist.proto` with protox (a Rust protobuf compiler, so no system
//! `protoc` is needed) and generates the tonic services.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "proto/monodist.proto";
    println!("cargo:rerun-if-changed={proto}");
    let descriptors = protox::compile([proto], ["proto"])?;
    tonic_prost_build::configure()
        // Chunk payloads as `bytes::Bytes`: slices of the receive buffer instead of copies.
        .bytes(".monodist.v1")
        .codec_path("crate::codec::ChunkCodec")
        .compile_fds(descriptors)?;
    Ok(())
}
