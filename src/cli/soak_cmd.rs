//! `nexo soak`: a long run through a real sidecar process, with calibration swaps and
//! publisher restarts, watching what a leak would show — the sidecar's resident memory, the
//! files in /dev/shm, allocations in its frame loop, frames that go unanswered.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use clap::Args;
use nexo::calib::{resolve_rig, rig_to_toml};
use serde_json::{json, Value};

use super::sidecar_cmd::{print_result, SidecarProcess};

#[derive(Args, Debug)]
pub struct SoakArgs {
    #[arg(long, default_value_t = 100_000)]
    frames: u64,
    /// A new calibration every k frames.
    #[arg(long, default_value_t = 1_000)]
    swap_every: u64,
    /// A new publisher process every k frames.
    #[arg(long, default_value_t = 10_000)]
    restart_every: u64,
    #[arg(long, default_value = "nuscenes")]
    rig: String,
    /// Native camera size the rig is scaled to (small frames make 100k frames fit in minutes).
    #[arg(long, default_value = "320x180")]
    size: String,
    /// Network ONNX path (the ERPE MLP beside it), or `f32` / `int8`. The tiny contract
    /// model keeps a frame at a few milliseconds.
    #[arg(long, default_value = "models/tiny/nexo-tiny.onnx")]
    model: String,
    #[arg(long)]
    json: bool,
}

/// Resident and peak memory of a process, KiB (/proc/<pid>/status).
fn rss_kib(pid: u32) -> (u64, u64) {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let field = |name: &str| {
        text.lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse().ok())
            .unwrap_or(0)
    };
    (field("VmRSS:"), field("VmHWM:"))
}

/// iceoryx2's files in /dev/shm: (count, bytes). Its one global management file
/// (`…global_mgmt`, 16 bytes, shared by every node on the machine and kept by design) is
/// left out: only per-service and per-node files can leak.
fn shm_usage() -> (u64, u64) {
    let Ok(rd) = std::fs::read_dir("/dev/shm") else {
        return (0, 0);
    };
    rd.filter_map(Result::ok)
        .filter(|e| {
            let n = e.file_name().to_string_lossy().into_owned();
            n.starts_with("iox2") && !n.ends_with("global_mgmt")
        })
        .fold((0, 0), |(n, b), e| {
            (n + 1, b + e.metadata().map(|m| m.len()).unwrap_or(0))
        })
}

fn run_soak(a: &SoakArgs, rig_file: &Path, exe: &Path) -> Result<Value, String> {
    let service = format!("nexo/soak-{}", std::process::id());
    let rig = rig_file.to_string_lossy().into_owned();
    let shm_before = shm_usage();
    let sidecar = SidecarProcess::start(&[
        "--rig",
        &rig,
        "--model",
        &a.model,
        "--service",
        &service,
        "--pool-mib",
        "256",
        "--deadline-ms",
        "60000",
    ])?;
    let pid = sidecar.pid();
    let (mut sent, mut answered, mut dropped, mut unanswered, mut swaps) = (0u64, 0, 0, 0, 0);
    let mut segments = Vec::new();
    let mut warm: Option<((u64, u64), (u64, u64))> = None;
    let mut left = a.frames;
    let mut failure = None;
    while left > 0 {
        let n = left.min(a.restart_every.max(1));
        let res = Command::new(exe)
            .args([
                "publish",
                "--rig",
                &rig,
                "--service",
                &service,
                "--lockstep",
                "--json",
            ])
            .args([
                "--frames",
                &n.to_string(),
                "--swap-every",
                &a.swap_every.to_string(),
            ])
            .stderr(Stdio::inherit())
            .output()
            .map_err(|e| format!("starting a publisher: {e}"))?;
        let text = String::from_utf8_lossy(&res.stdout);
        let Some(r) = text
            .lines()
            .rev()
            .find_map(|l| serde_json::from_str::<Value>(l).ok())
        else {
            failure = Some(format!("publisher failed ({}): {text}", res.status));
            break;
        };
        let get = |k: &str| r[k].as_u64().unwrap_or(0);
        sent += get("frames_sent");
        answered += get("depth_received");
        dropped += get("dropped");
        unanswered += get("unanswered");
        swaps += get("calibrations_sent");
        left -= n;
        let rss = rss_kib(pid);
        let shm = shm_usage();
        // The first publisher is the warm-up: the baseline is what is resident after it.
        warm.get_or_insert((rss, shm));
        segments.push(
            json!({"frames": sent, "rss_kib": rss.0, "shm_files": shm.0, "shm_bytes": shm.1}),
        );
        if !a.json {
            eprintln!(
                "{sent:>7} frames | answered {answered} dropped {dropped} unanswered {unanswered} | sidecar RSS {} KiB | /dev/shm {} files {} bytes",
                rss.0, shm.0, shm.1
            );
        }
    }
    let end_rss = rss_kib(pid);
    let end_shm = shm_usage();
    let sc = sidecar.stop();
    let shm_after = shm_usage();
    if let Some(f) = failure {
        return Err(f);
    }
    let ((warm_rss, _), (warm_shm_files, warm_shm_bytes)) = warm.unwrap_or(((0, 0), (0, 0)));
    Ok(json!({
        "frames_sent": sent,
        "answered_depth": answered,
        "answered_dropped": dropped,
        "unanswered": unanswered,
        "calibration_swaps_sent": swaps,
        "publisher_processes": segments.len(),
        "rss_warm_kib": warm_rss,
        "rss_end_kib": end_rss.0,
        "rss_delta_kib": end_rss.0 as i64 - warm_rss as i64,
        "rss_peak_kib": end_rss.1,
        "shm_files_warm": warm_shm_files,
        "shm_files_end": end_shm.0,
        "shm_bytes_warm": warm_shm_bytes,
        "shm_bytes_end": end_shm.1,
        "shm_files_before": shm_before.0,
        "shm_files_after_exit": shm_after.0,
        "segments": segments,
        "sidecar": sc,
    }))
}

pub fn soak_cmd(a: SoakArgs) -> Result<(), String> {
    let (w, h) = nexo::parse_size(&a.size)?;
    let rig = resolve_rig(&a.rig)
        .map_err(|e| e.to_string())?
        .resized(w, h);
    let rig_file: PathBuf =
        std::env::temp_dir().join(format!("nexo-soak-{}.toml", std::process::id()));
    std::fs::write(&rig_file, rig_to_toml(&rig)).map_err(|e| e.to_string())?;
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    let r = run_soak(&a, &rig_file, &exe);
    let _ = std::fs::remove_file(&rig_file);
    print_result(&r?, a.json)
}
