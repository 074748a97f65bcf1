//! Compiles the `.proto` schemas with protox (pure Rust, no system `protoc`)
//! and keeps the encoded FileDescriptorSet for MCAP schema records.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let files = [
        "proto/newton/messages.proto",
        "proto/foxglove/RawImage.proto",
        "proto/foxglove/CameraCalibration.proto",
        "proto/foxglove/FrameTransform.proto",
        "proto/foxglove/PoseInFrame.proto",
    ];
    println!("cargo:rerun-if-changed=proto");
    let descriptors = protox::compile(files, ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("descriptors.bin"), prost::Message::encode_to_vec(&descriptors))?;
    // Type names (`prost::Name`) let the topic table check each topic's schema.
    prost_build::Config::new().enable_type_names().compile_fds(descriptors)?;
    Ok(())
}
