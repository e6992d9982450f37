//! ROS 2 recordings through the `nexo` binary: recordings written by Foxglove's Python
//! writer (`mcap-ros2-support`, an independent implementation: `python/tools/
//! dataset_to_mcap.py`) and by nexo's own, read back by Foxglove's Python reader; accuracy
//! against the ground truth beside the same frames read from nexo's dataset folder; and
//! broken recordings, each refused with an error that names what is wrong and no output
//! file left behind.
//!
//! A rosbag2 bag as a ROS 2 logger leaves it (a folder with `metadata.yaml` and one MCAP
//! file) comes from `rosbags`, a reimplementation of rosbag2's writer with the ROS 2 Humble
//! message definitions (`python/tools/dataset_to_rosbag2.py`).
//!
//! The Python cases need `python3` with `mcap-ros2-support` and `rosbags` (`.ci/run`
//! installs them). Without them they say so and pass, unless `NEXO_REQUIRE_MCAP_PY` is set
//! (CI sets it).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

fn nexo() -> Command {
    Command::new(env!("CARGO_BIN_EXE_nexo"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("nexo-rec-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn json_of(out: &Output) -> Value {
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "not JSON ({e}): {}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    })
}

/// Whether the independent Python writers and reader are here.
fn python_mcap() -> bool {
    let ok = Command::new("python3")
        .args([
            "-c",
            "import mcap_ros2.writer, mcap_ros2.reader, rosbags.rosbag2",
        ])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        assert!(
            std::env::var("NEXO_REQUIRE_MCAP_PY").is_err(),
            "python3 with mcap-ros2-support is required (NEXO_REQUIRE_MCAP_PY is set)"
        );
        eprintln!("SKIPPED: python3 with mcap-ros2-support and rosbags is not installed");
    }
    ok
}

fn helper() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("python/tools/dataset_to_mcap.py")
}

/// A small nexo synth dataset folder.
fn dataset(dir: &Path, frames: u32) -> PathBuf {
    let ds = dir.join("ds");
    run(nexo()
        .args([
            "synth",
            "--frames",
            &frames.to_string(),
            "--size",
            "160x90",
            "--seed",
            "5",
        ])
        .args(["--no-shadows", "--out"])
        .arg(&ds));
    ds
}

fn to_mcap(ds: &Path, out: &Path, extra: &[&str]) -> Output {
    Command::new("python3")
        .arg(helper())
        .arg(ds)
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

fn eval_abs_rel(args: &[&str], path: &Path) -> (u64, f64) {
    let out = run(nexo().arg("eval").args(args).arg(path).arg("--json"));
    let r = json_of(&out);
    (
        r["frames"].as_u64().unwrap(),
        r["abs_rel"].as_f64().unwrap(),
    )
}

/// Python's reader over an output recording: per topic, the count, the stamps, the
/// frame_ids, sizes and encodings, and (depth topics) how many values are finite > 0.
fn read_back(path: &Path) -> Value {
    let script = r#"
import json, math, struct, sys
from collections import defaultdict
from mcap_ros2.reader import read_ros2_messages
out = defaultdict(lambda: {"count": 0, "stamps": [], "frame_ids": set(), "sizes": set(),
                           "encodings": set(), "positive": 0, "values": 0})
for m in read_ros2_messages(sys.argv[1]):
    t = out[m.channel.topic]
    t["count"] += 1
    msg = m.ros_msg
    h = getattr(msg, "header", None)
    if h is not None:
        t["stamps"].append(h.stamp.sec * 10**9 + h.stamp.nanosec)
        t["frame_ids"].add(h.frame_id)
    if hasattr(msg, "encoding"):
        t["sizes"].add((msg.width, msg.height))
        t["encodings"].add(msg.encoding)
        if msg.encoding == "32FC1":
            vals = struct.unpack(f"<{len(msg.data) // 4}f", bytes(msg.data))
            t["values"] += len(vals)
            t["positive"] += sum(1 for v in vals if math.isfinite(v) and v > 0)
    elif hasattr(msg, "distortion_model"):
        t["sizes"].add((msg.width, msg.height))
print(json.dumps({k: {kk: sorted(vv) if isinstance(vv, set) else vv for kk, vv in v.items()}
                  for k, v in out.items()}))
"#;
    let out = Command::new("python3")
        .args(["-c", script])
        .arg(path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// (topic, width, height) of every Image and CameraInfo message (0 × 0 for others), read
/// with the `mcap` crate and nexo's decoders.
fn read_topics(path: &Path) -> Vec<(String, u32, u32)> {
    use nexo::recording::msgs::{CameraInfo, Image};
    let bytes = std::fs::read(path).unwrap();
    let mut out = Vec::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let schema = m.channel.schema.as_ref().unwrap().name.clone();
        let (w, h) = match schema.as_str() {
            "sensor_msgs/msg/Image" => {
                let i = Image::decode(&m.data).unwrap();
                (i.width, i.height)
            }
            "sensor_msgs/msg/CameraInfo" => {
                let i = CameraInfo::decode(&m.data).unwrap();
                (i.width, i.height)
            }
            _ => (0, 0),
        };
        out.push((m.channel.topic.clone(), w, h));
    }
    out
}

const CAMS: [&str; 6] = [
    "cam_front",
    "cam_front_right",
    "cam_back_right",
    "cam_back",
    "cam_back_left",
    "cam_front_left",
];

#[test]
fn a_recording_from_the_python_writer_round_trips() {
    if !python_mcap() {
        return;
    }
    let dir = tmp("python");
    let ds = dataset(&dir, 3);
    for images in ["png", "bgr8"] {
        let input = dir.join(format!("in-{images}.mcap"));
        let o = to_mcap(&ds, &input, &["--images", images]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let output = dir.join(format!("out-{images}.mcap"));
        let s = json_of(&run(nexo()
            .args(["infer", "--mcap"])
            .arg(&input)
            .arg("--out")
            .arg(&output)
            .arg("--json")));
        assert_eq!(s["frames"], 3, "{s}");
        assert_eq!(s["sweeps"], 3, "{s}");
        assert_eq!(s["lidar_topic"], "/velodyne_points");
        assert!(s["skipped_frames"].as_object().unwrap().is_empty(), "{s}");
        for c in CAMS {
            assert_eq!(s["camera_missing"][c], 0, "{s}");
        }
        // The helper stamps camera k 7·k ms after its sweep.
        assert_eq!(
            s["sync_offset_us"]["max"].as_u64().unwrap() / 1000,
            35,
            "{s}"
        );
        let back = read_back(&output);
        let input_back = read_back(&input);
        let image_topic = |c: &str| match images {
            "png" => format!("/{c}/image/compressed"),
            _ => format!("/{c}/image_raw"),
        };
        // The input is copied through, message for message.
        for (topic, t) in input_back.as_object().unwrap() {
            assert_eq!(back[topic]["count"], t["count"], "{topic}");
        }
        for c in CAMS {
            let depth = &back[format!("/{c}/depth")];
            assert_eq!(depth["count"], 3, "{c}");
            assert_eq!(depth["encodings"], serde_json::json!(["32FC1"]));
            assert_eq!(depth["sizes"], serde_json::json!([[160, 90]]));
            assert_eq!(
                depth["frame_ids"],
                serde_json::json!([format!("{c}_optical")])
            );
            // Depth carries the stamps of the images it was inferred from.
            assert_eq!(depth["stamps"], input_back[image_topic(c)]["stamps"], "{c}");
            assert_eq!(
                depth["positive"], depth["values"],
                "{c}: every depth value of a present camera is finite and positive"
            );
            let conf = &back[format!("/{c}/depth/confidence")];
            assert_eq!(conf["count"], 3);
            assert_eq!(conf["stamps"], depth["stamps"]);
            let info = &back[format!("/{c}/depth/camera_info")];
            assert_eq!(info["count"], 3);
            assert_eq!(info["sizes"], serde_json::json!([[160, 90]]));
        }
        // Accuracy: the recording scores as the same frames read from the folder.
        let (n_rec, rec) = eval_abs_rel(&["--mcap"], &input);
        let (n_ds, folder) = eval_abs_rel(&["--data"], &ds);
        assert_eq!((n_rec, n_ds), (3, 3));
        assert!(
            (rec - folder).abs() < 1e-4,
            "{images}: AbsRel {rec} from the recording, {folder} from the folder"
        );
        assert!(rec < 0.5, "AbsRel {rec}");
    }
}

#[test]
fn a_rosbag2_bag_runs_unchanged() {
    if !python_mcap() {
        return;
    }
    let dir = tmp("rosbag2");
    let ds = dataset(&dir, 2);
    let bag = dir.join("bag");
    let o = Command::new("python3")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("python/tools/dataset_to_rosbag2.py"))
        .arg(&ds)
        .arg(&bag)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(bag.join("metadata.yaml").is_file());
    // The bag folder itself, as `ros2 bag record` leaves it.
    let s = json_of(&run(nexo()
        .args(["infer", "--mcap"])
        .arg(&bag)
        .arg("--out")
        .arg(dir.join("depth.mcap"))
        .args(["--only-depth", "--json"])));
    assert_eq!(s["frames"], 2, "{s}");
    assert_eq!(s["lidar_topic"], "/lidar/points");
    for c in CAMS {
        assert_eq!(s["camera_missing"][c], 0, "{s}");
    }
    let (n_bag, from_bag) = eval_abs_rel(&["--mcap"], &bag);
    let (n_ds, folder) = eval_abs_rel(&["--data"], &ds);
    assert_eq!((n_bag, n_ds), (2, 2));
    assert!(
        (from_bag - folder).abs() < 1e-4,
        "AbsRel {from_bag} from the bag, {folder} from the folder"
    );
}

#[test]
fn jpeg_recording_scores_within_a_hundredth_of_png() {
    let dir = tmp("jpeg");
    let mut scores = Vec::new();
    for f in ["png", "jpeg"] {
        let p = dir.join(format!("{f}.mcap"));
        run(nexo()
            .args([
                "synth",
                "--format",
                "mcap",
                "--image-format",
                f,
                "--frames",
                "3",
            ])
            .args(["--size", "256x144", "--seed", "11", "--no-shadows", "--out"])
            .arg(&p));
        let (n, a) = eval_abs_rel(&["--mcap"], &p);
        assert_eq!(n, 3);
        scores.push(a);
    }
    assert!(
        (scores[0] - scores[1]).abs() <= 0.01,
        "AbsRel PNG {} vs JPEG {}",
        scores[0],
        scores[1]
    );
}

/// nexo's own recording: cameras chosen, a sync window that leaves one out (masked),
/// only nexo's topics written, at the camera's size and at the network's.
#[test]
fn cameras_outside_the_sync_window_are_masked_and_counted() {
    let dir = tmp("sync");
    let input = dir.join("drive.mcap");
    run(nexo()
        .args([
            "synth", "--format", "mcap", "--frames", "2", "--size", "160x90",
        ])
        .args(["--stagger-ms", "10", "--no-shadows", "--out"])
        .arg(&input));
    let output = dir.join("out.mcap");
    let s = json_of(&run(nexo()
        .args(["infer", "--mcap"])
        .arg(&input)
        .arg("--out")
        .arg(&output)
        .args(["--cameras", "cam_front,/cam_back_right,cam_back_left"])
        .args(["--sync-ms", "25", "--only-depth", "--json"])));
    assert_eq!(
        s["cameras"],
        serde_json::json!(["cam_front", "cam_back_right", "cam_back_left"])
    );
    assert_eq!(s["frames"], 2, "{s}");
    // Camera k fires 10·k ms after the sweep: cam_back_left (k = 4) is outside 25 ms.
    assert_eq!(s["camera_missing"]["cam_front"], 0);
    assert_eq!(s["camera_missing"]["cam_back_right"], 0);
    assert_eq!(s["camera_missing"]["cam_back_left"], 2);
    let topics = read_topics(&output);
    assert!(
        topics.iter().all(|(t, _, _)| t.contains("/depth")),
        "--only-depth copied the input: {topics:?}"
    );
    let depth: Vec<_> = topics
        .iter()
        .filter(|(t, _, _)| t.ends_with("/depth"))
        .collect();
    assert_eq!(
        depth.len(),
        2 * 2,
        "two frames of the two present cameras: {topics:?}"
    );
    assert!(depth.iter().all(|(_, w, h)| (*w, *h) == (160, 90)));
    // At the network's size: 288x160 depth, confidence and camera_info.
    let small = dir.join("small.mcap");
    run(nexo()
        .args(["infer", "--mcap"])
        .arg(&input)
        .arg("--out")
        .arg(&small)
        .args([
            "--cameras",
            "cam_front",
            "--only-depth",
            "--depth-size",
            "network",
        ]));
    let topics = read_topics(&small);
    assert_eq!(topics.len(), 2 * 3, "{topics:?}");
    assert!(
        topics.iter().all(|(_, w, h)| (*w, *h) == (288, 160)),
        "{topics:?}"
    );
    // An unknown camera is refused by name, with the recording's cameras listed.
    let o = nexo()
        .args(["infer", "--mcap"])
        .arg(&input)
        .arg("--out")
        .arg(dir.join("x.mcap"))
        .args(["--cameras", "cam_roof"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("cam_roof") && err.contains("cam_back"),
        "{err}"
    );
}

/// Runs `infer --mcap` on a broken recording: it must fail naming `expect`, leaving no
/// output (and no `.partial`).
fn refused(input: &Path, expect: &[&str]) {
    let out = input.with_extension("out.mcap");
    let o = nexo()
        .args(["infer", "--mcap"])
        .arg(input)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!o.status.success(), "{} was accepted", input.display());
    assert!(
        !err.contains("panicked"),
        "{}: a panic, not an error: {err}",
        input.display()
    );
    for e in expect {
        assert!(
            err.contains(e),
            "{}: {err:?} does not name {e:?}",
            input.display()
        );
    }
    assert!(!out.exists(), "{} written for a failed run", out.display());
    let mut partial = out.clone().into_os_string();
    partial.push(".partial");
    assert!(!Path::new(&partial).exists(), "partial output left behind");
}

#[test]
fn truncated_and_corrupt_recordings_are_refused() {
    let dir = tmp("broken");
    let good = dir.join("good.mcap");
    run(nexo()
        .args([
            "synth", "--format", "mcap", "--frames", "2", "--size", "96x54",
        ])
        .args(["--no-shadows", "--out"])
        .arg(&good));
    let bytes = std::fs::read(&good).unwrap();
    let cut = dir.join("truncated.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    refused(&cut, &["not a readable MCAP recording"]);
    // One flipped byte in the middle of the data section: a chunk's CRC (or its zstd
    // frame) no longer holds.
    let mut bad = bytes.clone();
    let mid = bad.len() / 2;
    bad[mid] ^= 0x5A;
    let crc = dir.join("bad-crc.mcap");
    std::fs::write(&crc, &bad).unwrap();
    refused(&crc, &["not a readable MCAP recording"]);
    // A chunk compression nobody registered: every chunk record names its codec.
    let mut codec = bytes.clone();
    let mut renamed = 0;
    for i in 0..codec.len() - 4 {
        if &codec[i..i + 4] == b"zstd" {
            codec[i..i + 4].copy_from_slice(b"brot");
            renamed += 1;
        }
    }
    assert!(renamed > 0);
    let unknown = dir.join("unknown-codec.mcap");
    std::fs::write(&unknown, &codec).unwrap();
    refused(&unknown, &["not a readable MCAP recording", "brot"]);
    let empty = dir.join("empty.mcap");
    std::fs::write(&empty, b"").unwrap();
    refused(&empty, &["not a readable MCAP recording"]);
}

#[test]
fn broken_calibration_clouds_and_encodings_are_refused_by_topic() {
    if !python_mcap() {
        return;
    }
    let dir = tmp("bad");
    let ds = dataset(&dir, 2);
    let cases: [(&str, &[&str]); 6] = [
        ("k-zero", &["/cam_front/camera_info", "K is all zero"]),
        (
            "short-step",
            &["/velodyne_points message #0", "past point_step 12"],
        ),
        ("tf-loop", &["loops"]),
        (
            "tf-missing",
            &["cam_front_optical", "no chain to \"base_link\""],
        ),
        ("encoding", &["/cam_front/image/compressed", "\"json\""]),
        (
            "info-change",
            &["/cam_front/camera_info message #1", "first CameraInfo"],
        ),
    ];
    for (case, expect) in cases {
        let p = dir.join(format!("{case}.mcap"));
        let o = to_mcap(&ds, &p, &["--bad", case]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        refused(&p, expect);
    }
}
