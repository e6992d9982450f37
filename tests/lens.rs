//! Lens models (`calib::Lens`): against implementations independent of nexo's (OpenCV for the
//! radial–tangential models, numpy's polynomial roots for the fisheye, vectors written by
//! `python/tools/make_lens_vectors.py`), ERPE on a rig never shipped, the round trip over
//! every model's valid domain, anchors and synth through the lens, and refusals of
//! coefficients and fields nexo does not understand — named by camera and field.

use nalgebra::{Matrix3, Rotation3, Vector3};
use nexo::calib::{
    lens_from_c, parse_rig_toml, ros, shipped_rig, CalibError, Camera, Lens, LensModel, Rig,
};
use nexo::erpe::PatchGrid;
use nexo::rng::Rng;

#[derive(serde::Deserialize)]
struct Vectors {
    width: u32,
    height: u32,
    patch: u32,
    cameras: Vec<VCam>,
}

#[derive(serde::Deserialize)]
struct VCam {
    name: String,
    model: String,
    d: Vec<f64>,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    t: Vec<f64>,
    rotation_matrix: Vec<Vec<f64>>,
    pixels: Vec<VPixel>,
    angles: Vec<Option<[f64; 2]>>,
    rays: Vec<VRay>,
}

#[derive(serde::Deserialize)]
struct VPixel {
    u: f64,
    v: f64,
    ray: Option<[f64; 3]>,
}

#[derive(serde::Deserialize)]
struct VRay {
    ray: [f64; 3],
    pixel: [f64; 2],
}

/// The angle between two directions, accurate near 0 (atan2 of |a×b| and a·b; acos of
/// the cosine loses half the digits there).
fn angle(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b))
}

fn vectors() -> Vectors {
    let p = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/lens_vectors.json");
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn camera(v: &VCam, width: u32, height: u32) -> Camera {
    let m: Vec<f64> = v.rotation_matrix.iter().flatten().copied().collect();
    Camera {
        name: v.name.clone(),
        width,
        height,
        fx: v.fx,
        fy: v.fy,
        cx: v.cx,
        cy: v.cy,
        rotation: Rotation3::from_matrix(&Matrix3::from_row_slice(&m)),
        translation: Vector3::new(v.t[0], v.t[1], v.t[2]),
        lens: Lens::new(LensModel::from_name(&v.model).unwrap(), &v.d).unwrap(),
    }
}

#[test]
fn rays_and_projections_match_independent_implementations() {
    let vs = vectors();
    let (mut compared, mut beyond) = (0, 0);
    for v in &vs.cameras {
        let cam = camera(v, vs.width, vs.height);
        let mut worst = 0f64;
        for p in &v.pixels {
            let ours = cam.ray_cam(p.u, p.v);
            match (p.ray, ours) {
                (Some(r), Some(o)) => {
                    worst = worst.max(angle(&Vector3::from(r), &o));
                    compared += 1;
                }
                // The reference inverted past the turning point of the radial map (a fold:
                // two rays per pixel there), which nexo's domain stops at.
                (Some(r), None) => {
                    assert!(
                        cam.lens.project(&Vector3::from(r)).is_none(),
                        "{}: pixel ({}, {}) has a ray inside the domain in the reference, none here",
                        v.name,
                        p.u,
                        p.v
                    );
                    beyond += 1;
                }
                // Outside the reference's domain (OpenCV's iteration does not converge
                // there): nexo's ray, if it has one, must project back onto the pixel.
                (None, Some(o)) => {
                    let (u, w) = cam.project_cam(&o).unwrap();
                    assert!((u - p.u).abs().max((w - p.v).abs()) < 1e-6, "{}", v.name);
                    beyond += 1;
                }
                (None, None) => beyond += 1,
            }
        }
        assert!(
            worst < 1e-9,
            "{}: rays differ by up to {worst:e} rad",
            v.name
        );
        let mut worst_px = 0f64;
        for r in &v.rays {
            let (u, w) = cam.project_cam(&Vector3::from(r.ray)).unwrap();
            worst_px = worst_px.max((u - r.pixel[0]).abs().max((w - r.pixel[1]).abs()));
        }
        assert!(
            worst_px < 1e-9,
            "{}: projections differ by up to {worst_px:e} px",
            v.name
        );
        eprintln!(
            "{} ({}): rays within {worst:.1e} rad, projections within {worst_px:.1e} px",
            v.name, v.model
        );
    }
    assert!(
        compared > 1000 && beyond < 60,
        "{compared} compared, {beyond} beyond"
    );
}

#[test]
fn erpe_of_a_mixed_rig_never_shipped_matches_to_1e4_rad() {
    let vs = vectors();
    let rig = Rig::new(
        vs.cameras
            .iter()
            .map(|v| camera(v, vs.width, vs.height))
            .collect(),
    )
    .unwrap();
    let grid = PatchGrid::new(vs.width, vs.height, vs.patch).unwrap();
    let ours = nexo::erpe::angles(&rig, &grid);
    let n = grid.len();
    let mut worst = 0f64;
    for (c, v) in vs.cameras.iter().enumerate() {
        for (i, a) in v.angles.iter().enumerate() {
            let Some([theta, phi]) = *a else { continue };
            let (t, p) = (
                ours[(c * n + i) * 2] as f64,
                ours[(c * n + i) * 2 + 1] as f64,
            );
            let dt = (t - theta + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            worst = worst.max(dt.abs() * phi.cos()).max((p - phi).abs());
        }
    }
    eprintln!("ERPE angles against the reference: worst {worst:.2e} rad");
    assert!(worst <= 1e-4, "ERPE differs by {worst:e} rad");
}

/// Random lenses of every model (coefficients in the ranges real calibrations have), random
/// points of their valid domain: unprojection then projection returns to the point within
/// 1e-9 (normalized units), and projection then unprojection to the ray.
#[test]
fn round_trip_over_every_models_valid_domain() {
    let mut rng = Rng::new(19);
    let mut worst = 0f64;
    for trial in 0..400 {
        let model = LensModel::ALL[1 + trial % 3];
        let d: Vec<f64> = match model {
            LensModel::PlumbBob => vec![
                rng.range(-0.4, 0.2),
                rng.range(-0.1, 0.2),
                rng.range(-0.002, 0.002),
                rng.range(-0.002, 0.002),
                rng.range(-0.05, 0.05),
            ],
            LensModel::RationalPolynomial => vec![
                rng.range(-0.5, 1.0),
                rng.range(-0.2, 0.2),
                rng.range(-0.002, 0.002),
                rng.range(-0.002, 0.002),
                rng.range(-0.02, 0.02),
                rng.range(0.0, 1.2),
                rng.range(-0.1, 0.2),
                rng.range(-0.01, 0.02),
            ],
            _ => (0..4)
                .map(|i| rng.range(-0.05, 0.05) / (1 + 4 * i) as f64)
                .collect(),
        };
        let lens = Lens::new(model, &d).unwrap();
        let rmax = lens.max_distorted_radius().min(3.0);
        for _ in 0..50 {
            let r = rmax * rng.f64().sqrt() * 0.999;
            let a = rng.range(-std::f64::consts::PI, std::f64::consts::PI);
            let (xd, yd) = (r * a.cos(), r * a.sin());
            let Some(ray) = lens.unproject(xd, yd) else {
                // Tangential terms can fold the map just inside the radial bound.
                continue;
            };
            let (x2, y2) = lens.project(&ray).unwrap();
            worst = worst.max((x2 - xd).abs().max((y2 - yd).abs()));
            let ray2 = lens.unproject(x2, y2).unwrap();
            assert!(angle(&ray, &ray2) < 1e-9, "{model:?} {d:?} at ({xd}, {yd})");
        }
    }
    eprintln!("round trip: worst {worst:.2e} (normalized)");
    assert!(worst <= 1e-9, "round trip error {worst:e}");
}

#[test]
fn fisheye_sees_past_90_degrees_and_refuses_what_is_past_its_domain() {
    let lens = shipped_rig("fisheye4").unwrap().cameras[0].lens;
    assert!(
        lens.max_angle() > 97f64.to_radians(),
        "{}",
        lens.max_angle()
    );
    // A ray 95° off the axis (behind the image plane) has an image…
    let a = 95f64.to_radians();
    let ray = Vector3::new(a.sin(), 0.0, a.cos());
    let (x, y) = lens.project(&ray).unwrap();
    assert!(x > 1.5 && y.abs() < 1e-12);
    assert!(angle(&lens.unproject(x, y).unwrap(), &ray) < 1e-12);
    // …and a pinhole's does not.
    assert!(Lens::PINHOLE.project(&ray).is_none());
    // Past the domain: none, never a garbage point.
    assert!(lens
        .unproject(lens.max_distorted_radius() * 1.01, 0.0)
        .is_none());
    // A barrel-distorted plumb_bob turns: beyond the turn there is no ray.
    let pb = Lens::new(LensModel::PlumbBob, &[-0.5, 0.05, 0.0, 0.0, 0.0]).unwrap();
    assert!(pb.max_distorted_radius() < 1.0);
    assert!(pb
        .unproject(pb.max_distorted_radius() * 1.001, 0.0)
        .is_none());
}

#[test]
fn bad_coefficients_are_typed_errors_named_by_camera_and_field() {
    let base = r#"
[[camera]]
name = "FISH"
width = 1280
height = 800
fx = 368.0
fy = 368.0
cx = 639.5
cy = 399.5
rotation = [0.5, -0.5, 0.5, -0.5]
translation = [3.8, 0.0, 0.6]
"#;
    let with = |extra: &str| format!("{base}{extra}\n");
    let ok = parse_rig_toml(&with(
        "distortion_model = \"equidistant\"\ndistortion = [-0.02, 0.003, -0.0004, 0.00002]",
    ))
    .unwrap();
    assert_eq!(ok.cameras[0].lens.model(), LensModel::Equidistant);
    assert!(ok.cameras[0].depth_is_range());
    let cases: [(&str, &str); 6] = [
        (
            "distortion_model = \"kannala\"\ndistortion = [0.0]",
            "kannala",
        ),
        (
            "distortion_model = \"equidistant\"\ndistortion = [0.1, 0.2]",
            "distortion",
        ),
        (
            "distortion_model = \"plumb_bob\"\ndistortion = [0.1, nan, 0.0, 0.0, 0.0]",
            "distortion",
        ),
        // Turns before the edge of the image: not monotone over its field of view.
        (
            "distortion_model = \"plumb_bob\"\ndistortion = [-3.0, 0.5, 0.0, 0.0, 0.0]",
            "not monotone",
        ),
        ("distortion = [0.1, 0.0, 0.0, 0.0, 0.0]", "distortion"),
        ("lens_model = \"equidistant\"", "lens_model"),
    ];
    for (extra, named) in cases {
        let e = parse_rig_toml(&with(extra)).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("FISH") && msg.contains(named),
            "{extra:?}: {msg}"
        );
    }
    // The C struct: a model value out of range, a coefficient past the model's count.
    let mut d = [0.0; 8];
    assert!(matches!(
        lens_from_c("C", 9, &d),
        Err(CalibError::UnknownLensModel { .. })
    ));
    d[4] = 0.1;
    assert!(matches!(
        lens_from_c("C", 3, &d),
        Err(CalibError::Distortion { .. })
    ));
    d[4] = f64::INFINITY;
    assert!(lens_from_c("C", 1, &d).is_err());
    // ROS: an unknown model is refused by name.
    let info = "width: 1280\nheight: 800\ndistortion_model: kb8\nd: [0.1]\nk: [368.0, 0.0, 639.5, 0.0, 368.0, 399.5, 0.0, 0.0, 1.0]\n";
    let ext = "translation: {x: 3.8, y: 0, z: 0.6}\nrotation: {x: -0.5, y: 0.5, z: -0.5, w: 0.5}\n";
    let e = ros::import_ros(info, ext, Some("F"), ros::RosImages::Raw).unwrap_err();
    assert!(e.to_string().contains("kb8"), "{e}");
}

#[test]
fn ros_raw_fisheye_takes_k_and_d_and_rectified_takes_p() {
    let info = "width: 1280\nheight: 800\ndistortion_model: equidistant\n\
                d: [-0.02, 0.003, -0.0004, 0.00002]\n\
                k: [368.0, 0.0, 639.5, 0.0, 368.0, 399.5, 0.0, 0.0, 1.0]\n\
                r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]\n\
                p: [300.0, 0.0, 640.0, 0.0, 0.0, 300.0, 400.0, 0.0, 0.0, 0.0, 1.0, 0.0]\n";
    let ext = "translation: {x: 3.8, y: 0, z: 0.6}\nrotation: {x: -0.5, y: 0.5, z: -0.5, w: 0.5}\n";
    let raw = ros::import_ros(info, ext, Some("F"), ros::RosImages::Raw).unwrap();
    assert_eq!(raw.lens.model(), LensModel::Equidistant);
    assert_eq!((raw.fx, raw.cx), (368.0, 639.5));
    let rect = ros::import_ros(info, ext, Some("F"), ros::RosImages::Rectified).unwrap();
    assert_eq!(rect.lens.model(), LensModel::Pinhole);
    assert_eq!((rect.fx, rect.cx), (300.0, 640.0));
    // The two disagree by far more than rounding at the edge of the image: the importer must
    // know which images it describes.
    let a = raw.ray_cam(1200.0, 400.0).unwrap();
    let b = rect.ray_cam(1200.0, 400.0).unwrap();
    assert!(angle(&a, &b) > 0.3);
}

/// Synthetic LiDAR points project (through each lens) to the pixel whose rendered depth
/// (through the same lens, the camera's quantity) they match.
#[test]
fn synth_lidar_lands_where_the_renderer_sees_it_for_every_model() {
    use nexo::synth::{Synth, SynthConfig};
    let fish = shipped_rig("fisheye4").unwrap();
    let mut cams: Vec<Camera> = fish.cameras.iter().map(|c| c.resized(320, 200)).collect();
    let nus = shipped_rig("nuscenes").unwrap();
    let mut pb = nus.cameras[1].resized(320, 180);
    pb.lens = Lens::new(LensModel::PlumbBob, &[-0.25, 0.06, 0.0005, -0.0003, -0.005]).unwrap();
    pb.name = "PB".into();
    cams.push(pb);
    let rig = Rig::new(cams).unwrap();
    // Without the LiDAR's range noise (±1 cm is ±2 % on the ground a metre below a bumper
    // camera): what is tested is where points land, not the sensor model.
    let cfg = SynthConfig {
        shadows: false,
        lidar: nexo::synth::lidar::LidarConfig {
            range_noise: 0.0,
            ..Default::default()
        },
        ..Default::default()
    };
    let f = Synth::new(rig, 3, cfg).frame(0);
    for (ci, cam) in f.rig.cameras.iter().enumerate() {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let gt = &f.depths[ci];
        let (mut n, mut good, mut hidden) = (0, 0, 0);
        for p in f.lidar.chunks_exact(5) {
            let pc = cam.ego_to_cam(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
            let Some((u, v)) = cam.project_cam(&pc) else {
                continue;
            };
            let d = cam.depth_of(&pc);
            if !(u >= 0.0 && v >= 0.0 && u < (w - 1) as f64 && v < (h - 1) as f64) || d < 1.0 {
                continue;
            }
            // Where the four pixels around the projection see one smooth surface, the
            // depth interpolated at the sub-pixel projection is the point's: an offset of
            // half a pixel would show on every slanted surface.
            let (x0, y0) = (u.floor() as usize, v.floor() as usize);
            let q = [
                gt[y0 * w + x0],
                gt[y0 * w + x0 + 1],
                gt[(y0 + 1) * w + x0],
                gt[(y0 + 1) * w + x0 + 1],
            ]
            .map(|x| x as f64);
            let (lo, hi) = q
                .iter()
                .fold((f64::MAX, 0f64), |(l, h), &x| (l.min(x), h.max(x)));
            if lo <= 0.0 || (hi - lo) / lo > 0.03 {
                continue;
            }
            let (fx, fy) = (u - x0 as f64, v - y0 as f64);
            let bil =
                (q[0] * (1.0 - fx) + q[1] * fx) * (1.0 - fy) + (q[2] * (1.0 - fx) + q[3] * fx) * fy;
            // The discrepancy in pixels: depth error over the local depth gradient.
            let grad = ((q[1] - q[0] + q[3] - q[2]) / 2.0).hypot((q[2] - q[0] + q[3] - q[1]) / 2.0);
            let err_px = (bil - d).abs() / grad.max(1e-9);
            // The LiDAR on the roof sees past what hides a point from a camera low on
            // the bumper: a point behind the surface the camera sees is not a miss.
            if bil < d * 0.98 {
                hidden += 1;
                continue;
            }
            n += 1;
            if ((bil - d) / d).abs() < 0.005 || err_px < 0.25 {
                good += 1;
            }
        }
        eprintln!(
            "{} ({:?}): {good} of {n} visible points on their rendered pixel ({hidden} hidden)",
            cam.name,
            cam.lens.model()
        );
        assert!(
            n > 200 && good as f64 > 0.97 * n as f64,
            "{}: {good}/{n}",
            cam.name
        );
    }
}
