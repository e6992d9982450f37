//! The sidecar between real processes over iceoryx2: frames answered, malformed headers
//! rejected and counted, a killed publisher or sidecar recovers, a dead consumer does not
//! block, SIGTERM leaves no shared memory behind. Each test uses its own service name.

use std::io::{BufRead, BufReader};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};

use nexo::calib::{shipped_rig, Rig};
use nexo::ipc::client::Client;
use nexo::ipc::{nexo_depth_status, now_us};

fn service(name: &str) -> String {
    format!("nexo/test-{}-{name}", std::process::id())
}

/// A 2-camera 400×225 rig file: fast frames.
fn rig_file(tag: &str) -> (Rig, String) {
    let r = shipped_rig("nuscenes").unwrap();
    let rig = Rig::new(vec![
        r.cameras[0].resized(400, 225),
        r.cameras[5].resized(400, 225),
    ])
    .unwrap();
    let p = std::env::temp_dir().join(format!("nexo-sidecar-{}-{tag}.toml", std::process::id()));
    std::fs::write(&p, nexo::calib::rig_to_toml(&rig)).unwrap();
    (rig, p.display().to_string())
}

struct Proc {
    child: Child,
    out: BufReader<ChildStdout>,
}

impl Proc {
    fn sidecar(svc: &str, rig: &str, extra: &[&str]) -> Proc {
        let mut child = Command::new(env!("CARGO_BIN_EXE_nexo"))
            .args([
                "sidecar",
                "--rig",
                rig,
                "--service",
                svc,
                "--pool-mib",
                "128",
            ])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        let mut out = BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        out.read_line(&mut line).unwrap();
        assert!(line.starts_with("sidecar ready"), "{line:?}");
        Proc { child, out }
    }

    fn publisher(svc: &str, rig: &str, frames: u64, hz: f64, extra: &[&str]) -> Child {
        Command::new(env!("CARGO_BIN_EXE_nexo"))
            .args([
                "publish",
                "--rig",
                rig,
                "--service",
                svc,
                "--frames",
                &frames.to_string(),
                "--hz",
                &hz.to_string(),
                "--json",
            ])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap()
    }

    fn signal(&self, sig: &str) {
        assert!(Command::new("kill")
            .arg(format!("-{sig}"))
            .arg(self.child.id().to_string())
            .status()
            .unwrap()
            .success());
    }

    /// SIGTERM, then the sidecar's final statistics line.
    fn stop(mut self) -> serde_json::Value {
        self.signal("TERM");
        let mut last = String::new();
        for l in self.out.lines().map_while(Result::ok) {
            last = l;
        }
        let st = self.child.wait().unwrap();
        assert!(st.success(), "sidecar exit {st:?}");
        serde_json::from_str(&last).unwrap_or_else(|e| panic!("{e}: {last:?}"))
    }
}

fn output_json(child: Child) -> serde_json::Value {
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "publisher failed");
    serde_json::from_slice(&o.stdout).unwrap()
}

fn shm_files(svc: &str) -> Vec<String> {
    let needle = svc.replace('/', "_");
    let mut v = Vec::new();
    for dir in ["/dev/shm", "/tmp/iceoryx2"] {
        if let Ok(rd) = std::fs::read_dir(dir) {
            v.extend(
                rd.filter_map(|e| e.ok())
                    .map(|e| e.file_name().to_string_lossy().to_string())
                    .filter(|n| n.contains(&needle)),
            );
        }
    }
    v
}

#[test]
fn every_frame_is_answered_and_malformed_headers_are_counted() {
    let svc = service("basic");
    let (_, rig) = rig_file("basic");
    let sc = Proc::sidecar(&svc, &rig, &[]);
    let r = output_json(Proc::publisher(
        &svc,
        &rig,
        20,
        8.0,
        &["--malformed-every", "5"],
    ));
    assert_eq!(r["frames_sent"], 20);
    assert_eq!(r["unanswered"], 0, "{r}");
    assert_eq!(
        r["depth_received"].as_u64().unwrap() + r["dropped"].as_u64().unwrap(),
        20
    );
    assert!(r["dropped"].as_u64().unwrap() >= 4, "{r}");
    let st = sc.stop();
    // 4 malformed frames were sent: each is rejected as malformed, or — on a loaded
    // machine — superseded by a newer frame before the sidecar looked at it.
    let malformed = st["rejected_malformed"].as_u64().unwrap();
    assert!((1..=4).contains(&malformed), "{st}");
    assert_eq!(
        st["inferred"].as_u64().unwrap()
            + st["rejected_malformed"].as_u64().unwrap()
            + st["dropped_superseded"].as_u64().unwrap(),
        20,
        "{st}"
    );
    assert_eq!(
        st["loop_allocations"], 0,
        "the sidecar loop allocated: {st}"
    );
    // SIGTERM cleaned up: nothing of this service left in /dev/shm or /tmp/iceoryx2.
    std::thread::sleep(Duration::from_millis(200));
    assert!(shm_files(&svc).is_empty(), "{:?}", shm_files(&svc));
}

#[test]
fn a_killed_publisher_restarts_and_is_served() {
    let svc = service("pubkill");
    let (_, rig) = rig_file("pubkill");
    let sc = Proc::sidecar(&svc, &rig, &[]);
    let mut p = Proc::publisher(&svc, &rig, 1000, 10.0, &[]);
    std::thread::sleep(Duration::from_millis(1500));
    p.kill().unwrap(); // SIGKILL
    let _ = p.wait();
    let r = output_json(Proc::publisher(&svc, &rig, 10, 5.0, &[]));
    // Served again: every frame of the new stream answered (depth, or a drop record when
    // a loaded machine makes the sidecar slower than the publisher).
    assert_eq!(r["unanswered"], 0, "{r}");
    let got = r["depth_received"].as_u64().unwrap();
    // (≥: a late answer to the killed stream's last frame may arrive too.)
    assert!(got + r["dropped"].as_u64().unwrap() >= 10, "{r}");
    assert!(got >= 1, "{r}");
    let st = sc.stop();
    assert!(st["stream_restarts"].as_u64().unwrap() >= 1, "{st}");
}

#[test]
fn a_killed_sidecar_restarts_and_clients_resume() {
    let svc = service("sckill");
    let (rig, rig_path) = rig_file("sckill");
    let sc = Proc::sidecar(&svc, &rig_path, &[]);
    let mut client = Client::open(&svc, &rig, 1000, 5).unwrap();
    let send = |client: &mut Client| {
        let loan = client.loan_frame().unwrap();
        client.publish(loan, now_us(), 0).unwrap()
    };
    let seq = send(&mut client);
    let d = client
        .receive_depth(Some(Duration::from_secs(20)))
        .unwrap()
        .expect("depth before the kill");
    assert_eq!(
        (d.header().sequence, d.status()),
        (seq, nexo_depth_status::Ok as u32)
    );
    drop(d);
    let Proc { mut child, .. } = sc;
    child.kill().unwrap();
    let _ = child.wait();
    // A new sidecar on the same service: stale resources of the dead one are cleaned.
    let sc = Proc::sidecar(&svc, &rig_path, &[]);
    let t0 = Instant::now();
    let mut got = false;
    while t0.elapsed() < Duration::from_secs(30) && !got {
        let seq = send(&mut client);
        while let Some(d) = client.receive_depth(Some(Duration::from_secs(2))).unwrap() {
            if d.header().sequence == seq && d.status() == nexo_depth_status::Ok as u32 {
                got = true;
                break;
            }
        }
    }
    assert!(got, "the client got no depth from the restarted sidecar");
    drop(client);
    sc.stop();
}

#[test]
fn a_dead_consumer_never_blocks_the_sidecar() {
    let svc = service("slow");
    let (_, rig) = rig_file("slow");
    let sc = Proc::sidecar(&svc, &rig, &[]);
    // A client that publishes but never reads its depth samples (they pile up and are
    // overwritten) — the sidecar keeps inferring.
    let r = output_json(Proc::publisher(&svc, &rig, 30, 5.0, &["--no-receive"]));
    assert_eq!(r["frames_sent"], 30);
    let st = sc.stop();
    // More samples than the client's queue holds (DEPTH_BUFFER = 8) were published, so the
    // sidecar went on past a full, unread queue; every frame is accounted for.
    let n = |k: &str| st[k].as_u64().unwrap();
    assert!(n("inferred") > 8, "{st}");
    assert_eq!(
        n("inferred") + n("dropped_superseded") + n("dropped_deadline"),
        30,
        "{st}"
    );
}

/// Degraded input end to end through the sidecar: each case gives depth or a typed drop
/// status, and the loop keeps answering afterwards.
#[test]
fn degraded_input_gives_depth_or_a_typed_status() {
    let svc = service("degraded");
    let (rig, rig_path) = rig_file("degraded");
    let sc = Proc::sidecar(&svc, &rig_path, &[]);
    // A client with room for 1e6 LiDAR points (over the runtime's 300k cap).
    let mut client = Client::open(&svc, &rig, 1_000_000, 4).unwrap();
    let answer = |client: &mut Client, seq: u64| -> (u32, u64) {
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(30) {
            if let Some(d) = client.receive_depth(Some(Duration::from_secs(5))).unwrap() {
                if d.header().sequence == seq {
                    let ok = d.status() == nexo_depth_status::Ok as u32;
                    if ok {
                        assert!(d.depth().iter().all(|x| x.is_finite() && *x > 0.0));
                    }
                    return (d.status(), d.header().calibration_generation);
                }
            }
        }
        panic!("no answer for frame {seq}");
    };
    let ok = nexo_depth_status::Ok as u32;

    // LiDAR absent.
    let loan = client.loan_frame().unwrap();
    let seq = client.publish(loan, now_us(), 0).unwrap();
    let (st, generation) = answer(&mut client, seq);
    assert_eq!(st, ok, "no LiDAR");

    // 1e6 points: truncated to the cap deterministically, still depth.
    let mut loan = client.loan_frame().unwrap();
    for (i, p) in loan.lidar_mut().chunks_exact_mut(4).enumerate() {
        let a = i as f32 * 0.001;
        p.copy_from_slice(&[10.0 * a.cos(), 10.0 * a.sin(), (i % 7) as f32 * 0.3, 0.5]);
    }
    let seq = client.publish(loan, now_us(), 1_000_000).unwrap();
    assert_eq!(answer(&mut client, seq).0, ok, "1e6 points");

    // Timestamps going backwards: depth, or — when the backdated frame is older than the
    // 500 ms deadline by the time inference starts on a loaded machine — a typed drop.
    let t = now_us();
    for back_ms in [100, 300] {
        let loan = client.loan_frame().unwrap();
        let seq = client.publish(loan, t - back_ms * 1000, 0).unwrap();
        let st = answer(&mut client, seq).0;
        assert!(
            st == ok || st == nexo_depth_status::DroppedDeadline as u32,
            "capture time -{back_ms} ms: status {st}"
        );
    }

    // A camera missing from the frame (zero-size image): rejected as malformed, typed.
    let mut loan = client.loan_frame().unwrap();
    loan.header_mut().cameras[1].width = 0;
    loan.header_mut().cameras[1].height = 0;
    let seq = client.publish(loan, now_us(), 0).unwrap();
    assert_eq!(
        answer(&mut client, seq).0,
        nexo_depth_status::RejectedMalformed as u32,
        "zero-size camera"
    );

    // A camera marked missing (the slot's status): depth for the others, NaN with
    // confidence 0 and status MISSING for it — the frame is not rejected.
    let mut loan = client.loan_frame().unwrap();
    assert!(loan.mark_missing(1));
    assert!(loan.image_mut(1).is_empty());
    let seq = client.publish(loan, now_us(), 0).unwrap();
    let t0 = Instant::now();
    let mut seen = false;
    while !seen && t0.elapsed() < Duration::from_secs(30) {
        if let Some(d) = client.receive_depth(Some(Duration::from_secs(5))).unwrap() {
            if d.header().sequence != seq {
                continue;
            }
            let h = *d.header();
            assert_eq!(d.status(), ok, "missing camera");
            assert_eq!(h.cameras_masked, 1);
            assert_eq!(
                h.camera_status[1],
                nexo::ffi::nexo_camera_status::Missing as u32
            );
            assert_eq!(h.camera_status[0], nexo::ffi::nexo_camera_status::Ok as u32);
            let plane = (h.width * h.height) as usize;
            assert!(d.depth()[plane..2 * plane].iter().all(|x| x.is_nan()));
            assert!(d.confidence()[plane..2 * plane].iter().all(|x| *x == 0.0));
            assert!(d.depth()[..plane].iter().all(|x| x.is_finite() && *x > 0.0));
            seen = true;
        }
    }
    assert!(seen, "no answer for the frame with a missing camera");

    // A calibration with one camera rotated 180° about the vertical: swapped in, depth.
    let mut turned = rig.clone();
    let yaw =
        nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), std::f64::consts::PI);
    turned.cameras[1].rotation = yaw * turned.cameras[1].rotation;
    client.send_calibration(&turned).unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let loan = client.loan_frame().unwrap();
    let seq = client.publish(loan, now_us(), 0).unwrap();
    let (st, g2) = answer(&mut client, seq);
    assert_eq!(st, ok, "after the rotated calibration");
    assert!(
        g2 > generation,
        "calibration generation {generation} → {g2}"
    );

    drop(client);
    let st = sc.stop();
    assert_eq!(st["rejected_malformed"], 1, "{st}");
    assert_eq!(st["calibration_swaps"], 1, "{st}");
    assert_eq!(st["failed"], 0, "{st}");
    assert_eq!(st["loop_allocations"], 0, "{st}");
}

#[test]
fn a_streaming_sidecar_uses_the_pose_in_the_frame_header() {
    let svc = service("stream");
    let (rig, rig_path) = rig_file("stream");
    let model = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/models/tiny/nexo-tiny-stream.onnx"
    );
    let sc = Proc::sidecar(&svc, &rig_path, &["--model", model]);
    let mut client = Client::open(&svc, &rig, 1000, 4).unwrap();
    let answer = |client: &mut Client, seq: u64| -> (u32, u32) {
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(30) {
            if let Some(d) = client.receive_depth(Some(Duration::from_secs(5))).unwrap() {
                if d.header().sequence == seq {
                    return (d.status(), d.header().stream_status);
                }
            }
        }
        panic!("no answer for frame {seq}");
    };
    let ok = nexo_depth_status::Ok as u32;
    let mut pose = nexo::EgoPose::from_matrix(&[
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ]);
    let send = |client: &mut Client, pose: Option<&nexo::EgoPose>, flag: Option<u32>| {
        let mut loan = client.loan_frame().unwrap();
        loan.set_ego_pose(pose);
        if let Some(f) = flag {
            loan.header_mut().pose_valid = f;
        }
        let seq = client.publish(loan, now_us(), 0).unwrap();
        std::thread::sleep(Duration::from_millis(60));
        seq
    };
    use nexo::StreamStatus as S;
    let seq = send(&mut client, Some(&pose), None);
    assert_eq!(answer(&mut client, seq), (ok, S::First as u32));
    pose.translation[0] -= 0.5;
    let seq = send(&mut client, Some(&pose), None);
    assert_eq!(answer(&mut client, seq), (ok, S::Past as u32));
    let seq = send(&mut client, None, None);
    assert_eq!(answer(&mut client, seq), (ok, S::NoPose as u32));
    // A pose flag the sidecar does not understand: refused, typed.
    let seq = send(&mut client, Some(&pose), Some(2));
    assert_eq!(
        answer(&mut client, seq).0,
        nexo_depth_status::RejectedMalformed as u32
    );
    let stats = sc.stop();
    assert_eq!(stats["rejected_malformed"], 1, "{stats}");
}
