//! Seeded mutation tests of the parsers that take outside input — the sidecar's frame-header
//! validation, the rig TOML parser, the nuScenes and ROS importers: hundreds of thousands of
//! corrupted inputs, each must give a value or a typed error, never a panic, and an accepted
//! frame header must only describe bytes inside its slice. (Not a replacement for
//! coverage-guided fuzzing with cargo-fuzz; a deterministic floor that the test command runs.)

use std::panic::{catch_unwind, AssertUnwindSafe};

use nexo::calib::{nuscenes, parse_rig_toml, rig_to_toml, ros, shipped_rig};
use nexo::ipc::{nexo_frame_header, pack};
use nexo::rng::Rng;

#[path = "../fuzz/checks.rs"]
mod checks;

/// Values that break arithmetic: 0, 1, boundaries and their neighbours, huge.
fn nasty(r: &mut Rng) -> u64 {
    const V: [u64; 12] = [
        0,
        1,
        2,
        3,
        63,
        64,
        u32::MAX as u64,
        u32::MAX as u64 + 1,
        i64::MAX as u64,
        u64::MAX - 1,
        u64::MAX,
        1 << 40,
    ];
    if r.chance(0.5) {
        V[r.int(0, V.len() as i64 - 1) as usize]
    } else {
        r.next_u64() >> r.int(0, 63)
    }
}

fn mutate_header(h: &mut nexo_frame_header, r: &mut Rng) {
    let cam = r.int(0, h.cameras.len() as i64 - 1) as usize;
    match r.int(0, 10) {
        10 => h.cameras[cam].status = nasty(r) as u32,
        0 => h.camera_count = nasty(r) as u32,
        1 => h.cameras[cam].width = nasty(r) as u32,
        2 => h.cameras[cam].height = nasty(r) as u32,
        3 => h.cameras[cam].stride = nasty(r),
        4 => h.cameras[cam].offset = nasty(r),
        5 => h.cameras[cam].format = nasty(r) as u32,
        6 => h.lidar_count = nasty(r),
        7 => h.lidar_offset = nasty(r),
        8 => h.lidar_stride = nasty(r) as u32,
        _ => h.calibration_generation = nasty(r),
    }
}

#[test]
fn corrupted_frame_headers_are_rejected_or_stay_inside_the_slice() {
    let sizes = [(1600u32, 900u32), (1600, 900), (640, 480)];
    let (template, len) = pack(&sizes, 34_000, 4);
    assert!(template.validate(len, &sizes).is_ok());
    let mut r = Rng::new(9);
    let (mut accepted, mut rejected) = (0u32, 0u32);
    for _ in 0..300_000 {
        let mut h = template;
        for _ in 0..r.int(1, 3) {
            mutate_header(&mut h, &mut r);
        }
        let slice = if r.chance(0.2) {
            nasty(&mut r) as usize
        } else {
            len
        };
        let res = catch_unwind(AssertUnwindSafe(|| h.validate(slice, &sizes)))
            .unwrap_or_else(|_| panic!("validate panicked on {h:?} with a {slice}-byte slice"));
        match res {
            Ok(layout) => {
                accepted += 1;
                for (i, &(start, end)) in layout.images[..layout.cameras].iter().enumerate() {
                    let (w, hh) = sizes[i];
                    assert!(start <= end && end <= slice, "{h:?}");
                    assert!(
                        end - start >= 3 * w as usize * (hh as usize).min(1),
                        "{h:?}"
                    );
                }
                let (s, e) = layout.lidar;
                assert!(s <= e && e <= slice, "{h:?}");
                assert_eq!((e - s) as u64, h.lidar_count * h.lidar_stride as u64 * 4);
            }
            Err(e) => {
                rejected += 1;
                assert!(!e.to_string().is_empty());
            }
        }
    }
    // Both outcomes were exercised (a mutation that keeps the header valid is accepted).
    assert!(
        accepted > 1000 && rejected > 100_000,
        "{accepted} / {rejected}"
    );
}

/// Byte-level corruption of a text: flips, deletions, insertions of troublesome tokens.
fn mutate_text(text: &str, r: &mut Rng) -> String {
    const TOKENS: [&str; 12] = [
        "nan",
        "inf",
        "-inf",
        "1e308",
        "-0",
        "\"",
        "[",
        "]",
        "{",
        "}",
        "\n",
        "9999999999999",
    ];
    let mut s: Vec<u8> = text.as_bytes().to_vec();
    for _ in 0..r.int(1, 4) {
        if s.is_empty() {
            break;
        }
        let at = r.int(0, s.len() as i64 - 1) as usize;
        match r.int(0, 3) {
            0 => s[at] = (r.next_u64() % 128) as u8,
            1 => {
                let n = r.int(1, 8) as usize;
                s.drain(at..(at + n).min(s.len()));
            }
            2 => {
                let t = TOKENS[r.int(0, TOKENS.len() as i64 - 1) as usize];
                s.splice(at..at, t.bytes());
            }
            _ => {
                // Swap a number for another: the parse succeeds, validation decides.
                s.splice(at..at, format!("{}", r.range(-1e4, 1e4)).bytes());
            }
        }
    }
    String::from_utf8_lossy(&s).into_owned()
}

#[test]
fn corrupted_rig_files_give_typed_errors_or_valid_rigs() {
    // A pinhole rig, the fisheye rig (equidistant lenses) and a rig of radial–tangential
    // and rational lenses: the mutations reach the lens fields too.
    let mut lensed = shipped_rig("nuscenes").unwrap();
    lensed.cameras[0].lens = nexo::calib::Lens::new(
        nexo::calib::LensModel::PlumbBob,
        &[-0.12, 0.03, 0.0004, -0.0003, -0.002],
    )
    .unwrap();
    lensed.cameras[1].lens = nexo::calib::Lens::new(
        nexo::calib::LensModel::RationalPolynomial,
        &[-0.1, 0.02, 0.0002, 0.0001, 0.0, 0.01, 0.0, 0.0],
    )
    .unwrap();
    let texts = [
        rig_to_toml(&shipped_rig("nuscenes").unwrap()),
        rig_to_toml(&shipped_rig("fisheye4").unwrap()),
        rig_to_toml(&lensed),
    ];
    assert!(texts[1].contains("equidistant") && texts[2].contains("rational_polynomial"));
    let mut r = Rng::new(11);
    let (mut ok, mut err) = (0, 0);
    for i in 0..6_000 {
        let t = mutate_text(&texts[i % texts.len()], &mut r);
        match catch_unwind(|| parse_rig_toml(&t)).unwrap_or_else(|_| panic!("panic on:\n{t}")) {
            Ok(rig) => {
                ok += 1;
                // Whatever was accepted passed validation: finite, positive intrinsics.
                rig.validate().unwrap();
                assert!(rig.cameras.iter().all(|c| c.fx > 0.0 && c.fy.is_finite()));
            }
            Err(e) => {
                err += 1;
                assert!(!e.to_string().is_empty());
            }
        }
    }
    assert!(ok > 0 && err > 0, "{ok} / {err}");
}

#[test]
fn corrupted_nuscenes_and_ros_tables_never_panic() {
    let rig = shipped_rig("nuscenes").unwrap();
    let (calib, sensors) = checks::nuscenes_json(&rig);
    nuscenes::import_nuscenes(&calib, &sensors, 1600, 900).unwrap();
    let info =
        "height: 900\nwidth: 1600\nk: [1266.4, 0.0, 816.3, 0.0, 1266.4, 491.5, 0.0, 0.0, 1.0]\n";
    let ext = "translation: {x: 1.70, y: 0.02, z: 1.51}\nrotation: {x: -0.5030, y: 0.4997, z: -0.4973, w: 0.4998}\n";
    ros::import_ros(info, ext, Some("front"), ros::RosImages::Raw).unwrap();
    // A raw fisheye CameraInfo (distortion model, D, and a P of the rectified camera).
    let fisheye = "height: 800\nwidth: 1280\ndistortion_model: equidistant\n\
                   d: [-0.02, 0.003, -0.0004, 0.00002]\n\
                   k: [392.0, 0.0, 639.5, 0.0, 392.0, 399.5, 0.0, 0.0, 1.0]\n\
                   p: [300.0, 0.0, 639.5, 0.0, 0.0, 300.0, 399.5, 0.0, 0.0, 0.0, 1.0, 0.0]\n";
    ros::import_ros(fisheye, ext, Some("fish"), ros::RosImages::Raw).unwrap();
    let mut r = Rng::new(13);
    for i in 0..4_000 {
        let (c, s) = if i % 2 == 0 {
            (mutate_text(&calib, &mut r), sensors.clone())
        } else {
            (calib.clone(), mutate_text(&sensors, &mut r))
        };
        let res = catch_unwind(|| nuscenes::import_nuscenes(&c, &s, 1600, 900));
        assert!(res.is_ok(), "nuScenes importer panicked on\n{c}\n{s}");
        let base = if i % 4 < 2 { info } else { fisheye };
        let (a, b) = if i % 2 == 0 {
            (mutate_text(base, &mut r), ext.to_string())
        } else {
            (base.to_string(), mutate_text(ext, &mut r))
        };
        for images in [ros::RosImages::Raw, ros::RosImages::Rectified] {
            let res = catch_unwind(|| ros::import_ros(&a, &b, None, images));
            assert!(res.is_ok(), "ROS importer panicked on\n{a}\n{b}");
            // What is accepted is a valid camera (lens domain included).
            if let Ok(Ok(cam)) = res {
                cam.validate().unwrap();
            }
        }
    }
}
