//! Compiles `proto/` without `protoc`: protox parses the files into a descriptor set, which
//! is written to `OUT_DIR/mantra_descriptor.bin` for server reflection (tonic's
//! `compile_fds` does not write it) and handed to tonic-prost-build for code generation.
use prost::Message;
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto");
    println!("cargo:rerun-if-changed=migrations");
    let mut files = Vec::new();
    // mantra's own services, and the Open Inference Protocol (`inference`, KServe v2).
    for dir in ["proto/mantra/v1", "proto/inference"] {
        for entry in std::fs::read_dir(dir)? {
            let path = entry?.path();
            if path.extension().is_some_and(|e| e == "proto") {
                files.push(path);
            }
        }
    }
    files.sort();
    let fds = protox::compile(&files, ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("mantra_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure()
        // Downloads and uploads hand the received bytes on without a copy (`Bytes` slices the
        // decode buffer; `Vec<u8>` would copy every 4 MiB message once more), and a transform
        // that also stores its output encodes each block once for the reply and the store.
        .bytes(".mantra.v1.DownloadDatasetResponse.data")
        .bytes(".mantra.v1.UploadRequest.data")
        .bytes(".mantra.v1.TransformResponse.data")
        .build_server(true)
        .build_client(true)
        .compile_fds(fds)?;
    Ok(())
}
