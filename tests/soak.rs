//! `nexo soak`, shortened for the test command: 1,200 frames through a real sidecar process
//! on the tiny contract model, a calibration swap every 100 frames and a new publisher
//! process every 300; and the fault soak, shortened: 600 frames, the publisher SIGKILLed
//! every ~150, malformed headers, cameras missing, LiDAR dropped, calibration swaps and a
//! CPU hog. The long runs and their figures are in README "Reliability".

use std::process::Command;
use std::sync::Mutex;

/// The soaks count every iceoryx2 file in /dev/shm: they run one at a time.
static SHM: Mutex<()> = Mutex::new(());

/// `nexo soak <args> --json`, one at a time; its JSON result.
fn soak(args: &[&str]) -> serde_json::Value {
    let _one = SHM.lock().unwrap_or_else(|e| e.into_inner());
    let out = Command::new(env!("CARGO_BIN_EXE_nexo"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .arg("soak")
        .args(args)
        .arg("--json")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn soak_answers_every_frame_without_leaks() {
    let r = soak(&[
        "--frames",
        "1200",
        "--swap-every",
        "100",
        "--restart-every",
        "300",
    ]);
    let n = |k: &str| {
        r[k].as_u64()
            .unwrap_or_else(|| panic!("{k} missing in {r}"))
    };
    let sc = &r["sidecar"];
    let s = |k: &str| {
        sc[k]
            .as_u64()
            .unwrap_or_else(|| panic!("sidecar.{k} missing in {r}"))
    };
    assert_eq!(n("frames_sent"), 1200);
    // Lockstep: every frame is answered, with depth or a drop record.
    assert_eq!(n("unanswered"), 0, "{r}");
    assert_eq!(n("answered_depth") + n("answered_dropped"), 1200, "{r}");
    assert!(n("answered_depth") >= 1100, "{r}");
    assert_eq!(n("publisher_processes"), 4);
    // One schedule over the run (frames 100, 200, …, 1100), whichever publisher sends them.
    assert_eq!(n("calibration_swaps_sent"), 11, "{r}");
    assert_eq!(s("calibration_swaps"), 11, "{r}");
    assert!(s("stream_restarts") >= 3, "{r}");
    // The frame loop allocated nothing, in all 1,200 frames.
    assert_eq!(s("loop_allocations"), 0, "{r}");
    assert_eq!(s("failed") + s("rejected_malformed"), 0, "{r}");
    // Shared memory: no file left behind by a publisher (none above the warm-up's most),
    // none by the sidecar after exit.
    assert!(n("shm_files_end") <= n("shm_files_warm"), "{r}");
    assert_eq!(n("shm_files_after_exit"), n("shm_files_before"), "{r}");
    // Resident memory after warm-up: flat within 8 MiB over 900 frames (a leak of one
    // small frame's worth per frame would add ~100 MiB).
    assert!(r["rss_delta_kib"].as_i64().unwrap() < 8 << 10, "{r}");
    // The sidecar's private memory (where a leak of its own shows): within 1 MiB.
    assert!(r["rss_anon_delta_kib"].as_i64().unwrap() < 1 << 10, "{r}");
}

#[test]
fn fault_soak_accounts_for_every_frame() {
    let r = soak(&[
        "--frames",
        "600",
        "--faults",
        "--kill-every",
        "150",
        "--seed",
        "3",
    ]);
    let at = |p: &str| {
        r.pointer(p)
            .and_then(|v| v.as_u64())
            .unwrap_or_else(|| panic!("{p} missing in {r}"))
    };
    let sent = at("/frames_sent");
    assert_eq!(sent, 600);
    // Every frame is answered, except those in flight when their publisher was killed,
    // which are counted; the sidecar accounts for every frame it was sent (plus at most
    // one per kill whose publish the kill interrupted before the trace line).
    let answered = at("/answered_depth") + at("/answered_dropped");
    assert_eq!(at("/unanswered"), 0, "{r}");
    assert_eq!(answered + at("/in_flight_at_kill"), sent, "{r}");
    assert!(
        at("/in_flight_answered_to_next_publisher") <= at("/in_flight_at_kill"),
        "{r}"
    );
    let acc = at("/sidecar_accounted");
    assert!(
        acc >= sent && acc <= sent + at("/killed_mid_publish"),
        "{r}"
    );
    // The faults happened as scheduled and were answered as they should be.
    let kills = at("/faults/publisher_kills");
    assert!((3..=4).contains(&kills), "{r}");
    assert_eq!(at("/publisher_processes"), kills + 1, "{r}");
    assert_eq!(at("/faults/dead_nodes_cleaned"), kills, "{r}");
    assert_eq!(at("/faults/malformed_frames"), 6, "{r}");
    assert_eq!(at("/faults/missing_camera_frames"), 6, "{r}");
    assert_eq!(at("/faults/lidar_dropped_frames"), 12, "{r}");
    assert_eq!(at("/faults/calibration_swaps"), 2, "{r}");
    assert_eq!(at("/sidecar/calibration_swaps"), 2, "{r}");
    let in_flight = at("/in_flight_at_kill");
    assert!(at("/answers/rejected_malformed") + in_flight >= 6, "{r}");
    assert!(at("/answers/rejected_malformed") <= 6, "{r}");
    // A missing camera never rejects the frame: its depth comes back with that camera
    // flagged, NaN depth and zero confidence there, finite depth everywhere else.
    assert!(at("/faults/missing_camera_flagged") + in_flight >= 6, "{r}");
    assert_eq!(at("/faults/camera_mask_errors"), 0, "{r}");
    assert_eq!(at("/sidecar/failed") + at("/answers/failed"), 0, "{r}");
    assert_eq!(at("/sidecar/loop_allocations"), 0, "{r}");
    // No frame is late on the tiny model, hog or not: a miss would come with its cause.
    let misses: u64 = r["deadline_misses"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(misses, 0, "{r}");
    assert_eq!(
        at("/e2e_under_hog/frames") + at("/e2e/frames"),
        answered,
        "{r}"
    );
    assert!(at("/e2e_under_hog/frames") > 100, "{r}");
    // What killed publishers left in /dev/shm is gone once their dead nodes are cleaned.
    assert!(at("/shm_files_end") <= at("/shm_files_warm"), "{r}");
    assert_eq!(at("/shm_files_after_exit"), at("/shm_files_before"), "{r}");
    assert!(r["rss_delta_kib"].as_i64().unwrap() < 8 << 10, "{r}");
    // The sidecar's private memory (where a leak of its own shows): within 1 MiB.
    assert!(r["rss_anon_delta_kib"].as_i64().unwrap() < 1 << 10, "{r}");
}
