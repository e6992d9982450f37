//! Rig calibration: formats, importers, validation, resizing and projection.

use nalgebra::Vector3;
use nexo::calib::{
    nuscenes, parse_rig_toml, resolve_rig, rig_to_toml, ros, shipped_rig, CalibError, Rig,
    MAX_CAMERAS, SHIPPED_RIGS,
};

const FRONT: &str = r#"
[[camera]]
name = "CAM_FRONT"
width = 1600
height = 900
fx = 1266.4
fy = 1266.4
cx = 816.3
cy = 491.5
rotation = [0.4998, -0.5030, 0.4997, -0.4973]   # camera->ego quaternion, w x y z (nuScenes order)
translation = [1.70, 0.02, 1.51]
"#;

fn with(field: &str, value: &str) -> String {
    FRONT
        .lines()
        .map(|l| {
            if l.starts_with(&format!("{field} =")) {
                format!("{field} = {value}")
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn parses_the_documented_example() {
    let rig = parse_rig_toml(FRONT).unwrap();
    assert_eq!(rig.len(), 1);
    let c = &rig.cameras[0];
    assert_eq!(
        (c.name.as_str(), c.width, c.height),
        ("CAM_FRONT", 1600, 900)
    );
    // Optical axis points forward in the ego frame.
    let z = c.rotation * Vector3::z();
    assert!(z.x > 0.999, "{z}");
    assert!(c.yaw().to_degrees().abs() < 1.0);
}

#[test]
fn quaternion_sign_does_not_matter() {
    let a = parse_rig_toml(FRONT).unwrap();
    let b = parse_rig_toml(&with("rotation", "[-0.4998, 0.5030, -0.4997, 0.4973]")).unwrap();
    assert!((a.cameras[0].rotation.matrix() - b.cameras[0].rotation.matrix()).norm() < 1e-12);
}

#[test]
fn rotation_matrix_is_accepted_instead_of_quaternion() {
    let a = parse_rig_toml(FRONT).unwrap();
    let m = a.cameras[0].rotation.matrix();
    let rows: Vec<String> = (0..3)
        .flat_map(|r| (0..3).map(move |c| (r, c)))
        .map(|(r, c)| format!("{:?}", m[(r, c)]))
        .collect();
    let text = FRONT.replace(
        "rotation = [0.4998, -0.5030, 0.4997, -0.4973]   # camera->ego quaternion, w x y z (nuScenes order)",
        &format!("rotation_matrix = [{}]", rows.join(", ")),
    );
    let b = parse_rig_toml(&text).unwrap();
    assert!((b.cameras[0].rotation.matrix() - m).norm() < 1e-9);
}

#[test]
fn toml_round_trip_preserves_every_shipped_rig() {
    for name in SHIPPED_RIGS {
        let rig = shipped_rig(name).unwrap();
        let back = parse_rig_toml(&rig_to_toml(&rig)).unwrap();
        assert_eq!(rig.len(), back.len());
        for (a, b) in rig.cameras.iter().zip(&back.cameras) {
            assert_eq!(a.name, b.name);
            assert_eq!(
                (a.width, a.height, a.fx, a.fy, a.cx, a.cy),
                (b.width, b.height, b.fx, b.fy, b.cx, b.cy)
            );
            assert!(
                (a.rotation.matrix() - b.rotation.matrix()).norm() < 1e-12,
                "{name}/{}",
                a.name
            );
            assert_eq!(a.translation, b.translation);
        }
    }
}

#[test]
fn resolve_accepts_names_and_files() {
    assert_eq!(resolve_rig("nuscenes").unwrap().len(), 6);
    assert_eq!(resolve_rig("ddad").unwrap().len(), 6);
    assert_eq!(resolve_rig("waymo5").unwrap().len(), 5);
    let dir = std::env::temp_dir().join(format!("nexo-calib-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("rig.toml");
    std::fs::write(&p, FRONT).unwrap();
    assert_eq!(
        resolve_rig(p.to_str().unwrap()).unwrap().cameras[0].name,
        "CAM_FRONT"
    );
    assert!(matches!(
        resolve_rig("/no/such/rig.toml"),
        Err(CalibError::Io { .. })
    ));
}

#[test]
fn shipped_nuscenes_matches_field_notes() {
    let rig = shipped_rig("nuscenes").unwrap();
    let expect = [
        ("CAM_FRONT", 0.3, 1266.4),
        ("CAM_FRONT_RIGHT", -56.4, 1260.8),
        ("CAM_BACK_RIGHT", -110.8, 1259.5),
        ("CAM_BACK", 179.9, 809.2),
        ("CAM_BACK_LEFT", 108.6, 1256.7),
        ("CAM_FRONT_LEFT", 55.2, 1272.6),
    ];
    for (name, yaw, fx) in expect {
        let c = rig.cameras.iter().find(|c| c.name == name).unwrap();
        assert!(
            (c.yaw().to_degrees() - yaw).abs() < 0.6,
            "{name}: yaw {}",
            c.yaw().to_degrees()
        );
        assert_eq!(c.fx, fx);
    }
    // Ring order: each camera's neighbours are adjacent in the list.
    let pairs = rig.adjacent_pairs();
    assert_eq!(pairs.len(), 6);
}

fn err(text: &str) -> CalibError {
    parse_rig_toml(text).unwrap_err()
}

#[test]
fn validation_errors_name_camera_and_field() {
    assert!(matches!(
        err(&with("fx", "nan")),
        CalibError::NonFinite { field: "fx", .. }
    ));
    assert!(matches!(
        err(&with("cy", "inf")),
        CalibError::NonFinite { field: "cy", .. }
    ));
    assert!(matches!(
        err(&with("translation", "[1.0, nan, 0.0]")),
        CalibError::NonFinite { .. }
    ));
    assert!(matches!(
        err(&with("fx", "0.0")),
        CalibError::NonPositive { field: "fx", .. }
    ));
    assert!(matches!(
        err(&with("fy", "-3")),
        CalibError::NonPositive { field: "fy", .. }
    ));
    assert!(matches!(
        err(&with("width", "0")),
        CalibError::ZeroSize { field: "width", .. }
    ));
    assert!(matches!(
        err(&with("height", "0")),
        CalibError::ZeroSize {
            field: "height",
            ..
        }
    ));
    assert!(matches!(
        err(&with("cx", "5000.0")),
        CalibError::PrincipalPoint { field: "cx", .. }
    ));
    assert!(matches!(
        err(&with("cy", "-900.0")),
        CalibError::PrincipalPoint { field: "cy", .. }
    ));
    assert!(matches!(
        err(&with("rotation", "[0.9, 0.1, 0.0, 0.0]")),
        CalibError::QuaternionNorm { .. }
    ));
    assert!(matches!(
        err(&with("rotation", "[1.0, 0.0]")),
        CalibError::Arity {
            field: "rotation",
            ..
        }
    ));
    let e = err(&with("fx", "nan"));
    assert!(
        e.to_string().contains("CAM_FRONT") && e.to_string().contains("fx"),
        "{e}"
    );
}

#[test]
fn small_quaternion_norm_error_is_renormalized() {
    let rig = parse_rig_toml(&with("rotation", "[1.0005, 0.0, 0.0, 0.0]")).unwrap();
    assert!((rig.cameras[0].rotation.matrix().determinant() - 1.0).abs() < 1e-12);
}

#[test]
fn bad_rotation_matrices_are_refused() {
    let text = |m: &str| {
        FRONT.replace(
            "rotation = [0.4998, -0.5030, 0.4997, -0.4973]   # camera->ego quaternion, w x y z (nuScenes order)",
            &format!("rotation_matrix = {m}"),
        )
    };
    assert!(matches!(
        err(&text("[1, 0, 0, 0, 1, 0, 0, 0, 1.01]")),
        CalibError::NotOrthonormal { .. }
    ));
    // A reflection is orthonormal but has det −1.
    assert!(matches!(
        err(&text("[1, 0, 0, 0, 1, 0, 0, 0, -1]")),
        CalibError::Determinant { .. }
    ));
    assert!(matches!(
        err(&text("[1, 0, 0, 0, 1, 0, 0, 0]")),
        CalibError::Arity { .. }
    ));
    // Both or neither rotation form.
    let both = FRONT.replace(
        "translation =",
        "rotation_matrix = [1, 0, 0, 0, 1, 0, 0, 0, 1]\ntranslation =",
    );
    assert!(matches!(err(&both), CalibError::RotationSpec { .. }));
}

#[test]
fn rig_level_validation() {
    assert!(matches!(err(""), CalibError::NoCameras));
    assert!(matches!(err("camera = []"), CalibError::NoCameras));
    assert!(matches!(
        err(&format!("{FRONT}\n{FRONT}")),
        CalibError::DuplicateName { .. }
    ));
    let many: String = (0..MAX_CAMERAS + 1)
        .map(|i| FRONT.replace("CAM_FRONT", &format!("C{i}")))
        .collect();
    assert!(matches!(err(&many), CalibError::TooManyCameras { .. }));
    assert!(matches!(err("this is = not toml ["), CalibError::Parse(_)));
    assert!(matches!(err(&with("fx", "\"big\"")), CalibError::Parse(_)));
    assert!(matches!(
        err(&with("name", "\"\"")),
        CalibError::BadName { .. }
    ));
}

#[test]
fn resize_follows_the_pixel_centre_convention() {
    let rig = shipped_rig("nuscenes").unwrap();
    let c = &rig.cameras[0];
    let r = c.resized(288, 160);
    let (sx, sy) = (288.0 / 1600.0, 160.0 / 900.0);
    assert!((r.fx - sx * c.fx).abs() < 1e-12 && (r.fy - sy * c.fy).abs() < 1e-12);
    assert!((r.cx - (sx * (c.cx + 0.5) - 0.5)).abs() < 1e-12);
    assert!((r.cy - (sy * (c.cy + 0.5) - 0.5)).abs() < 1e-12);
    // A 3-D point lands at the same relative image position before and after resizing.
    let p = c.cam_to_ego(&Vector3::new(2.0, -1.0, 10.0));
    let (u, v) = c.project_cam(&c.ego_to_cam(&p)).unwrap();
    let (u2, v2) = r.project_cam(&r.ego_to_cam(&p)).unwrap();
    assert!(
        ((u + 0.5) * sx - (u2 + 0.5)).abs() < 1e-9 && ((v + 0.5) * sy - (v2 + 0.5)).abs() < 1e-9
    );
}

#[test]
fn project_unproject_round_trip() {
    for name in SHIPPED_RIGS {
        for c in &shipped_rig(name).unwrap().cameras {
            for (k, &(u, v, z)) in [
                (0.0, 0.0, 1.0),
                (100.5, 300.25, 7.5),
                (800.0, 450.0, 80.0),
                (1599.0, 899.0, 0.3),
            ]
            .iter()
            .enumerate()
            {
                // A fisheye's corner pixels are outside its field of view.
                let Some(pc0) = c.point_at(u, v, z) else {
                    assert!(c.ray_cam(u, v).is_none());
                    continue;
                };
                let p_ego = c.cam_to_ego(&pc0);
                let pc = c.ego_to_cam(&p_ego);
                let (u2, v2) = c.project_cam(&pc).unwrap();
                // The depth is the camera's quantity: z, or range for a fisheye.
                assert!((c.depth_of(&pc) - z).abs() < 1e-9, "{name} case {k}");
                assert!(
                    (u2 - u).abs() < 1e-6 && (v2 - v).abs() < 1e-6,
                    "{name} case {k}"
                );
                // And metric: unproject the projection, compare in metres.
                let back = c.cam_to_ego(&c.point_at(u2, v2, c.depth_of(&pc)).unwrap());
                assert!((back - p_ego).norm() < 1e-4, "{name} case {k}");
            }
        }
    }
}

#[derive(serde::Deserialize)]
struct DevkitCase {
    channel: String,
    translation: Vec<f64>,
    rotation: Vec<f64>,
    camera_intrinsic: Vec<Vec<f64>>,
    points_ego: Vec<[f64; 3]>,
    pixels: Vec<[f64; 2]>,
    depth: Vec<f64>,
}

#[test]
fn projection_matches_nuscenes_devkit_view_points() {
    #[derive(serde::Deserialize)]
    struct File {
        cameras: Vec<DevkitCase>,
    }
    let f: File = serde_json::from_str(include_str!("data/nuscenes_view_points.json")).unwrap();
    // Feed the same calibration through the nuScenes importer.
    let calib: Vec<_> = f
        .cameras
        .iter()
        .enumerate()
        .map(|(i, c)| {
            serde_json::json!({"token": format!("c{i}"), "sensor_token": format!("s{i}"), "translation": c.translation,
                "rotation": c.rotation, "camera_intrinsic": c.camera_intrinsic})
        })
        .collect();
    let sensors: Vec<_> = f
        .cameras
        .iter()
        .enumerate()
        .map(|(i, c)| serde_json::json!({"token": format!("s{i}"), "channel": c.channel, "modality": "camera"}))
        .collect();
    let rig = nuscenes::import_nuscenes(
        &serde_json::Value::from(calib).to_string(),
        &serde_json::Value::from(sensors).to_string(),
        1600,
        900,
    )
    .unwrap();
    let mut checked = 0;
    for case in &f.cameras {
        let cam = rig.cameras.iter().find(|c| c.name == case.channel).unwrap();
        for ((p, px), d) in case.points_ego.iter().zip(&case.pixels).zip(&case.depth) {
            let pc = cam.ego_to_cam(&Vector3::new(p[0], p[1], p[2]));
            let (u, v) = cam.project_cam(&pc).unwrap();
            assert!(
                (pc.z - d).abs() < 1e-9,
                "{}: depth {} vs {}",
                case.channel,
                pc.z,
                d
            );
            assert!(
                (u - px[0]).abs() < 1e-6 && (v - px[1]).abs() < 1e-6,
                "{}: ({u}, {v}) vs {px:?}",
                case.channel
            );
            checked += 1;
        }
    }
    assert_eq!(checked, 120);
}

#[test]
fn nuscenes_import_round_trip_and_errors() {
    let rig = shipped_rig("nuscenes").unwrap();
    let (calib, sensor) = nuscenes::export_nuscenes(&rig);
    let back = nuscenes::import_nuscenes(&calib, &sensor, 1600, 900).unwrap();
    for (a, b) in rig.cameras.iter().zip(&back.cameras) {
        assert_eq!(a.name, b.name);
        assert!((a.rotation.matrix() - b.rotation.matrix()).norm() < 1e-12);
        assert_eq!((a.fx, a.cx, a.cy), (b.fx, b.cx, b.cy));
    }
    assert!(matches!(
        nuscenes::import_nuscenes("[", &sensor, 1600, 900),
        Err(CalibError::Import(_))
    ));
    assert!(matches!(
        nuscenes::import_nuscenes("[]", &sensor, 1600, 900),
        Err(CalibError::Import(_))
    ));
    let bad = calib.replacen("\"rotation\":[", "\"rotation\":[5.0,", 1);
    assert!(nuscenes::import_nuscenes(&bad, &sensor, 1600, 900).is_err());
}

#[test]
fn ros_import_both_yaml_forms() {
    let msg = r#"
header:
  frame_id: cam_front_optical
height: 900
width: 1600
distortion_model: plumb_bob
d: [0.0, 0.0, 0.0, 0.0, 0.0]
k: [1266.4, 0.0, 816.3, 0.0, 1266.4, 491.5, 0.0, 0.0, 1.0]
r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
p: [1266.4, 0.0, 816.3, 0.0, 0.0, 1266.4, 491.5, 0.0, 0.0, 0.0, 1.0, 0.0]
"#;
    let file = r#"
image_width: 1600
image_height: 900
camera_name: front
camera_matrix: {rows: 3, cols: 3, data: [1266.4, 0.0, 816.3, 0.0, 1266.4, 491.5, 0.0, 0.0, 1.0]}
distortion_model: plumb_bob
"#;
    // ROS order x, y, z, w of the CAM_FRONT quaternion (w x y z = 0.4998, -0.5030, 0.4997, -0.4973).
    let ext = "translation: {x: 1.70, y: 0.02, z: 1.51}\nrotation: {x: -0.5030, y: 0.4997, z: -0.4973, w: 0.4998}\n";
    let stamped = "header: {frame_id: base_link}\ntransform:\n  translation: {x: 1.70, y: 0.02, z: 1.51}\n  rotation: {x: -0.5030, y: 0.4997, z: -0.4973, w: 0.4998}\n".to_string();
    let reference = &parse_rig_toml(FRONT).unwrap().cameras[0];
    for (info, ext) in [(msg, ext.to_string()), (file, stamped)] {
        let c = ros::import_ros(info, &ext, None, ros::RosImages::Raw).unwrap();
        assert_eq!(
            (c.width, c.height, c.fx, c.fy, c.cx, c.cy),
            (1600, 900, 1266.4, 1266.4, 816.3, 491.5)
        );
        assert!((c.rotation.matrix() - reference.rotation.matrix()).norm() < 1e-9);
        assert_eq!(c.translation, reference.translation);
    }
    assert_eq!(
        ros::import_ros(msg, ext, None, ros::RosImages::Raw)
            .unwrap()
            .name,
        "cam_front_optical"
    );
    assert_eq!(
        ros::import_ros(file, ext, Some("X"), ros::RosImages::Raw)
            .unwrap()
            .name,
        "X"
    );
    // Errors.
    assert!(matches!(
        ros::import_ros("width: 3", ext, None, ros::RosImages::Raw),
        Err(CalibError::Import(_))
    ));
    assert!(ros::import_ros(msg, "translation: {x: 1}", None, ros::RosImages::Raw).is_err());
    assert!(matches!(
        ros::import_ros(
            msg,
            "translation: {x: 0, y: 0, z: 0}\nrotation: {x: 0, y: 0, z: 0, w: 2}",
            None,
            ros::RosImages::Raw
        ),
        Err(CalibError::QuaternionNorm { .. })
    ));
    let bad_k = msg
        .replace("k: [1266.4,", "k: [-1266.4,")
        .replace("p: [1266.4,", "p: [0.0,");
    assert!(matches!(
        ros::import_ros(&bad_k, ext, None, ros::RosImages::Raw),
        Err(CalibError::NonPositive { .. })
    ));
    // A rig of ROS cameras survives the TOML round trip.
    let rig = Rig::new(vec![
        ros::import_ros(msg, ext, None, ros::RosImages::Raw).unwrap()
    ])
    .unwrap();
    assert_eq!(
        parse_rig_toml(&rig_to_toml(&rig)).unwrap().cameras[0].name,
        "cam_front_optical"
    );
}
