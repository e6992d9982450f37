//! Throughput micro-bench of the IPC transport: one full nuscenes frame (6 × 1600×900 RGB +
//! 34k LiDAR points, 26.5 MB) loaned, published, received by an echo on another thread that
//! answers with a full depth sample (2 × 6 × 288×160 f32), received back — over iceoryx2
//! shared memory. Latency percentiles between two processes, side by side with a Unix
//! socket, come from `nexo transport`; this is for comparing code changes.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use nexo::calib::shipped_rig;
use nexo::ipc::client::Client;
use nexo::ipc::echo::Echo;
use nexo::ipc::now_us;

fn benches(c: &mut Criterion) {
    let rig = shipped_rig("nuscenes").unwrap();
    let service = format!("nexo/bench-ipc-{}", std::process::id());
    let depth_len = rig.len() * 288 * 160;
    let mut client = Client::open(&service, &rig, 34_000, 4).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let echo = {
        let (service, stop) = (service.clone(), stop.clone());
        std::thread::spawn(move || {
            let mut echo = Echo::open(&service, depth_len).unwrap();
            ready_tx.send(()).unwrap();
            while !stop.load(Ordering::Relaxed) {
                echo.serve_once(Duration::from_millis(20)).unwrap();
            }
        })
    };
    // Frames published before the echo subscribed would be lost (no history).
    ready_rx.recv().unwrap();
    let mut g = c.benchmark_group("ipc");
    g.sample_size(50);
    g.bench_function("frame_round_trip_nuscenes", |b| {
        b.iter(|| {
            let loan = client.loan_frame().unwrap();
            let seq = client.publish(loan, now_us(), 34_000).unwrap();
            loop {
                let d = client
                    .receive_depth(Some(Duration::from_secs(5)))
                    .unwrap()
                    .expect("the echo answers");
                if d.header().sequence == seq {
                    break d.depth().len();
                }
            }
        })
    });
    g.finish();
    stop.store(true, Ordering::Relaxed);
    echo.join().unwrap();
}

criterion_group!(ipc, benches);
criterion_main!(ipc);
