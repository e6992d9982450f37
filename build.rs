//! Embeds the shipped models when present: `models/nexo-small-int8.onnx` is optional at
//! build time (cfg `nexo_int8`), the f32 network and the ERPE MLP are required; deflates the
//! networks the library embeds; keeps the shared library's exports to the C ABI.
#[allow(dead_code)] // `ungroup` is the library's
#[path = "src/model/lanes.rs"]
mod lanes;
#[path = "src/model/patch.rs"]
mod patch;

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
    let int8 = std::path::Path::new("models/nexo-small-int8.onnx").exists();
    if int8 {
        println!("cargo::rustc-cfg=nexo_int8");
    }
    if std::env::var_os("CARGO_FEATURE_EMBEDDED_NETWORKS").is_some() {
        let f32 = read_model("nexo-small.onnx");
        write_out("nexo-small.onnx.nxz", deflate(&f32));
        if int8 {
            // Most of the int8 network's f32 tensors are the f32 network's, verbatim: the
            // library embeds it as a patch of the f32 network (`model::patch`), deflated.
            let int8 = read_model("nexo-small-int8.onnx");
            write_out(
                "nexo-small-int8.onnx.nxz",
                deflate(&patch::diff(&int8, &f32)),
            );
        }
    }
}

fn read_model(name: &str) -> Vec<u8> {
    let path = std::path::Path::new("models").join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn write_out(name: &str, bytes: Vec<u8>) {
    let dest =
        std::path::Path::new(&std::env::var("OUT_DIR").expect("cargo sets OUT_DIR")).join(name);
    std::fs::write(&dest, bytes).unwrap_or_else(|e| panic!("{}: {e}", dest.display()));
}

/// `bytes` deflated in the form `model::embedded` reads: one byte of lanes, the inflated
/// length (u64 little-endian), a zlib stream. The stream is of the bytes regrouped by their
/// position in 4-byte words (lanes 4) when that deflates smaller, as it does where they are
/// mostly f32 weights: the exponent bytes of the weights sit together and repeat. zopfli
/// writes the zlib stream (31 KB smaller over both networks than miniz_oxide's best level;
/// the library's inflater reads any zlib stream). The library is 0.6 MB smaller for it; a
/// load inflates it once (docs/performance.md, lever 7).
fn deflate(bytes: &[u8]) -> Vec<u8> {
    let best = [1usize, 4]
        .into_iter()
        .map(|lanes| {
            let mut z = Vec::new();
            zopfli::compress(
                zopfli::Options {
                    iteration_count: std::num::NonZeroU64::new(5).expect("5"),
                    ..Default::default()
                },
                zopfli::Format::Zlib,
                &lanes::group(bytes, lanes)[..],
                &mut z,
            )
            .expect("deflating into memory");
            (lanes, z)
        })
        .min_by_key(|(_, z)| z.len())
        .expect("two candidates");
    let mut out = vec![best.0 as u8];
    out.extend_from_slice(&(bytes.len() as u64).to_le_bytes());
    out.extend_from_slice(&best.1);
    out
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
