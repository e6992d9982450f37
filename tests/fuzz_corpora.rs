//! Replays the cargo-fuzz corpora (`fuzz/corpus/<target>/`) and crash reproducers
//! (`fuzz/regressions/<target>/`) through the same checks the fuzz targets run
//! (`fuzz/checks.rs`), so that what fuzzing found stays fixed in the README's test command.
//! Fuzzing itself needs nightly and cargo-fuzz: see README "Reliability".

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

#[path = "../fuzz/checks.rs"]
mod checks;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Every input of a target: corpus then reproducers, sorted by name (stable order).
fn inputs(target: &str) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    for dir in ["fuzz/corpus", "fuzz/regressions"] {
        let d = root().join(dir).join(target);
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        let mut files: Vec<PathBuf> = rd.map(|e| e.unwrap().path()).collect();
        files.sort();
        for f in files {
            let bytes = std::fs::read(&f).unwrap();
            out.push((f, bytes));
        }
    }
    out
}

/// Replays every input; at least one must be accepted, so that the corpus keeps reaching
/// past the first rejection.
fn replay(target: &str, min_inputs: usize, check: impl Fn(&[u8]) -> bool) {
    let all = inputs(target);
    assert!(
        all.len() >= min_inputs,
        "{target}: {} inputs in fuzz/corpus and fuzz/regressions, expected at least {min_inputs}",
        all.len()
    );
    let mut failed = Vec::new();
    let mut accepted = 0;
    for (path, data) in &all {
        match catch_unwind(AssertUnwindSafe(|| check(data))) {
            Ok(ok) => accepted += ok as usize,
            Err(_) => failed.push(path.display().to_string()),
        }
    }
    assert!(failed.is_empty(), "{target}: failing inputs {failed:#?}");
    assert!(accepted > 0, "{target}: no input of {} accepted", all.len());
}

#[test]
fn rig_toml_corpus() {
    replay("rig_toml", 2, checks::rig_toml);
}

#[test]
fn nuscenes_tables_corpus() {
    replay("nuscenes_tables", 2, checks::nuscenes_tables);
}

#[test]
fn ros_yaml_corpus() {
    replay("ros_yaml", 2, checks::ros_yaml);
}

#[test]
fn frame_header_corpus() {
    replay("frame_header", 2, checks::frame_header);
}

#[test]
fn ros_messages_corpus() {
    replay("ros_messages", 6, checks::ros_messages);
}

#[test]
fn c_abi_infer_corpus() {
    let h = checks::AbiHarness::new(&root().join("models/tiny"));
    replay("c_abi_infer", 2, |d| checks::c_abi_infer(&h, d));
}

/// The seeds the corpora started from (valid inputs of each kind):
/// `cargo test --test fuzz_corpora -- --ignored write_seeds`.
#[test]
#[ignore]
fn write_seeds() {
    use nexo::calib::{rig_to_toml, shipped_rig};
    use nexo::ipc::pack;
    let put = |target: &str, name: &str, bytes: &[u8]| {
        let d = root().join("fuzz/corpus").join(target);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join(format!("seed-{name}")), bytes).unwrap();
    };
    for name in ["nuscenes", "ddad", "waymo5"] {
        let rig = shipped_rig(name).unwrap();
        put("rig_toml", name, rig_to_toml(&rig).as_bytes());
        let (calib, sensors) = checks::nuscenes_json(&rig);
        let mut t = calib.into_bytes();
        t.push(0);
        t.extend(sensors.bytes());
        put("nuscenes_tables", name, &t);
        let sizes: Vec<(u32, u32)> = rig.cameras.iter().map(|c| (c.width, c.height)).collect();
        let (mut h, len) = pack(&sizes, 34_000, 4);
        for posed in [false, true] {
            if posed {
                // A frame with its ego pose (layout 4): yawed 0.1 rad, 12 m along x.
                let (s, c) = 0.1f64.sin_cos();
                h.set_ego_pose(Some(&nexo::EgoPose {
                    rotation: [[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]],
                    translation: [-12.0, 0.5, 0.0],
                }));
            }
            let mut b = checks::header_bytes(&h);
            b.push(0);
            b.extend((len as u64).to_le_bytes());
            b.push(sizes.len() as u8);
            for (w, hh) in &sizes {
                b.extend(w.to_le_bytes());
                b.extend(hh.to_le_bytes());
            }
            let tag = if posed {
                format!("{name}-posed")
            } else {
                name.to_string()
            };
            put("frame_header", &tag, &b);
        }
    }
    put(
        "rig_toml",
        "matrix",
        b"[[camera]]\nname = \"front\"\nwidth = 640\nheight = 480\nfx = 500.0\nfy = 500.0\n\
          cx = 319.5\ncy = 239.5\nrotation_matrix = [0, 0, 1, -1, 0, 0, 0, -1, 0]\n\
          translation = [1.5, 0.0, 1.6]\n",
    );
    let info = "image_width: 1600\nimage_height: 900\ncamera_name: front\n\
        camera_matrix:\n  rows: 3\n  cols: 3\n  data: [1266.4, 0.0, 816.3, 0.0, 1266.4, 491.5, 0.0, 0.0, 1.0]\n";
    let info2 =
        "height: 900\nwidth: 1600\nk: [1266.4, 0.0, 816.3, 0.0, 1266.4, 491.5, 0.0, 0.0, 1.0]\n";
    let ext = "translation: {x: 1.70, y: 0.02, z: 1.51}\nrotation: {x: -0.5030, y: 0.4997, z: -0.4973, w: 0.4998}\n";
    for (i, inf) in [info, info2].iter().enumerate() {
        let mut t = inf.as_bytes().to_vec();
        t.push(0);
        t.extend(ext.bytes());
        put("ros_yaml", &format!("{i}"), &t);
    }
    // ROS 2 messages: one valid message of each type the recording reader decodes.
    {
        use nexo::recording::msgs::*;
        let h = Header::from_ns(1_767_225_600_000_000_000, "cam_front_optical");
        let rgb: Vec<u8> = (0..4 * 3 * 3).map(|i| i as u8).collect();
        let png = nexo::image::encode_png_rgb(4, 3, &rgb).unwrap();
        let jpeg = nexo::image::encode_jpeg_rgb(4, 3, &rgb, 90).unwrap();
        let rig = shipped_rig("nuscenes").unwrap();
        let info = nexo::synth::recording::camera_info(&rig.cameras[0], h.clone());
        let tf = TransformStamped {
            header: Header::from_ns(0, "base_link"),
            child_frame_id: "lidar_top".into(),
            translation: [0.9, 0.0, 1.8],
            rotation: [0.0, 0.0, 0.0, 1.0],
        };
        let seeds: [(u8, &str, Vec<u8>); 8] = [
            (0, "rgb8", encode_image_u8(&h, 4, 3, "rgb8", 3, &rgb)),
            (
                0,
                "mono8",
                encode_image_u8(&h, 4, 3, "mono8", 1, &rgb[..12]),
            ),
            (1, "png", CompressedImage::encode(&h, "png", &png)),
            (1, "jpeg", CompressedImage::encode(&h, "jpeg", &jpeg)),
            (2, "camera_info", info.encode()),
            (
                3,
                "points",
                PointCloud2::encode_f32(&h, &["x", "y", "z", "intensity"], &[1.0; 12]),
            ),
            (4, "tf", encode_tf(&[tf.clone(), tf])),
            (
                5,
                "depth",
                encode_image_f32(&h, 2, 2, &[1.0, 2.0, f32::NAN, 4.0]),
            ),
        ];
        for (kind, name, msg) in seeds {
            let mut b = vec![kind];
            b.extend(msg);
            put("ros_messages", name, &b);
        }
    }
    // C ABI: valid frames (flags: only "native_depth NULL", as the harness's runtime has no
    // native output; the rig's camera count, native sizes, packed strides, RGB), with no
    // LiDAR, 1e6 points, and 300 points; exact capacities; some content.
    for (i, lidar) in [vec![4u8, 0], vec![4, 1], vec![4, 3, 44, 1]]
        .iter()
        .enumerate()
    {
        let mut b = (1u32 << 23).to_le_bytes().to_vec();
        b.push(1);
        for _ in 0..6 {
            b.extend([4, 4, 3, 0]);
        }
        b.extend(lidar);
        b.extend([0u8; 8]);
        b.extend([4, 4, 4]);
        b.extend(b"nexo fuzz seed");
        put("c_abi_infer", &format!("{i}"), &b);
    }
}
