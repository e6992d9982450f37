//! ERPE: patch rays, spherical angles, Fourier features.

use std::f64::consts::{FRAC_PI_2, PI};

use nalgebra::{Rotation3, Vector3};
use nexo::calib::{shipped_rig, Rig};
use nexo::erpe::{
    angles, features, fourier_features, spherical, PatchGrid, FOURIER_DIM, FOURIER_OCTAVES,
};

fn grid() -> PatchGrid {
    PatchGrid::new(288, 160, 16).unwrap()
}

#[test]
fn patch_grid_layout() {
    let g = grid();
    assert_eq!((g.cols(), g.rows(), g.len()), (18, 10, 180));
    assert_eq!(g.centre(0), (7.5, 7.5));
    assert_eq!(g.centre(19), (16.0 + 7.5, 16.0 + 7.5));
    assert!(PatchGrid::new(290, 160, 16).is_err());
    assert!(PatchGrid::new(288, 160, 0).is_err());
}

#[test]
fn optical_axis_gives_yaw_and_pitch() {
    let rig = shipped_rig("nuscenes").unwrap();
    for cam in &rig.cameras {
        let c = cam.resized(288, 160);
        let (theta, phi) = spherical(&c.ray_ego(c.cx, c.cy));
        let dyaw = (theta - cam.yaw() + PI).rem_euclid(2.0 * PI) - PI;
        assert!(
            dyaw.abs() < 1e-9,
            "{}: θ {theta} vs yaw {}",
            cam.name,
            cam.yaw()
        );
        assert!((phi - cam.pitch()).abs() < 1e-9);
    }
    // The front camera's central patches straddle the optical axis: within one patch angle.
    let front = &rig.cameras[0];
    let t = angles(
        &Rig {
            cameras: vec![front.clone()],
        },
        &grid(),
    );
    let g = grid();
    let i = 5 * g.cols() + 9; // patch whose centre is nearest (cx', cy')
    let patch_angle = 16.0 / front.resized(288, 160).fx;
    assert!(
        (t[i * 2] as f64 - front.yaw()).abs() < patch_angle,
        "θ {}",
        t[i * 2]
    );
    assert!((t[i * 2 + 1] as f64 - front.pitch()).abs() < patch_angle);
    assert!(front.yaw().to_degrees().abs() < 1.0);
}

#[test]
fn turning_a_camera_left_by_90_degrees_shifts_theta_by_half_pi() {
    let front = shipped_rig("nuscenes").unwrap().cameras[0].clone();
    let mut left = front.clone();
    left.name = "LEFT".into();
    left.rotation = Rotation3::from_axis_angle(&Vector3::z_axis(), FRAC_PI_2) * front.rotation;
    let t = angles(&Rig::new(vec![front, left]).unwrap(), &grid());
    let n = grid().len();
    for i in 0..n {
        let d = (t[(n + i) * 2] - t[i * 2]) as f64;
        let d = (d + PI).rem_euclid(2.0 * PI) - PI;
        assert!((d - FRAC_PI_2).abs() < 1e-5, "patch {i}: Δθ {d}");
        assert!((t[(n + i) * 2 + 1] - t[i * 2 + 1]).abs() < 1e-6);
    }
}

#[test]
fn rays_behind_the_car_wrap_at_pi() {
    let rig = shipped_rig("nuscenes").unwrap();
    let back = rig
        .cameras
        .iter()
        .find(|c| c.name == "CAM_BACK")
        .unwrap()
        .clone();
    let t = angles(
        &Rig {
            cameras: vec![back],
        },
        &grid(),
    );
    let g = grid();
    let thetas: Vec<f32> = (0..g.len()).map(|i| t[i * 2]).collect();
    assert!(
        thetas.iter().all(|th| th.abs() > 2.0),
        "all rays point backwards"
    );
    // Looking backwards, image-right is the car's left (ego +y): θ just below +π there,
    // and just above −π at image-left; the seam runs through the middle of the image.
    let row = 5 * g.cols();
    assert!(
        thetas[row] < -2.3 && thetas[row + g.cols() - 1] > 2.3,
        "{} {}",
        thetas[row],
        thetas[row + g.cols() - 1]
    );
    assert!(thetas.iter().all(|th| th.abs() <= PI as f32));
    // The Fourier features are continuous across the seam.
    let mut a = [0f32; FOURIER_DIM];
    let mut b = [0f32; FOURIER_DIM];
    fourier_features(PI - 1e-6, 0.1, &mut a);
    fourier_features(-PI + 1e-6, 0.1, &mut b);
    assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-4));
}

#[test]
fn fourier_features_match_committed_vectors() {
    #[derive(serde::Deserialize)]
    struct Case {
        theta: f64,
        phi: f64,
        features: Vec<f32>,
    }
    #[derive(serde::Deserialize)]
    struct File {
        octaves: usize,
        cases: Vec<Case>,
    }
    let f: File = serde_json::from_str(include_str!("data/fourier_vectors.json")).unwrap();
    assert_eq!(f.octaves, FOURIER_OCTAVES);
    assert!(f.cases.len() >= 30);
    let mut out = [0f32; FOURIER_DIM];
    for c in &f.cases {
        fourier_features(c.theta, c.phi, &mut out);
        for (k, (a, b)) in out.iter().zip(&c.features).enumerate() {
            assert!(
                (a - b).abs() < 1e-6,
                "θ {} φ {} feature {k}: {a} vs {b}",
                c.theta,
                c.phi
            );
        }
    }
}

#[test]
fn feature_table_is_the_fourier_of_the_angle_table() {
    let rig = shipped_rig("nuscenes").unwrap();
    let a = angles(&rig, &grid());
    let f = features(&rig, &grid());
    assert_eq!(f.len(), 6 * 180 * FOURIER_DIM);
    let mut out = [0f32; FOURIER_DIM];
    for i in (0..6 * 180).step_by(37) {
        fourier_features(a[i * 2] as f64, a[i * 2 + 1] as f64, &mut out);
        for k in 0..FOURIER_DIM {
            assert!((out[k] - f[i * FOURIER_DIM + k]).abs() < 1e-4);
        }
    }
}
