//! Embeds the shipped models when present: `models/nexo-small-int8.onnx` is optional at
//! build time (cfg `nexo_int8`), the f32 network and the ERPE MLP are required.
fn main() {
    println!("cargo::rustc-check-cfg=cfg(nexo_int8)");
    println!("cargo::rerun-if-changed=models");
    if std::path::Path::new("models/nexo-small-int8.onnx").exists() {
        println!("cargo::rustc-cfg=nexo_int8");
    }
}
