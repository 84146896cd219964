//! Compiles `proto/taco/v1/taco.proto` with protox (no system protoc) and writes the encoded
//! descriptor set for server reflection.
use std::{env, path::PathBuf};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut compiler = protox::Compiler::new(["proto"])?;
    compiler
        .include_imports(true)
        .include_source_info(true)
        .open_file("taco/v1/taco.proto")?;
    let out = PathBuf::from(env::var("OUT_DIR")?);
    std::fs::write(
        out.join("taco_descriptor.bin"),
        compiler.encode_file_descriptor_set(),
    )?;
    tonic_prost_build::configure()
        .build_server(true)
        .build_client(true)
        .compile_fds(compiler.file_descriptor_set())?;
    println!("cargo:rerun-if-changed=proto");
    Ok(())
}
