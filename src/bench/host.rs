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

/// The CPU's family and model numbers (`cpu family` and `model` of /proc/cpuinfo, e.g.
/// "family 26 model 2"), which tell apart CPU generations that share a model string (every
/// AMD EPYC reads "AMD EPYC" in a VM); "unknown" where the kernel does not say.
pub fn cpu_family() -> String {
    family_of(&std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default())
}

/// [`cpu_family`] of a /proc/cpuinfo text (its first processor's lines).
fn family_of(cpuinfo: &str) -> String {
    let field = |name: &str| {
        cpuinfo.lines().find_map(|l| {
            let (key, value) = l.split_once(':')?;
            (key.trim() == name).then(|| value.trim().to_string())
        })
    };
    match (field("cpu family"), field("model")) {
        (Some(f), Some(m)) => format!("family {f} model {m}"),
        _ => "unknown".into(),
    }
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
            "avx512bf16",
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

/// The host as JSON: CPU model and family, ISA, the cores this process may run on.
pub fn describe() -> Value {
    json!({
        "cpu_model": cpu_model(),
        "cpu_family": cpu_family(),
        "arch": std::env::consts::ARCH,
        "isa": isa(),
        "cores": crate::kernels::cpu::allowed_cores(),
    })
}

#[cfg(test)]
mod tests {
    use super::family_of;

    #[test]
    fn the_family_and_model_numbers_are_read_not_the_model_name() {
        let zen5 = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\n\
                    model\t\t: 2\nmodel name\t: AMD EPYC\nstepping\t: 1\n";
        assert_eq!(family_of(zen5), "family 26 model 2");
        // aarch64 kernels print neither field.
        assert_eq!(family_of("processor\t: 0\nBogoMIPS\t: 50.00\n"), "unknown");
        assert_eq!(family_of(""), "unknown");
    }
}
