//! `nexo gate`: the instruction-count regression gate. Runs the frame loop under callgrind
//! (collection toggled on `Runtime::infer` only) for 1 and for 3 frames on one camera of
//! the rig with a 34k-point sweep, takes the difference per frame (so start-up and the first
//! frame cancel out), splits it by stage from callgrind's inclusive costs, and compares
//! with a committed baseline: a stage that grew by more than the tolerance fails the gate.
//! Instruction counts are repeatable for the same binary and inputs whatever the load on the
//! machine, unlike wall-clock time.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Command;

use clap::Args;
use serde_json::json;

#[derive(Args, Debug)]
pub struct GateArgs {
    /// Baseline JSON (committed).
    #[arg(long, default_value = "benches/instructions_baseline.json")]
    baseline: PathBuf,
    /// Write the measured counts as the new baseline instead of comparing.
    #[arg(long)]
    update: bool,
    /// Allowed growth per stage (fraction).
    #[arg(long, default_value_t = 0.02)]
    tolerance: f64,
    #[arg(long, default_value = "f32")]
    model: String,
}

const STAGES: [(&str, &str); 4] = [
    ("total", "nexo::runtime::Runtime::infer"),
    (
        "inference",
        "tract_core::plan::SimpleState<F,O>::run_plan_with_eval",
    ),
    ("preprocess", "nexo::runtime::resample::ImageResampler::run"),
    ("anchors", "nexo::anchors::AnchorProjector::project_into"),
];

fn measure(model: &str, frames: usize) -> Result<BTreeMap<String, u64>, String> {
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    let out = std::env::temp_dir().join(format!("nexo-gate-{}-{frames}.out", std::process::id()));
    let st = Command::new("valgrind")
        .args(["--tool=callgrind", super::CALLGRIND_TOGGLE])
        .arg(format!("--callgrind-out-file={}", out.display()))
        .arg(&exe)
        .args([
            "frames",
            "--model",
            model,
            "--rig",
            "nuscenes",
            "--cameras",
            "1",
            "--points",
            "34000",
            "--frames",
        ])
        .arg(frames.to_string())
        .output()
        .map_err(|e| format!("valgrind not runnable ({e}); apt-get install valgrind"))?;
    if !st.status.success() {
        return Err(format!(
            "callgrind run failed: {}",
            String::from_utf8_lossy(&st.stderr)
        ));
    }
    let ann = Command::new("callgrind_annotate")
        .args(["--inclusive=yes", "--threshold=100"])
        .arg(&out)
        .output()
        .map_err(|e| format!("callgrind_annotate: {e}"))?;
    let _ = std::fs::remove_file(&out);
    let text = String::from_utf8_lossy(&ann.stdout);
    let mut m = BTreeMap::new();
    for (stage, func) in STAGES {
        let ir = text
            .lines()
            .filter(|l| l.contains(&format!(":{func} ")) || l.ends_with(&format!(":{func}")))
            .filter_map(|l| {
                l.split_whitespace()
                    .next()?
                    .replace(',', "")
                    .parse::<u64>()
                    .ok()
            })
            .max()
            .ok_or_else(|| format!("callgrind output has no line for {func}"))?;
        m.insert(stage.to_string(), ir);
    }
    Ok(m)
}

pub fn run(a: GateArgs) -> Result<(), String> {
    eprintln!("callgrind: 1 frame ...");
    let one = measure(&a.model, 1)?;
    eprintln!("callgrind: 3 frames ...");
    let three = measure(&a.model, 3)?;
    let mut per: BTreeMap<String, u64> = STAGES
        .iter()
        .map(|(s, _)| (s.to_string(), (three[*s].saturating_sub(one[*s])) / 2))
        .collect();
    let known = per["inference"] + per["preprocess"] + per["anchors"];
    per.insert("other".into(), per["total"].saturating_sub(known));
    let report = json!({
        "config": {"model": a.model, "rig": "nuscenes", "cameras": 1, "lidar_points": 34000, "method": "(Ir[3 frames] - Ir[1 frame]) / 2, collection inside Runtime::infer"},
        "per_frame": per,
        "tolerance": a.tolerance,
    });
    if a.update {
        std::fs::write(
            &a.baseline,
            serde_json::to_string_pretty(&report).map_err(|e| e.to_string())? + "\n",
        )
        .map_err(|e| format!("{}: {e}", a.baseline.display()))?;
        println!(
            "baseline written to {}: {}",
            a.baseline.display(),
            report["per_frame"]
        );
        return Ok(());
    }
    let base: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&a.baseline)
            .map_err(|e| format!("{}: {e} (create it with --update)", a.baseline.display()))?,
    )
    .map_err(|e| e.to_string())?;
    let mut failed = Vec::new();
    println!(
        "{:<11} {:>14} {:>14} {:>9}",
        "stage", "baseline", "now", "change"
    );
    for (stage, now) in &per {
        let Some(b) = base["per_frame"][stage].as_u64() else {
            continue;
        };
        let change = (*now as f64 - b as f64) / b.max(1) as f64;
        println!("{stage:<11} {b:>14} {now:>14} {:>+8.2}%", change * 100.0);
        // "other" is small and absorbs rounding; gate the named stages and the total.
        if stage != "other" && change > a.tolerance {
            failed.push(format!(
                "{stage} grew {:.2}% (> {:.2}%)",
                change * 100.0,
                a.tolerance * 100.0
            ));
        }
    }
    if failed.is_empty() {
        println!("gate passed (tolerance {:.1}%)", a.tolerance * 100.0);
        Ok(())
    } else {
        Err(format!("instruction gate failed: {}", failed.join("; ")))
    }
}
