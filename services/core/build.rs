//! Compiles proto/*.proto with protox (pure Rust, no protoc) and prost.
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../proto");
    let files = [format!("{proto_dir}/brace.proto")];
    for f in &files {
        println!("cargo:rerun-if-changed={f}");
    }
    let descriptors = protox::compile(&files, [proto_dir])?;
    prost_build::Config::new().compile_fds(descriptors)?;
    Ok(())
}
