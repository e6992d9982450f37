//! What machine a figure came from: the CPU model, the instruction-set extensions that
//! decide which kernels run, and the cores the process may use. Recorded in every bench
//! result, because these hosts change CPU kind between runs.

use serde_json::{json, Value};

/// The CPU model string (`model name` of /proc/cpuinfo; "unknown" elsewhere).
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines().find_map(|l| {
                l.strip_prefix("model name")
                    .map(|r| r.trim_start_matches([' ', '\t', ':']).trim().to_string())
            })
        })
        .unwrap_or_else(|| "unknown".into())
}

/// The SIMD extensions the kernels care about that this CPU has.
pub fn isa() -> Vec<&'static str> {
    let mut v = Vec::new();
    #[cfg(target_arch = "x86_64")]
    {
        macro_rules! has {
            ($($f:tt),*) => {$(
                if std::is_x86_feature_detected!($f) {
                    v.push($f);
                }
            )*};
        }
        has!(
            "avx2",
            "fma",
            "f16c",
            "avx512f",
            "avx512bw",
            "avx512vl",
            "avx512vnni",
            "avxvnni"
        );
        // AMX detection is not stable in std: read the kernel's flags instead.
        if std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|t| t.contains(" amx_int8")) {
            v.push("amx-int8");
        }
    }
    #[cfg(target_arch = "aarch64")]
    {
        v.push("neon");
        if std::arch::is_aarch64_feature_detected!("dotprod") {
            v.push("dotprod");
        }
    }
    v
}

/// The host as JSON: CPU model, ISA, the cores this process may run on.
pub fn describe() -> Value {
    json!({
        "cpu_model": cpu_model(),
        "arch": std::env::consts::ARCH,
        "isa": isa(),
        "cores": crate::kernels::cpu::allowed_cores(),
    })
}
