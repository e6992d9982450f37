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
        // The dist profile (what the CMake package builds) folds identical functions:
        // rustc marks every Rust function `unnamed_addr` (its address means nothing), so
        // lld's `--icf=all` may merge them; 0.3 MB of monomorphized copies. Only where the
        // link is rustc's own lld: another linker would reject or ignore the flag.
        if dist_profile() && links_with_rust_lld() {
            println!("cargo::rustc-cdylib-link-arg=-Wl,--icf=all");
            println!("cargo::rustc-link-arg-bins=-Wl,--icf=all");
        }
    }
    println!("cargo::rerun-if-changed=models");
    println!("cargo::rerun-if-env-changed=RUSTC_LINKER");
    if std::path::Path::new("models/nexo-small-int8.onnx").exists() {
        println!("cargo::rustc-cfg=nexo_int8");
    }
}

/// Whether this build is cargo's `dist` profile: its output folder is `<target>/dist/`
/// (or `<target>/<triple>/dist/`).
fn dist_profile() -> bool {
    let out = std::env::var_os("OUT_DIR").unwrap_or_default();
    let parts: Vec<_> = std::path::Path::new(&out).components().collect();
    parts
        .windows(2)
        .any(|w| w[0].as_os_str() == "dist" && w[1].as_os_str() == "build")
}

/// Whether the final link runs rustc's bundled lld: the x86_64 Linux target (its default
/// since Rust 1.90), a toolchain that ships `rust-lld`, and no linker of the user's own.
fn links_with_rust_lld() -> bool {
    let target = std::env::var("TARGET").unwrap_or_default();
    if target != "x86_64-unknown-linux-gnu" || std::env::var_os("RUSTC_LINKER").is_some() {
        return false;
    }
    let flags = std::env::var("CARGO_ENCODED_RUSTFLAGS").unwrap_or_default();
    // `-C linker=`, `-C linker-flavor=`, `-C linker-features=`, `-C link-self-contained=`
    // or a `-fuse-ld=` passed through: the link is not (or may not be) rustc's own lld.
    if ["linker", "link-self-contained", "fuse-ld"]
        .iter()
        .any(|f| flags.contains(f))
    {
        return false;
    }
    let rustc = std::env::var("RUSTC").unwrap_or_else(|_| "rustc".into());
    let Ok(out) = std::process::Command::new(rustc)
        .args(["--print", "sysroot"])
        .output()
    else {
        return false;
    };
    let sysroot = String::from_utf8_lossy(&out.stdout).trim().to_string();
    std::path::Path::new(&sysroot)
        .join("lib/rustlib")
        .join(&target)
        .join("bin/rust-lld")
        .is_file()
}
