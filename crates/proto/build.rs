//! Generates the ope.v1 code (with serde in the proto3 JSON mapping) and two descriptor sets: the whole API (for server reflection) and
//! `step.proto` alone (the schema that MCAP channels of Steps embed).
use std::{env, path::PathBuf, process::Command};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    let well_known = protoc_bin_vendored::include_path()?;
    // SAFETY: build scripts are single-threaded; prost-build reads PROTOC from the environment.
    unsafe { env::set_var("PROTOC", &protoc) };

    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../proto");
    let out = PathBuf::from(env::var("OUT_DIR")?);
    let files = ["step", "common", "dataset", "training", "evaluation"].map(|f| root.join(format!("ope/v1/{f}.proto")));

    // The well-known types come from pbjson-types: prost's own have no serde implementations.
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("ope_descriptor.bin"))
        .compile_well_known_types(true)
        .extern_path(".google.protobuf", "::pbjson_types")
        .compile_protos(&files, &[root.clone(), well_known])?;
    let descriptors = std::fs::read(out.join("ope_descriptor.bin"))?;
    pbjson_build::Builder::new().register_descriptors(&descriptors)?.build(&[".ope.v1"])?;

    let status = Command::new(&protoc)
        .arg(format!("--proto_path={}", root.display()))
        .arg(format!("--descriptor_set_out={}", out.join("step_descriptor.bin").display()))
        .arg("ope/v1/step.proto")
        .status()?;
    if !status.success() {
        return Err("protoc failed on step.proto".into());
    }
    println!("cargo:rerun-if-changed={}", root.display());
    Ok(())
}
