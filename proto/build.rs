//! Compiles `grasp/v1/*.proto` with protox (pure Rust, no system `protoc`), writes the
//! encoded descriptor set for server reflection, and generates the prost/tonic code.

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let files = [
        "grasp/v1/geometry.proto",
        "grasp/v1/gripper.proto",
        "grasp/v1/planner.proto",
    ];
    for f in files {
        println!("cargo:rerun-if-changed={f}");
    }
    let fds = protox::compile(files, ["."])?;
    let out_dir = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out_dir.join("grasp_v1_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure()
        // A cloud's packed coordinates as `Bytes`: decoding slices the received buffer instead
        // of copying megabytes, and a request is cloned (a retry, a queued copy) by reference.
        .bytes(".grasp.v1.PointCloud")
        .build_client(true)
        .build_server(true)
        .compile_fds(fds)?;
    Ok(())
}
