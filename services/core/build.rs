//! Compiles proto/*.proto with protox (pure Rust, no protoc) and prost, and keeps the compiled
//! FileDescriptorSet: recordings embed it as their schema (an MCAP viewer decodes with it).
use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../proto");
    let files = [format!("{proto_dir}/brace.proto")];
    for f in &files {
        println!("cargo:rerun-if-changed={f}");
    }
    let descriptors = protox::compile(&files, [proto_dir])?;
    let out_dir = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out_dir.join("brace_descriptor_set.bin"), descriptors.encode_to_vec())?;
    prost_build::Config::new().compile_fds(descriptors)?;
    Ok(())
}
