//! `nexo transport`: the cost of moving one full frame to the sidecar and its depth back,
//! between two real processes, iceoryx2 zero-copy against a Unix domain socket that copies
//! the same bytes — interleaved in blocks in one run, so that both see the same machine.

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use clap::Args;
use hdrhistogram::Histogram;
use nexo::bench::{histogram, record, summary, Summary};
use nexo::calib::resolve_rig;
use nexo::ipc::client::Client;
use nexo::ipc::echo::Echo;
use nexo::ipc::now_us;
use serde_json::json;

/// The network output of the shipped model per camera: depth + confidence at 288×160.
const OUT_PER_CAMERA: usize = 288 * 160;

#[derive(Args, Debug)]
pub struct TransportArgs {
    #[arg(long, default_value = "nuscenes")]
    rig: String,
    /// Measured frames per transport.
    #[arg(long, default_value_t = 200)]
    frames: usize,
    /// LiDAR points per frame (4 floats each).
    #[arg(long, default_value_t = 34_000)]
    points: usize,
    #[arg(long)]
    json: bool,
    /// (internal) Serve as the echo peer on this service and socket.
    #[arg(long, hide = true, requires = "echo_socket")]
    echo_service: Option<String>,
    #[arg(long, hide = true)]
    echo_socket: Option<PathBuf>,
}

pub fn run(a: TransportArgs) -> Result<(), String> {
    let rig = resolve_rig(&a.rig).map_err(|e| e.to_string())?;
    let depth_len = rig.len() * OUT_PER_CAMERA;
    if let (Some(svc), Some(sock)) = (&a.echo_service, &a.echo_socket) {
        return serve(svc, sock, depth_len);
    }
    let tag = format!("{}-{}", std::process::id(), now_us());
    let service = format!("nexo/transport-{tag}");
    let sock = std::env::temp_dir().join(format!("nexo-transport-{tag}.sock"));
    let mut client = Client::open(&service, &rig, a.points, 4).map_err(|e| e.to_string())?;
    let frame_len = client.frame_len();
    let mut child = Command::new(std::env::current_exe().map_err(|e| e.to_string())?)
        .args([
            "transport",
            "--rig",
            &a.rig,
            "--echo-service",
            &service,
            "--echo-socket",
        ])
        .arg(&sock)
        .stdin(Stdio::null())
        .spawn()
        .map_err(|e| format!("starting the echo process: {e}"))?;
    let t0 = Instant::now();
    let mut stream = loop {
        match UnixStream::connect(&sock) {
            Ok(s) => break s,
            Err(_) if t0.elapsed() < Duration::from_secs(20) => {
                std::thread::sleep(Duration::from_millis(20))
            }
            Err(e) => return Err(format!("echo socket {}: {e}", sock.display())),
        }
    };
    // The UDS side sends exactly the bytes of one frame slice, from a buffer filled the
    // same way the iceoryx2 frame is (so neither side pays for first-touch faults).
    let mut uds_frame = vec![0u8; frame_len];
    let mut uds_depth = vec![0u8; 2 * depth_len * 4];
    let mut h = [histogram(), histogram(), histogram(), histogram()]; // iox in/out, uds in/out
    let warm = 5;
    let block = 10;
    let (mut done_iox, mut done_uds) = (0usize, 0usize);
    let mut seq = 0u64;
    while done_iox < a.frames + warm || done_uds < a.frames + warm {
        for _ in 0..block {
            if done_iox >= a.frames + warm {
                break;
            }
            let (i, o) = iceoryx_round(&mut client, &mut seq)?;
            if done_iox >= warm {
                record(&mut h[0], i * 1000);
                record(&mut h[1], o * 1000);
            }
            done_iox += 1;
        }
        for _ in 0..block {
            if done_uds >= a.frames + warm {
                break;
            }
            uds_frame[done_uds % frame_len] ^= 1; // not the same bytes every time
            let (i, o) = uds_round(&mut stream, &uds_frame, &mut uds_depth)?;
            if done_uds >= warm {
                record(&mut h[2], i * 1000);
                record(&mut h[3], o * 1000);
            }
            done_uds += 1;
        }
    }
    drop(stream); // the echo process exits at EOF
    let _ = child.wait();
    let _ = std::fs::remove_file(&sock);
    report(&a, frame_len, depth_len * 8, &h);
    Ok(())
}

/// One frame through iceoryx2: (publish → echo has it, echo publish → we have it) in µs.
fn iceoryx_round(client: &mut Client, seq: &mut u64) -> Result<(u64, u64), String> {
    let mut loan = client.loan_frame().map_err(|e| e.to_string())?;
    let n = loan.payload_mut().len();
    loan.payload_mut()[(*seq as usize) % n] ^= 1;
    *seq = client
        .publish(loan, now_us(), 0)
        .map_err(|e| e.to_string())?;
    loop {
        let s = client
            .receive_depth(Some(Duration::from_secs(10)))
            .map_err(|e| e.to_string())?
            .ok_or("no answer from the echo process in 10 s")?;
        let got = now_us();
        let h = *s.header();
        if h.sequence == *seq {
            return Ok((
                h.received_us.saturating_sub(h.frame_publish_us),
                got.saturating_sub(h.published_us),
            ));
        }
    }
}

/// One frame through the socket: (send start → echo has every byte, echo send start → we
/// have every byte) in µs.
fn uds_round(s: &mut UnixStream, frame: &[u8], depth: &mut [u8]) -> Result<(u64, u64), String> {
    let io = |e: std::io::Error| format!("unix socket: {e}");
    let t_send = now_us();
    s.write_all(&t_send.to_le_bytes()).map_err(io)?;
    s.write_all(&(frame.len() as u64).to_le_bytes())
        .map_err(io)?;
    s.write_all(frame).map_err(io)?;
    let mut hdr = [0u8; 16];
    s.read_exact(&mut hdr).map_err(io)?;
    s.read_exact(depth).map_err(io)?;
    let got = now_us();
    let t_recv = u64::from_le_bytes(hdr[..8].try_into().unwrap_or_default());
    let t_pub = u64::from_le_bytes(hdr[8..].try_into().unwrap_or_default());
    Ok((t_recv.saturating_sub(t_send), got.saturating_sub(t_pub)))
}

/// The echo process: iceoryx2 on this thread, the socket on another, until the socket
/// closes.
fn serve(service: &str, sock: &std::path::Path, depth_len: usize) -> Result<(), String> {
    let mut echo = Echo::open(service, depth_len).map_err(|e| e.to_string())?;
    let _ = std::fs::remove_file(sock);
    let listener = UnixListener::bind(sock).map_err(|e| format!("{}: {e}", sock.display()))?;
    let (done_tx, done_rx) = std::sync::mpsc::channel::<()>();
    std::thread::spawn(move || {
        let _ = uds_echo(listener, depth_len);
        let _ = done_tx.send(());
    });
    while done_rx.try_recv().is_err() {
        echo.serve_once(Duration::from_millis(50))
            .map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// Socket protocol: [send time u64][length u64][frame bytes] in, [received u64][sent u64]
/// [depth bytes] back.
fn uds_echo(listener: UnixListener, depth_len: usize) -> std::io::Result<()> {
    let (mut s, _) = listener.accept()?;
    let depth = vec![1u8; 2 * depth_len * 4];
    let mut frame: Vec<u8> = Vec::new();
    let mut hdr = [0u8; 16];
    loop {
        if s.read_exact(&mut hdr).is_err() {
            return Ok(()); // EOF: the bench is over
        }
        let len = u64::from_le_bytes(hdr[8..].try_into().unwrap_or_default()) as usize;
        if len > 1 << 30 {
            return Err(std::io::Error::other("frame length over 1 GiB"));
        }
        frame.resize(len, 0); // allocates once: every frame has the same length
        s.read_exact(&mut frame)?;
        let t_recv = now_us();
        s.write_all(&t_recv.to_le_bytes())?;
        s.write_all(&now_us().to_le_bytes())?;
        s.write_all(&depth)?;
    }
}

fn report(a: &TransportArgs, frame_len: usize, depth_bytes: usize, h: &[Histogram<u64>; 4]) {
    let s: Vec<Summary> = h.iter().map(summary).collect();
    let us = |x: f64| x * 1e3;
    let ratio = |a: f64, b: f64| if b > 0.0 { a / b } else { f64::NAN };
    if a.json {
        let one = |x: &Summary| json!({"p50_us": us(x.p50_ms), "p99_us": us(x.p99_ms), "p999_us": us(x.p999_ms), "max_us": us(x.max_ms)});
        println!(
            "{}",
            json!({
                "rig": a.rig, "frames": a.frames, "frame_bytes": frame_len, "depth_bytes": depth_bytes,
                "iceoryx2": {"frame": one(&s[0]), "depth": one(&s[1])},
                "unix_socket": {"frame": one(&s[2]), "depth": one(&s[3])},
                "frame_p50_ratio": ratio(s[0].p50_ms, s[2].p50_ms),
                "frame_p99_ratio": ratio(s[0].p99_ms, s[2].p99_ms),
                "depth_p50_ratio": ratio(s[1].p50_ms, s[3].p50_ms),
            })
        );
        return;
    }
    println!(
        "transport, {} frames each, interleaved in blocks of 10: frame {:.1} MB in, depth {:.1} MB out",
        a.frames,
        frame_len as f64 / 1e6,
        depth_bytes as f64 / 1e6
    );
    println!("| path | p50 µs | p99 µs | p99.9 µs | max µs |");
    println!("|---|---|---|---|---|");
    for (name, x) in [
        ("iceoryx2 frame → sidecar", &s[0]),
        ("iceoryx2 depth → client", &s[1]),
        ("Unix socket frame → sidecar", &s[2]),
        ("Unix socket depth → client", &s[3]),
    ] {
        println!(
            "| {name} | {:.1} | {:.1} | {:.1} | {:.1} |",
            us(x.p50_ms),
            us(x.p99_ms),
            us(x.p999_ms),
            us(x.max_ms)
        );
    }
    println!(
        "iceoryx2 / Unix socket, p50: frame {:.4}, depth {:.4}",
        ratio(s[0].p50_ms, s[2].p50_ms),
        ratio(s[1].p50_ms, s[3].p50_ms)
    );
}
