//! `nexo soak`: a long run through a real sidecar process, with calibration swaps and
//! publisher restarts, watching what a leak would show — the sidecar's resident memory, the
//! files in /dev/shm, allocations in its frame loop, frames that go unanswered.
//!
//! `--faults` adds what a vehicle does to a sidecar: the publisher killed with SIGKILL,
//! malformed headers, frames with a camera missing, frames without LiDAR, calibration swaps
//! and a CPU hog on the other core. Every frame is accounted for from the publisher's trace
//! (`nexo publish --trace`), so a kill loses nothing from the count.

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use clap::Args;
use hdrhistogram::Histogram;
use nexo::calib::{resolve_rig, rig_to_toml};
use serde_json::{json, Value};

use super::sidecar_cmd::{print_result, FaultSchedule, SidecarProcess};

#[derive(Args, Debug)]
pub struct SoakArgs {
    #[arg(long, default_value_t = 100_000)]
    frames: u64,
    /// A new calibration every k frames (default 1,000; 200 with `--faults`).
    #[arg(long)]
    swap_every: Option<u64>,
    /// A new publisher process every k frames, each ending cleanly (without `--faults`).
    #[arg(long, default_value_t = 10_000)]
    restart_every: u64,
    /// The fault schedule: SIGKILL of the publisher every ~500 frames, 1 % malformed
    /// headers, 1 % frames with a camera missing, LiDAR dropped every 50 frames, a
    /// calibration swap every 200, a CPU hog on the other core for the middle third.
    /// Each `--*-every` below overrides its part.
    #[arg(long)]
    faults: bool,
    /// SIGKILL the publisher after about k answered frames (±20 %, from `--seed`); 0 = never.
    #[arg(long)]
    kill_every: Option<u64>,
    #[arg(long)]
    malformed_every: Option<u64>,
    #[arg(long)]
    missing_every: Option<u64>,
    #[arg(long)]
    lidar_drop_every: Option<u64>,
    /// A thread spinning on another core than the sidecar's during the middle third of the
    /// run (on with `--faults`).
    #[arg(long)]
    hog: bool,
    /// The sidecar's deadline; answers later than it after capture are counted as misses,
    /// with their cause.
    #[arg(long, default_value_t = 500)]
    deadline_ms: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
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

/// What the soak injects, resolved from `--faults` and the overrides.
struct Plan {
    faults: FaultSchedule,
    kill_every: u64,
    hog: bool,
}

impl Plan {
    fn new(a: &SoakArgs) -> Plan {
        let pick = |v: Option<u64>, with_faults: u64, without: u64| {
            v.unwrap_or(if a.faults { with_faults } else { without })
        };
        Plan {
            faults: FaultSchedule {
                swap_every: pick(a.swap_every, 200, 1_000),
                malformed_every: pick(a.malformed_every, 100, 0),
                missing_every: pick(a.missing_every, 100, 0),
                lidar_drop_every: pick(a.lidar_drop_every, 50, 0),
            },
            kill_every: pick(a.kill_every, 500, 0),
            hog: a.hog || a.faults,
        }
    }
}

/// Memory of a process, KiB (/proc/<pid>/status).
#[derive(Debug, Clone, Copy, Default)]
struct Rss {
    /// Resident, all of it.
    total: u64,
    /// Peak resident.
    peak: u64,
    /// Resident private memory: where a leak of the process's own shows.
    anon: u64,
    /// Resident shared memory: the iceoryx2 segments mapped, which change with the
    /// publishers connected (a new publisher's data segment is mapped when its first
    /// frame is read, a dead one's unmapped when it is cleaned up).
    shmem: u64,
}

fn rss_kib(pid: u32) -> Rss {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let field = |name: &str| {
        text.lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse().ok())
            .unwrap_or(0)
    };
    Rss {
        total: field("VmRSS:"),
        peak: field("VmHWM:"),
        anon: field("RssAnon:"),
        shmem: field("RssShmem:"),
    }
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

/// A thread spinning on `core` until stopped: the CPU hog.
struct Hog {
    stop: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<u64>,
}

impl Hog {
    fn start(core: Option<usize>) -> Hog {
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let thread = std::thread::spawn(move || {
            if let Some(c) = core {
                let _ = nexo::kernels::cpu::pin_current_thread(c);
            }
            let mut x = 0u64;
            while !s.load(Ordering::Relaxed) {
                for _ in 0..10_000 {
                    x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                }
            }
            x
        });
        Hog { stop, thread }
    }

    fn stop(self) {
        self.stop.store(true, Ordering::Relaxed);
        let _ = self.thread.join();
    }
}

/// Names of the `nexo_depth_status` values, by value.
const STATUS_NAMES: [&str; 8] = [
    "depth",
    "dropped_superseded",
    "dropped_deadline",
    "rejected_malformed",
    "rejected_calibration",
    "failed",
    "lost_in_transport",
    "rejected_version",
];

/// Why an answer came later than the deadline: the first publisher frame, else the first
/// fault that frame carried ([`FaultSchedule::KINDS`] order), else the hog if it was
/// running, else `unattributed`.
const LATE_CAUSES: [&str; 7] = [
    "publisher_start",
    FaultSchedule::KINDS[0],
    FaultSchedule::KINDS[1],
    FaultSchedule::KINDS[2],
    FaultSchedule::KINDS[3],
    "cpu_hog",
    "unattributed",
];

/// Everything counted over the run, from the publishers' traces.
struct Count {
    sent: u64,
    by_status: [u64; 8],
    in_flight_at_kill: u64,
    killed_mid_publish: u64,
    unanswered: u64,
    late: [u64; 7],
    /// Frames sent per fault kind ([`FaultSchedule::KINDS`] order).
    faulted: [u64; 4],
    /// Answers that reached the next publisher for a frame its killed predecessor left in
    /// flight (counted there, not as this publisher's).
    answers_to_killed: u64,
    /// Depth answers to frames with a camera missing that flagged exactly that one camera.
    missing_flagged: u64,
    /// Depth answers whose flagged cameras disagree with what was sent, or whose flagged
    /// cameras are not NaN depth / zero confidence (or others not finite).
    mask_errors: u64,
    e2e: Histogram<u64>,
    e2e_hog: Histogram<u64>,
}

/// One publisher process: spawned, read line by line, SIGKILLed after `kill_after` answers
/// if given. Returns whether it was killed (an error if it failed by itself).
#[allow(clippy::too_many_arguments)]
fn run_publisher(
    exe: &Path,
    rig: &str,
    service: &str,
    first: u64,
    n: u64,
    kill_after: Option<u64>,
    plan: &Plan,
    deadline_us: u64,
    hog_window: (u64, u64),
    hog_core: Option<usize>,
    hog: &mut Option<Hog>,
    c: &mut Count,
) -> Result<bool, String> {
    let f = &plan.faults;
    let mut child = Command::new(exe)
        .args(["publish", "--rig", rig, "--service", service])
        .args(["--lockstep", "--json", "--trace"])
        .args([
            "--frames",
            &n.to_string(),
            "--first-index",
            &first.to_string(),
        ])
        .args(["--swap-every", &f.swap_every.to_string()])
        .args(["--malformed-every", &f.malformed_every.to_string()])
        .args(["--missing-every", &f.missing_every.to_string()])
        .args(["--lidar-drop-every", &f.lidar_drop_every.to_string()])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .map_err(|e| format!("starting a publisher: {e}"))?;
    let out = BufReader::new(child.stdout.take().ok_or("no publisher stdout")?);
    let mut index_of: HashMap<u64, u64> = HashMap::new();
    let (mut sent, mut answered, mut attempted) = (0u64, 0u64, 0u64);
    let mut killed = false;
    let mut summary = false;
    for line in out.lines().map_while(Result::ok) {
        let mut w = line.split_whitespace();
        match w.next() {
            Some("P") => attempted += 1,
            Some("S") => {
                let seq: u64 = w.next().and_then(|v| v.parse().ok()).unwrap_or(0);
                let i: u64 = w.next().and_then(|v| v.parse().ok()).unwrap_or(0);
                index_of.insert(seq, i);
                sent += 1;
                if i == hog_window.0 && plan.hog && hog.is_none() {
                    *hog = Some(Hog::start(hog_core));
                }
                if i == hog_window.1 {
                    if let Some(h) = hog.take() {
                        h.stop();
                    }
                }
                for (n, hit) in c.faulted.iter_mut().zip(f.carried(i)) {
                    *n += u64::from(hit);
                }
            }
            Some("A") => {
                let v: Vec<u64> = w.filter_map(|v| v.parse().ok()).collect();
                let [seq, status, e2e_us, masked, blank] = v[..] else {
                    continue;
                };
                if !index_of.contains_key(&seq) {
                    // The answer to a frame a killed publisher left in flight: the sidecar
                    // finished it and its depth sample reached this publisher's subscriber.
                    c.answers_to_killed += 1;
                    continue;
                }
                answered += 1;
                if status == 0 {
                    let i = index_of[&seq];
                    let want = u64::from(f.missing(i, 1).is_some());
                    c.missing_flagged += u64::from(want == 1 && masked == 1);
                    c.mask_errors += u64::from(masked != want || blank != 1);
                }
                c.by_status[(status as usize).min(7)] += 1;
                let hog_on = hog.is_some();
                let _ = if hog_on { &mut c.e2e_hog } else { &mut c.e2e }.record(e2e_us.max(1));
                if e2e_us > deadline_us {
                    let i = index_of[&seq];
                    let causes = std::iter::once(i == first)
                        .chain(f.carried(i))
                        .chain([hog_on]);
                    let k = causes.into_iter().position(|x| x).unwrap_or(6);
                    c.late[k] += 1;
                }
                if kill_after.is_some_and(|k| answered >= k) && !killed {
                    let _ = child.kill(); // SIGKILL
                    killed = true;
                }
            }
            // The publisher's closing JSON summary: it ended by itself.
            _ => summary |= serde_json::from_str::<Value>(&line).is_ok(),
        }
    }
    let status = child.wait().map_err(|e| e.to_string())?;
    c.sent += sent;
    if killed {
        c.in_flight_at_kill += sent - answered.min(sent);
        c.killed_mid_publish += attempted - sent;
        return Ok(true);
    }
    c.unanswered += sent - answered.min(sent);
    if summary && status.success() {
        Ok(false)
    } else {
        Err(format!("publisher failed ({status})"))
    }
}

fn run_soak(a: &SoakArgs, rig_file: &Path, exe: &Path) -> Result<Value, String> {
    let plan = Plan::new(a);
    let service = format!("nexo/soak-{}", std::process::id());
    let rig = rig_file.to_string_lossy().into_owned();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    // With a hog, the sidecar's inference thread stays on core 0 and the hog on core 1.
    let pinned = plan.hog && cores >= 2;
    let shm_before = shm_usage();
    let deadline = a.deadline_ms.to_string();
    let mut sidecar_args = vec![
        "--rig",
        &rig,
        "--model",
        &a.model,
        "--service",
        &service,
        "--pool-mib",
        "256",
        "--deadline-ms",
        &deadline,
    ];
    if pinned {
        sidecar_args.extend(["--pin", "0"]);
    }
    let sidecar = SidecarProcess::start(&sidecar_args)?;
    let pid = sidecar.pid();
    let hist = || Histogram::<u64>::new_with_bounds(1, 600_000_000, 3).expect("valid bounds");
    let mut c = Count {
        sent: 0,
        by_status: [0; 8],
        in_flight_at_kill: 0,
        killed_mid_publish: 0,
        unanswered: 0,
        late: [0; 7],
        faulted: [0; 4],
        answers_to_killed: 0,
        missing_flagged: 0,
        mask_errors: 0,
        e2e: hist(),
        e2e_hog: hist(),
    };
    let hog_window = if plan.hog {
        (a.frames / 3, 2 * a.frames / 3)
    } else {
        (u64::MAX, u64::MAX)
    };
    let mut hog: Option<Hog> = None;
    let mut rng = nexo::rng::Rng::new(a.seed ^ 0x50a4);
    let (mut segments, mut kills, mut dead_cleaned) = (Vec::new(), 0u64, 0u64);
    let mut warm: Option<(Rss, (u64, u64))> = None;
    let mut failure = None;
    while c.sent < a.frames {
        let left = a.frames - c.sent;
        let (n, kill_after) = if plan.kill_every > 0 {
            // ±20 % around the period, so kills land on every phase of the schedules.
            let k = plan.kill_every;
            let jitter = rng.next_u64() % (k / 5 * 2 + 1);
            let at = (k - k / 5 + jitter).max(1);
            (left, (at < left).then_some(at))
        } else {
            (left.min(a.restart_every.max(1)), None)
        };
        let r = run_publisher(
            exe,
            &rig,
            &service,
            c.sent,
            n,
            kill_after,
            &plan,
            a.deadline_ms * 1000,
            hog_window,
            pinned.then_some(1),
            &mut hog,
            &mut c,
        );
        let killed = match r {
            Ok(k) => k,
            Err(e) => {
                failure = Some(e);
                break;
            }
        };
        kills += u64::from(killed);
        // What a SIGKILLed publisher leaves in /dev/shm stays until some process removes
        // its dead node (the next publisher's `Client::open` does): measure after that.
        if killed {
            dead_cleaned += nexo::ipc::clean_dead_nodes() as u64;
        }
        let rss = rss_kib(pid);
        let shm = shm_usage();
        // The first two publishers are the warm-up: the baseline is the memory resident
        // after the second, and the most iceoryx2 files seen after either. Whether one
        // more small file (a few hundred bytes) is there when a publisher ends varies from
        // publisher to publisher (12, 13, 12, 13 in one run), so a leak is a count above
        // the warm-up's most: one file per publisher would pass it by the third.
        if segments.len() < 2 {
            let files = warm.map_or(shm, |(_, w)| if w.0 >= shm.0 { w } else { shm });
            warm = Some((rss, files));
        }
        segments.push(
            json!({"frames": c.sent, "rss_kib": rss.total, "rss_anon_kib": rss.anon,
            "rss_shmem_kib": rss.shmem, "shm_files": shm.0, "shm_bytes": shm.1, "killed": killed}),
        );
        if !a.json {
            eprintln!(
                "{:>7} frames | depth {} other answers {} in flight at kills {} | publishers killed {kills} | sidecar RSS {} KiB | /dev/shm {} files {} bytes",
                c.sent,
                c.by_status[0],
                c.by_status[1..].iter().sum::<u64>(),
                c.in_flight_at_kill,
                rss.total,
                shm.0,
                shm.1
            );
        }
    }
    if let Some(h) = hog.take() {
        h.stop();
    }
    let end_rss = rss_kib(pid);
    let end_shm = shm_usage();
    let sc = sidecar.stop();
    let shm_after = shm_usage();
    if let Some(f) = failure {
        return Err(f);
    }
    let (warm_rss, (warm_shm_files, warm_shm_bytes)) = warm.unwrap_or_default();
    let status: serde_json::Map<String, Value> = STATUS_NAMES
        .iter()
        .zip(c.by_status)
        .map(|(k, v)| (k.to_string(), json!(v)))
        .collect();
    let late: serde_json::Map<String, Value> = LATE_CAUSES
        .iter()
        .zip(c.late)
        .map(|(k, v)| (k.to_string(), json!(v)))
        .collect();
    let pct = |h: &Histogram<u64>| {
        json!({"frames": h.len(), "p50_ms": h.value_at_quantile(0.5) as f64 / 1e3,
            "p99_ms": h.value_at_quantile(0.99) as f64 / 1e3,
            "p999_ms": h.value_at_quantile(0.999) as f64 / 1e3, "max_ms": h.max() as f64 / 1e3})
    };
    // The sidecar's summary names its depth answers `inferred`, the others as above.
    let sc_accounted = std::iter::once("inferred")
        .chain(STATUS_NAMES[1..].iter().copied())
        .map(|k| sc[k].as_u64().unwrap_or(0))
        .sum::<u64>();
    let answered: u64 = c.by_status.iter().sum();
    Ok(json!({
        "frames_sent": c.sent,
        "answered_depth": c.by_status[0],
        "answered_dropped": answered - c.by_status[0],
        "answers": status,
        "unanswered": c.unanswered,
        "in_flight_at_kill": c.in_flight_at_kill,
        "in_flight_answered_to_next_publisher": c.answers_to_killed,
        "killed_mid_publish": c.killed_mid_publish,
        "sidecar_accounted": sc_accounted,
        "calibration_swaps_sent": c.faulted[0],
        "faults": {
            "publisher_kills": kills,
            "dead_nodes_cleaned": dead_cleaned,
            "malformed_frames": c.faulted[1],
            "missing_camera_frames": c.faulted[2],
            "missing_camera_flagged": c.missing_flagged,
            "camera_mask_errors": c.mask_errors,
            "lidar_dropped_frames": c.faulted[3],
            "calibration_swaps": c.faulted[0],
            "hog_frames": if plan.hog { hog_window.1 - hog_window.0 } else { 0 },
            "hog_pinned": pinned,
        },
        "deadline_ms": a.deadline_ms,
        "deadline_misses": late,
        "e2e": pct(&c.e2e),
        "e2e_under_hog": pct(&c.e2e_hog),
        "publisher_processes": segments.len(),
        "rss_warm_kib": warm_rss.total,
        "rss_end_kib": end_rss.total,
        "rss_delta_kib": end_rss.total as i64 - warm_rss.total as i64,
        "rss_anon_warm_kib": warm_rss.anon,
        "rss_anon_delta_kib": end_rss.anon as i64 - warm_rss.anon as i64,
        "rss_shmem_delta_kib": end_rss.shmem as i64 - warm_rss.shmem as i64,
        "rss_peak_kib": end_rss.peak,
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
