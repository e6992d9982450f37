//! `nexo sidecar`, `nexo demo` and the synthetic camera publisher they share.

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use clap::Args;
use nexo::calib::{resolve_rig, Rig};
use nexo::ipc::client::Client;
use nexo::ipc::sidecar::{Sidecar, SidecarConfig};
use nexo::ipc::{default_service, nexo_depth_status, nexo_sidecar_stats, now_us};
use nexo::synth::native::native_frames;
use nexo::{CameraStatus, ModelSource, Runtime, RuntimeConfig};
use serde_json::json;

#[derive(Args, Debug)]
pub struct SidecarArgs {
    #[arg(long, default_value = "nuscenes")]
    rig: String,
    /// `f32`, `int8` or a network ONNX path.
    #[arg(long, default_value = "f32")]
    model: String,
    /// Base service name (default `nexo/<rig>`).
    #[arg(long)]
    service: Option<String>,
    /// Drop frames older than this when inference would start.
    #[arg(long, default_value_t = 500)]
    deadline_ms: u64,
    /// Spin on the queue instead of sleeping on the wake-up event (lowest latency, one core).
    #[arg(long)]
    busy_poll: bool,
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Exit after answering this many frames.
    #[arg(long)]
    max_frames: Option<u64>,
    /// Prefaulted pool (MiB).
    #[arg(long, default_value_t = 512)]
    pool_mib: usize,
    /// Cores to pin the runtime's threads to, comma-separated (the first: the sidecar's
    /// inference thread).
    #[arg(long, value_delimiter = ',')]
    pin: Vec<usize>,
    /// With a streaming network: past LiDAR sweeps kept to fill in the anchors of cameras a
    /// sparse (or absent) sweep leaves short (0 = none).
    #[arg(long, default_value_t = nexo::runtime::PAST_SWEEPS_DEFAULT)]
    past_sweeps: usize,
}

pub fn run_sidecar(a: SidecarArgs) -> Result<(), String> {
    let rig = resolve_rig(&a.rig).map_err(|e| e.to_string())?;
    let service = a.service.clone().unwrap_or_else(|| default_service(&a.rig));
    let cfg = RuntimeConfig {
        threads: a.threads,
        native_output: false,
        pool_bytes: a.pool_mib << 20,
        pin: a.pin.clone(),
        past_sweeps: a.past_sweeps,
        ..Default::default()
    };
    let rt = Runtime::new(&ModelSource::parse(&a.model), &rig, cfg).map_err(|e| e.to_string())?;
    let sc = SidecarConfig {
        service: service.clone(),
        deadline_us: a.deadline_ms * 1000,
        busy_poll: a.busy_poll,
        max_frames: a.max_frames,
        ..Default::default()
    };
    let mut sidecar = Sidecar::new(rt, sc).map_err(|e| e.to_string())?;
    println!("sidecar ready on {service} ({} cameras)", rig.len());
    let _ = std::io::stdout().flush();
    let st = sidecar.run().map_err(|e| e.to_string())?;
    println!(
        "{}",
        json!({"received": st.received, "inferred": st.inferred, "dropped_superseded": st.dropped_superseded,
            "dropped_deadline": st.dropped_deadline, "rejected_malformed": st.rejected_malformed,
            "rejected_calibration": st.rejected_calibration, "rejected_version": st.rejected_version, "failed": st.failed, "lost_in_transport": st.lost_in_transport,
            "stream_restarts": st.stream_restarts, "calibration_swaps": st.calibration_swaps,
            "loop_allocations": st.loop_allocations, "ipc_allocations": st.ipc_allocations, "system_allocations": st.system_allocations, "latency_p50_us": st.latency_p50_us, "latency_p99_us": st.latency_p99_us})
    );
    Ok(())
}

#[derive(Args, Debug, Clone)]
pub struct PublishArgs {
    #[arg(long, default_value = "nuscenes")]
    pub rig: String,
    #[arg(long)]
    pub service: Option<String>,
    #[arg(long, default_value_t = 50)]
    pub frames: u64,
    /// Frames per second.
    #[arg(long, default_value_t = 10.0)]
    pub hz: f64,
    /// Every k-th frame gets a header that does not fit its slice (0 = never).
    #[arg(long, default_value_t = 0)]
    pub malformed_every: u64,
    /// Do not read depth (a dead consumer).
    #[arg(long)]
    pub no_receive: bool,
    /// Print one JSON object at the end.
    #[arg(long)]
    pub json: bool,
    /// Print a live line per second.
    #[arg(long)]
    pub live: bool,
    /// After each frame, wait for its answer (depth or drop record) instead of pacing at
    /// `hz`: as fast as the sidecar goes, every frame accounted for (the soak).
    #[arg(long)]
    pub lockstep: bool,
    /// Every k frames, send a new calibration (the rig, then the rig with every camera
    /// turned 1° to the left, alternating); 0 = never.
    #[arg(long, default_value_t = 0)]
    pub swap_every: u64,
    /// Every k frames, one camera is marked missing (a different one each time); 0 = never.
    #[arg(long, default_value_t = 0)]
    pub missing_every: u64,
    /// Every k frames, the frame carries no LiDAR points; 0 = never.
    #[arg(long, default_value_t = 0)]
    pub lidar_drop_every: u64,
    /// Index of this publisher's first frame in a longer run: the fault schedules
    /// (`--*-every`) count from it, so a run of several publishers keeps one schedule.
    #[arg(long, default_value_t = 0)]
    pub first_index: u64,
    /// Print a line per frame about to be published (`P <index>`), per frame sent (`S
    /// <sequence> <index>`) and per answer (`A <sequence> <depth status> <capture → received
    /// µs> <cameras masked> <1 if masked cameras are NaN / confidence 0 and the others
    /// finite>`), so a supervisor that kills this process can account for every frame up
    /// to the kill.
    #[arg(long)]
    pub trace: bool,
}

/// The fault schedules of `nexo publish`, by frame index: which faults frame `i` carries.
/// Offsets keep faults of different kinds on different frames where the periods allow.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FaultSchedule {
    pub swap_every: u64,
    pub malformed_every: u64,
    pub missing_every: u64,
    pub lidar_drop_every: u64,
}

impl FaultSchedule {
    fn hits(every: u64, i: u64, offset: u64) -> bool {
        every > 0 && i % every == offset % every
    }
    /// A new calibration is sent just before frame `i`.
    pub fn swap(&self, i: u64) -> bool {
        i > 0 && Self::hits(self.swap_every, i, 0)
    }
    pub fn malformed(&self, i: u64) -> bool {
        Self::hits(
            self.malformed_every,
            i,
            self.malformed_every.saturating_sub(1),
        )
    }
    /// The camera marked missing in frame `i`, if any.
    pub fn missing(&self, i: u64, cameras: usize) -> Option<usize> {
        (Self::hits(self.missing_every, i, self.missing_every / 2) && cameras > 0)
            .then(|| (i / self.missing_every) as usize % cameras)
    }
    pub fn lidar_drop(&self, i: u64) -> bool {
        Self::hits(self.lidar_drop_every, i, self.lidar_drop_every / 4 + 1)
    }
    /// The faults frame `i` carries, in [`FaultSchedule::KINDS`] order.
    pub fn carried(&self, i: u64) -> [bool; 4] {
        [
            self.swap(i),
            self.malformed(i),
            self.missing(i, 1).is_some(),
            self.lidar_drop(i),
        ]
    }
    pub const KINDS: [&'static str; 4] = [
        "calibration_swap",
        "malformed",
        "missing_camera",
        "lidar_dropped",
    ];
}

#[derive(Default)]
struct Tally {
    trace: bool,
    sent: u64,
    swaps: u64,
    ok: u64,
    dropped: u64,
    transport_us: Vec<f64>,
    back_us: Vec<f64>,
    e2e_ms: Vec<f64>,
}

fn pct(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Whether every camera the sidecar flagged (missing, or frozen and masked) came back as
/// NaN depth with confidence 0, and every other camera as finite depth.
fn masked_cameras_blank(d: &nexo::ipc::client::DepthSample) -> bool {
    let h = d.header();
    let v = h.camera_count as usize;
    let (depth, conf) = (d.depth(), d.confidence());
    let per = (h.width * h.height) as usize;
    if v == 0 || v > h.camera_status.len() || depth.len() < v * per || conf.len() < v * per {
        return h.status != nexo_depth_status::Ok as u32;
    }
    (0..v).all(|c| {
        let (dc, cc) = (&depth[c * per..][..per], &conf[c * per..][..per]);
        let masked = [CameraStatus::Missing, CameraStatus::FrozenMasked]
            .iter()
            .any(|s| *s as u32 == h.camera_status[c]);
        if masked {
            dc.iter().all(|x| x.is_nan()) && cc.iter().all(|x| *x == 0.0)
        } else {
            dc.iter().all(|x| x.is_finite())
        }
    })
}

/// Takes one depth sample if there is one within `wait`: `Some(its sequence)`.
fn take_depth(
    client: &mut Client,
    t: &mut Tally,
    wait: Option<Duration>,
) -> Result<Option<u64>, String> {
    match client.receive_depth(wait).map_err(|e| e.to_string())? {
        None => Ok(None),
        Some(d) => {
            let h = *d.header();
            let now = now_us();
            if t.trace {
                println!(
                    "A {} {} {} {} {}",
                    h.sequence,
                    h.status,
                    now.saturating_sub(h.capture_us),
                    h.cameras_masked,
                    u8::from(masked_cameras_blank(&d))
                );
            }
            if h.status == nexo_depth_status::Ok as u32 {
                t.ok += 1;
                t.transport_us
                    .push(h.received_us.saturating_sub(h.frame_publish_us) as f64);
                t.back_us.push(now.saturating_sub(h.published_us) as f64);
                t.e2e_ms.push(now.saturating_sub(h.capture_us) as f64 / 1e3);
            } else {
                t.dropped += 1;
            }
            Ok(Some(h.sequence))
        }
    }
}

/// The rig with every camera turned `deg` degrees to the left about the ego z axis.
pub fn yawed(rig: &Rig, deg: f64) -> Rig {
    let turn = nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), deg.to_radians());
    let mut r = rig.clone();
    for c in r.cameras.iter_mut() {
        c.rotation = turn * c.rotation;
        c.translation = turn * c.translation;
    }
    r
}

/// Every sequence the sidecar has accounted for: inferred, dropped or rejected.
fn accounted(s: &nexo_sidecar_stats) -> u64 {
    s.inferred
        + s.dropped_superseded
        + s.dropped_deadline
        + s.rejected_malformed
        + s.rejected_calibration
        + s.failed
        + s.lost_in_transport
}

/// The sidecar's statistics once they account for all `sent` frames (the stats service
/// publishes on an interval, so the sample in hand may predate the last answers); the
/// latest sample if none does within a few intervals.
fn settled_stats(client: &Client, sent: u64) -> Option<nexo_sidecar_stats> {
    let give_up = Instant::now() + Duration::from_secs(4);
    let mut last = None;
    loop {
        if let Some(s) = client.latest_stats() {
            last = Some(s);
        }
        if last.is_some_and(|s| accounted(&s) >= sent) || Instant::now() >= give_up {
            return last;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Publishes synthetic frames at `hz` and collects the depth that comes back.
pub fn run_publish(a: PublishArgs) -> Result<serde_json::Value, String> {
    let rig: Rig = resolve_rig(&a.rig).map_err(|e| e.to_string())?;
    let service = a.service.clone().unwrap_or_else(|| default_service(&a.rig));
    let mut client = Client::open(&service, &rig, 60_000, 5).map_err(|e| e.to_string())?;
    let frames = native_frames(&rig, 5, 2, (288, 160));
    let period = Duration::from_secs_f64(1.0 / a.hz.max(0.01));
    let mut t = Tally {
        trace: a.trace,
        ..Default::default()
    };
    let start = Instant::now();
    let mut last_live = Instant::now();
    let turned = yawed(&rig, 1.0);
    let faults = FaultSchedule {
        swap_every: a.swap_every,
        malformed_every: a.malformed_every,
        missing_every: a.missing_every,
        lidar_drop_every: a.lidar_drop_every,
    };
    for k in 0..a.frames {
        let i = a.first_index + k;
        if faults.swap(i) {
            t.swaps += 1;
            // Alternating by the swap's place in the run, not in this process: a new
            // publisher continues the sequence of calibrations.
            let next = if (i / a.swap_every) % 2 == 1 {
                &turned
            } else {
                &rig
            };
            client.send_calibration(next).map_err(|e| e.to_string())?;
        }
        let f = &frames[(i % 2) as usize];
        let mut loan = client.loan_frame().map_err(|e| e.to_string())?;
        for (c, img) in f.images.iter().enumerate() {
            loan.image_mut(c).copy_from_slice(img);
        }
        let n = if faults.lidar_drop(i) {
            0
        } else {
            (f.lidar.len() / 5).min(60_000)
        };
        loan.lidar_mut()[..n * 5].copy_from_slice(&f.lidar[..n * 5]);
        if let Some(c) = faults.missing(i, rig.len()) {
            loan.mark_missing(c);
        }
        if faults.malformed(i) {
            loan.header_mut().lidar_offset = u64::MAX / 2; // does not fit the slice
        }
        if a.trace {
            println!("P {i}");
        }
        let seq = client
            .publish(loan, now_us(), n)
            .map_err(|e| e.to_string())?;
        t.sent += 1;
        if a.trace {
            println!("S {seq} {i}");
        }
        if a.lockstep {
            let give_up = Instant::now() + Duration::from_secs(10);
            while Instant::now() < give_up {
                if take_depth(&mut client, &mut t, Some(Duration::from_millis(100)))? == Some(seq) {
                    break;
                }
            }
            continue;
        }
        let due = start + period * (k as u32 + 1);
        while !a.no_receive && Instant::now() < due {
            let left = due.saturating_duration_since(Instant::now());
            take_depth(
                &mut client,
                &mut t,
                Some(left.min(Duration::from_millis(20))),
            )?;
        }
        std::thread::sleep(due.saturating_duration_since(Instant::now()));
        if a.live && last_live.elapsed() > Duration::from_secs(1) {
            last_live = Instant::now();
            eprintln!(
                "sent {} depth {} dropped {} | transport p50 {:.0} µs | end-to-end p50 {:.1} ms",
                t.sent,
                t.ok,
                t.dropped,
                pct(&mut t.transport_us.clone(), 0.5),
                pct(&mut t.e2e_ms.clone(), 0.5)
            );
        }
    }
    // Collect what is still in flight.
    let end = Instant::now() + Duration::from_secs(20);
    while !a.no_receive && t.ok + t.dropped < t.sent && Instant::now() < end {
        take_depth(&mut client, &mut t, Some(Duration::from_millis(200)))?;
    }
    let stats = if a.no_receive {
        client.latest_stats()
    } else {
        settled_stats(&client, t.sent)
    };
    Ok(json!({
        "frames_sent": t.sent,
        "depth_received": t.ok,
        "dropped": t.dropped,
        "unanswered": t.sent.saturating_sub(t.ok + t.dropped),
        "transport_p50_us": pct(&mut t.transport_us, 0.5),
        "transport_p99_us": pct(&mut t.transport_us, 0.99),
        "depth_transport_p50_us": pct(&mut t.back_us, 0.5),
        "depth_transport_p99_us": pct(&mut t.back_us, 0.99),
        "e2e_p50_ms": pct(&mut t.e2e_ms, 0.5),
        "e2e_p99_ms": pct(&mut t.e2e_ms, 0.99),
        "calibrations_sent": t.swaps,
        "sidecar_inferred": stats.map(|s| s.inferred),
        "sidecar_loop_allocations": stats.map(|s| s.loop_allocations),
    }))
}

pub fn publish_cmd(a: PublishArgs) -> Result<(), String> {
    let json_out = a.json;
    let r = run_publish(a)?;
    print_result(&r, json_out)
}

#[derive(Args, Debug)]
pub struct DemoArgs {
    #[arg(long, default_value_t = 50)]
    frames: u64,
    #[arg(long, default_value_t = 10.0)]
    hz: f64,
    #[arg(long)]
    json: bool,
    #[arg(long, default_value = "nuscenes")]
    rig: String,
    #[arg(long, default_value = "f32")]
    model: String,
}

/// A `nexo sidecar` child process of this executable, started and ready.
pub struct SidecarProcess {
    child: std::process::Child,
    out: BufReader<std::process::ChildStdout>,
    /// The sidecar's "ready" line.
    pub ready: String,
}

impl SidecarProcess {
    /// Starts `nexo sidecar <args>` and waits for its ready line.
    pub fn start(args: &[&str]) -> Result<SidecarProcess, String> {
        let exe = std::env::current_exe().map_err(|e| e.to_string())?;
        let mut child = Command::new(exe)
            .arg("sidecar")
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(|e| format!("starting the sidecar: {e}"))?;
        let mut out = BufReader::new(child.stdout.take().ok_or("no sidecar stdout")?);
        let mut ready = String::new();
        let _ = out.read_line(&mut ready);
        if !ready.starts_with("sidecar ready") {
            let _ = child.kill();
            let _ = child.wait();
            return Err(format!("sidecar did not start: {ready:?}"));
        }
        Ok(SidecarProcess { child, out, ready })
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// SIGTERM: the sidecar shuts down cleanly; returns the statistics it prints last
    /// (`Null` if it printed none). std can only SIGKILL; kill(1) sends SIGTERM without
    /// unsafe code.
    pub fn stop(mut self) -> serde_json::Value {
        let _ = Command::new("kill")
            .arg("-TERM")
            .arg(self.child.id().to_string())
            .status();
        let mut last = String::new();
        for l in (&mut self.out).lines().map_while(Result::ok) {
            last = l;
        }
        let _ = self.child.wait();
        serde_json::from_str(&last).unwrap_or(serde_json::Value::Null)
    }
}

/// Prints a command's JSON result: one line with `--json`, pretty otherwise.
pub fn print_result(r: &serde_json::Value, one_line: bool) -> Result<(), String> {
    if one_line {
        println!("{r}");
    } else {
        println!(
            "{}",
            serde_json::to_string_pretty(r).map_err(|e| e.to_string())?
        );
    }
    Ok(())
}

/// A sidecar process and a synthetic camera publisher, in one command.
pub fn run_demo(a: DemoArgs) -> Result<(), String> {
    let service = format!("nexo/demo-{}", std::process::id());
    let sidecar =
        SidecarProcess::start(&["--rig", &a.rig, "--model", &a.model, "--service", &service])?;
    if !a.json {
        eprintln!(
            "{} — publishing {} frames at {} Hz",
            sidecar.ready.trim(),
            a.frames,
            a.hz
        );
    }
    let r = run_publish(PublishArgs {
        rig: a.rig.clone(),
        service: Some(service),
        frames: a.frames,
        hz: a.hz,
        malformed_every: 0,
        no_receive: false,
        json: a.json,
        live: !a.json,
        lockstep: false,
        swap_every: 0,
        missing_every: 0,
        lidar_drop_every: 0,
        first_index: 0,
        trace: false,
    });
    let stats = sidecar.stop();
    let mut r = r?;
    if !stats.is_null() {
        // The sidecar's own final figures replace the publisher's view of them: one
        // figure per quantity, taken after the last frame was answered.
        if let Some(o) = r.as_object_mut() {
            o.remove("sidecar_inferred");
            o.remove("sidecar_loop_allocations");
        }
        r["sidecar"] = stats;
    }
    print_result(&r, a.json)
}
