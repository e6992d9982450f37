//! Embeds the shipped models when present: `models/nexo-small-int8.onnx` is optional at
//! build time (cfg `nexo_int8`), the f32 network and the ERPE MLP are required; keeps the
//! shared library's exports to the C ABI.
fn main() {
    println!("cargo::rustc-check-cfg=cfg(nexo_int8)");
    // libnexo.so exports the C ABI only. rustc's own version script exports every
    // #[no_mangle] symbol of every crate, dependencies' included (iceoryx2's
    // `__internal_default_logger`); the dependencies are linked from archives (rlibs), and
    // `--exclude-libs ALL` keeps whatever comes from an archive out of the dynamic symbol
    // table, leaving nexo's own `nexo_*` functions. `.ci/abi-names.py symbols` checks it.
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux") {
        println!("cargo::rustc-cdylib-link-arg=-Wl,--exclude-libs,ALL");
    }
    println!("cargo::rerun-if-changed=models");
    if std::path::Path::new("models/nexo-small-int8.onnx").exists() {
        println!("cargo::rustc-cfg=nexo_int8");
    }
}
