//! `nexo soak`, shortened for the test command: 1,200 frames through a real sidecar process
//! on the tiny contract model, a calibration swap every 100 frames and a new publisher
//! process every 300. The 100k-frame run and its figures are in README "Reliability".

use std::process::Command;

#[test]
fn soak_answers_every_frame_without_leaks() {
    let out = Command::new(env!("CARGO_BIN_EXE_nexo"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["soak", "--frames", "1200", "--swap-every", "100"])
        .args(["--restart-every", "300", "--json"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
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
    assert_eq!(n("calibration_swaps_sent"), 4 * 2, "{r}");
    assert_eq!(s("calibration_swaps"), 8, "{r}");
    assert!(s("stream_restarts") >= 3, "{r}");
    // The frame loop allocated nothing, in all 1,200 frames.
    assert_eq!(s("loop_allocations"), 0, "{r}");
    assert_eq!(s("failed") + s("rejected_malformed"), 0, "{r}");
    // Shared memory: no file left behind by a publisher, none by the sidecar after exit.
    assert_eq!(n("shm_files_end"), n("shm_files_warm"), "{r}");
    assert_eq!(n("shm_files_after_exit"), n("shm_files_before"), "{r}");
    // Resident memory after warm-up: flat within 8 MiB over 900 frames (a leak of one
    // small frame's worth per frame would add ~100 MiB).
    assert!(r["rss_delta_kib"].as_i64().unwrap() < 8 << 10, "{r}");
}
