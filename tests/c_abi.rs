//! The C ABI from real C and C++ compilers: the examples and the bad-input program build
//! with `-Wall -Wextra -Werror -pedantic`, run, and run again under AddressSanitizer +
//! UBSan and under valgrind with no errors and no leaks; the CMake package is found by a
//! consumer project; the header's version macros match Cargo.toml.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// target/<profile> of this test binary.
fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    exe.parent().unwrap().parent().unwrap().to_path_buf()
}

/// The target triple of a cross-built test binary (target/<dir>/<triple>/<profile>/deps),
/// e.g. `ci/aarch64.sh`'s aarch64 build; `None` for a native one.
fn cross_triple() -> Option<String> {
    let triple = profile_dir().parent()?.file_name()?.to_str()?.to_string();
    triple.contains("-linux-").then_some(triple)
}

/// The C or C++ compiler: for a cross-built test, the target's (`CC_<triple>` /
/// `CXX_<triple>`, the cc crate's convention, which the cross environment sets).
fn compiler(cpp: bool) -> String {
    let native = if cpp { "g++" } else { "gcc" };
    match cross_triple() {
        Some(t) => {
            let var = format!("{}_{}", if cpp { "CXX" } else { "CC" }, t.replace('-', "_"));
            std::env::var(&var).unwrap_or_else(|_| panic!("cross-built test without {var}"))
        }
        None => native.into(),
    }
}

/// A command running a program this test built: under the target's runner when cross-built
/// (`CARGO_TARGET_<TRIPLE>_RUNNER`, e.g. qemu-aarch64, what cargo runs this test under).
fn program(bin: &Path) -> Command {
    let runner = cross_triple().and_then(|t| {
        std::env::var(format!(
            "CARGO_TARGET_{}_RUNNER",
            t.to_uppercase().replace('-', "_")
        ))
        .ok()
    });
    match runner {
        Some(r) => {
            let mut c = Command::new(r);
            c.arg(bin);
            c
        }
        None => Command::new(bin),
    }
}

/// Makes sure libnexo.a/.so of this profile are built and current (cargo test builds only
/// the rlib). Runs once per test binary.
fn built_lib() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = profile_dir();
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let mut cmd = Command::new(cargo);
        cmd.current_dir(root()).args(["build", "--lib"]);
        if let Some(t) = cross_triple() {
            cmd.args(["--target", &t]);
        }
        if dir.file_name().is_some_and(|n| n == "release") {
            cmd.arg("--release");
        }
        let out = cmd.output().expect("cargo runs");
        assert!(
            out.status.success(),
            "cargo build --lib failed:\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(dir.join("libnexo.a").exists() && dir.join("libnexo.so").exists());
        dir
    })
}

fn workdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("nexo-c-abi-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A 2-camera rig at a quarter of the nuScenes size: the same geometry, fast frames (under
/// valgrind too).
fn small_rig(dir: &Path) -> PathBuf {
    let rig = nexo::calib::shipped_rig("nuscenes").unwrap();
    let small = nexo::calib::Rig::new(vec![
        rig.cameras[0].resized(400, 225),
        rig.cameras[5].resized(400, 225),
    ])
    .unwrap();
    let p = dir.join("rig2.toml");
    std::fs::write(&p, nexo::calib::rig_to_toml(&small)).unwrap();
    p
}

const WARN: [&str; 4] = ["-Wall", "-Wextra", "-Werror", "-pedantic"];
const SANITIZE: [&str; 3] = [
    "-fsanitize=address,undefined",
    "-fno-omit-frame-pointer",
    "-g",
];

/// Compiles `source` (C or C++) against the static library; returns the binary.
fn compile(source: &str, out: &Path, extra: &[&str]) -> PathBuf {
    let lib = built_lib();
    let cpp = source.ends_with(".cpp");
    let mut cmd = Command::new(compiler(cpp));
    cmd.arg(if cpp { "-std=c++17" } else { "-std=c11" })
        .args(WARN)
        .args(extra)
        .arg("-I")
        .arg(root().join("include"))
        .arg(root().join(source))
        .arg(lib.join("libnexo.a"))
        .args([
            "-lpthread",
            "-ldl",
            "-lm",
            "-lrt",
            "-Wl,-z,noexecstack",
            "-o",
        ])
        .arg(out);
    let o = cmd.output().expect("the C/C++ compiler runs");
    assert!(
        o.status.success(),
        "{source} does not build:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let warnings = String::from_utf8_lossy(&o.stderr);
    assert!(!warnings.contains("warning:"), "{source}: {warnings}");
    out.to_path_buf()
}

fn run(cmd: &mut Command, what: &str) -> String {
    let o = cmd.output().unwrap_or_else(|e| panic!("{what}: {e}"));
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        o.status.success(),
        "{what} failed ({:?}):\n{text}",
        o.status
    );
    text
}

/// The examples and the bad-input test, with their arguments. `tiny`: run them on the tiny
/// contract model (`models/tiny/`) — what the sanitizer and valgrind runs check is the
/// handling of memory and arguments, not depth, and the shipped network costs minutes under
/// valgrind; the plain run keeps the embedded network.
fn programs(dir: &Path, extra: &[&str], tiny: bool) -> Vec<(PathBuf, Vec<String>)> {
    let rig = small_rig(dir).display().to_string();
    let models = root().join(if tiny { "models/tiny" } else { "models" });
    let net = models
        .join(if tiny {
            "nexo-tiny.onnx"
        } else {
            "nexo-small.onnx"
        })
        .display()
        .to_string();
    let mut example_args = vec!["2".to_string(), rig.clone()];
    if tiny {
        example_args.push(net.clone());
    }
    vec![
        (
            compile("cbindings/examples/infer.c", &dir.join("infer_c"), extra),
            example_args.clone(),
        ),
        (
            compile(
                "cbindings/examples/infer.cpp",
                &dir.join("infer_cpp"),
                extra,
            ),
            example_args,
        ),
        (
            compile("cbindings/tests/bad_input.c", &dir.join("bad_input"), extra),
            vec![
                net,
                models.join("erpe_mlp.onnx").display().to_string(),
                rig,
                // The streaming checks run the tiny streaming contract model either way.
                root()
                    .join("models/tiny/nexo-tiny-stream.onnx")
                    .display()
                    .to_string(),
            ],
        ),
    ]
}

#[test]
fn examples_and_bad_input_build_warning_free_and_pass() {
    let dir = workdir("plain");
    for (bin, args) in programs(&dir, &[], false) {
        let out = run(program(&bin).args(&args), &bin.display().to_string());
        if bin.ends_with("bad_input") {
            assert!(out.contains("0 failures"), "{out}");
        } else {
            assert!(
                out.contains("mean depth") || out.contains("depth min"),
                "{out}"
            );
        }
    }
    // The binaries link the static library with debug info: hundreds of MB each.
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn under_address_and_undefined_behaviour_sanitizers() {
    let dir = workdir("asan");
    for (bin, args) in programs(&dir, &SANITIZE, true) {
        let out = run(
            Command::new(&bin)
                .args(&args)
                .env(
                    "ASAN_OPTIONS",
                    "detect_leaks=1:abort_on_error=0:exitcode=23",
                )
                .env(
                    "UBSAN_OPTIONS",
                    "halt_on_error=1:print_stacktrace=1:exitcode=24",
                ),
            &format!("{} (ASan+UBSan)", bin.display()),
        );
        assert!(
            !out.contains("ERROR: AddressSanitizer") && !out.contains("runtime error:"),
            "{out}"
        );
    }
    // The binaries link the static library with debug info: hundreds of MB each.
    let _ = std::fs::remove_dir_all(&dir);
}

fn valgrind(index: usize) {
    if Command::new("valgrind").arg("--version").output().is_err() {
        panic!("valgrind is not installed (apt-get install valgrind)");
    }
    let dir = workdir(&format!("valgrind{index}"));
    let (bin, mut args) = programs(&dir, &[], true).swap_remove(index);
    if index < 2 {
        args[0] = "1".into(); // one frame is enough under valgrind
    }
    let out = run(
        Command::new("valgrind")
            .args([
                "--error-exitcode=99",
                "--leak-check=full",
                "--errors-for-leak-kinds=definite,indirect",
                "--show-leak-kinds=definite,indirect",
            ])
            .arg(&bin)
            .args(&args),
        &format!("valgrind {}", bin.display()),
    );
    assert!(out.contains("ERROR SUMMARY: 0 errors"), "{out}");
    assert!(
        out.contains("definitely lost: 0 bytes") || out.contains("no leaks are possible"),
        "{out}"
    );
    // The binaries link the static library with debug info: hundreds of MB each.
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn valgrind_infer_c() {
    valgrind(0);
}

#[test]
fn valgrind_infer_cpp() {
    valgrind(1);
}

#[test]
fn valgrind_bad_input() {
    valgrind(2);
}

#[test]
fn version_macros_match_cargo_toml() {
    let h = std::fs::read_to_string(root().join("include/nexo.h")).unwrap();
    let (maj, min, pat): (u32, u32, u32) = (
        env!("CARGO_PKG_VERSION_MAJOR").parse().unwrap(),
        env!("CARGO_PKG_VERSION_MINOR").parse().unwrap(),
        env!("CARGO_PKG_VERSION_PATCH").parse().unwrap(),
    );
    assert!(h.contains(&format!("#define NEXO_VERSION_MAJOR {maj}\n")));
    assert!(h.contains(&format!("#define NEXO_VERSION_MINOR {min}\n")));
    assert!(h.contains(&format!("#define NEXO_VERSION_PATCH {pat}\n")));
    assert_eq!(
        nexo::ffi::NEXO_VERSION_NUMBER,
        (maj << 16) | (min << 8) | pat
    );
    let v = unsafe_version();
    assert_eq!(v, env!("CARGO_PKG_VERSION"));
}

fn unsafe_version() -> String {
    // nexo_version returns a pointer to a static NUL-terminated string.
    let p = nexo::ffi::nexo_version();
    // SAFETY: the pointer is to a 'static NUL-terminated literal (see nexo_version).
    unsafe { std::ffi::CStr::from_ptr(p) }
        .to_str()
        .unwrap()
        .to_string()
}

#[test]
fn cmake_package_is_found_by_a_consumer_project() {
    if Command::new("cmake").arg("--version").output().is_err() {
        assert!(
            std::env::var("NEXO_REQUIRE_CMAKE").is_err(),
            "cmake is required (NEXO_REQUIRE_CMAKE is set) but not installed"
        );
        eprintln!(
            "cmake is not installed: skipping the CMake package check (apt-get install cmake)"
        );
        return;
    }
    let lib = built_lib();
    let profile = lib.file_name().unwrap().to_str().unwrap().to_string();
    let dir = workdir("cmake");
    let (build, prefix) = (dir.join("build"), dir.join("prefix"));
    run(
        Command::new("cmake")
            .arg("-S")
            .arg(root().join("cbindings"))
            .arg("-B")
            .arg(&build)
            .arg(format!("-DNEXO_CARGO_PROFILE={profile}"))
            .arg(format!("-DNEXO_LIB_DIR={}", lib.display()))
            .arg("-DNEXO_RUN_CARGO=OFF"),
        "cmake configure",
    );
    run(
        Command::new("cmake")
            .arg("--build")
            .arg(&build)
            .args(["-j", "2"]),
        "cmake build",
    );
    run(
        Command::new("cmake")
            .arg("--install")
            .arg(&build)
            .arg("--prefix")
            .arg(&prefix),
        "cmake install",
    );
    let (cbuild, csrc) = (
        dir.join("consumer"),
        root().join("cbindings/tests/consumer"),
    );
    run(
        Command::new("cmake")
            .arg("-S")
            .arg(&csrc)
            .arg("-B")
            .arg(&cbuild)
            .arg(format!("-DCMAKE_PREFIX_PATH={}", prefix.display())),
        "consumer configure",
    );
    run(
        Command::new("cmake").arg("--build").arg(&cbuild),
        "consumer build",
    );
    let out = run(&mut Command::new(cbuild.join("consumer")), "consumer");
    assert!(
        out.contains(&format!("linked nexo {}", env!("CARGO_PKG_VERSION"))),
        "{out}"
    );
    // The examples built by the CMake project run too (static and shared).
    let rig = small_rig(&dir);
    let out = run(
        Command::new(build.join("infer_c_shared"))
            .arg("1")
            .arg(&rig)
            .env("LD_LIBRARY_PATH", lib),
        "infer_c_shared",
    );
    assert!(out.contains("depth min"), "{out}");
    // The binaries link the static library with debug info: hundreds of MB each.
    let _ = std::fs::remove_dir_all(&dir);
}

/// The C++ sidecar client example against a real `nexo sidecar` process: frames written in
/// place into shared memory, depth read in place, built warning-free and under ASan/UBSan.
#[test]
fn cpp_sidecar_client_gets_depth_from_a_real_sidecar() {
    use std::io::{BufRead, BufReader};
    let dir = workdir("sidecar");
    let rig = small_rig(&dir).display().to_string();
    let service = format!("nexo/test-cabi-{}", std::process::id());
    /// Kills the sidecar if the test fails before stopping it.
    struct Guard(std::process::Child);
    impl Drop for Guard {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut sidecar = Guard(
        Command::new(env!("CARGO_BIN_EXE_nexo"))
            .args(["sidecar", "--rig", &rig, "--service", &service])
            .args(["--pool-mib", "128"])
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut out = BufReader::new(sidecar.0.stdout.take().unwrap());
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    assert!(line.starts_with("sidecar ready"), "{line:?}");
    for (name, extra) in [("plain", &[][..]), ("asan", &SANITIZE[..])] {
        let bin = compile(
            "cbindings/examples/sidecar_client.cpp",
            &dir.join(format!("sidecar_client_{name}")),
            extra,
        );
        let text = run(
            Command::new(&bin)
                .args([service.as_str(), rig.as_str(), "3", "20"])
                .env("ASAN_OPTIONS", "detect_leaks=1:abort_on_error=1")
                .env("UBSAN_OPTIONS", "halt_on_error=1:print_stacktrace=1"),
            &format!("sidecar_client ({name})"),
        );
        assert!(text.contains("3 frames: 3 answered, 0 dropped"), "{text}");
        assert!(
            text.contains("depth ") && text.contains("transport in"),
            "{text}"
        );
    }
    assert!(Command::new("kill")
        .args(["-TERM", &sidecar.0.id().to_string()])
        .status()
        .unwrap()
        .success());
    let rest: Vec<String> = out.lines().map_while(Result::ok).collect();
    assert!(sidecar.0.wait().unwrap().success());
    let stats: serde_json::Value = serde_json::from_str(rest.last().unwrap()).unwrap();
    assert_eq!(stats["inferred"], 6, "{stats}");
    assert_eq!(stats["loop_allocations"], 0, "{stats}");
    // The binaries link the static library with debug info: hundreds of MB each.
    let _ = std::fs::remove_dir_all(&dir);
}
