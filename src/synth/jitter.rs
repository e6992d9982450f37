//! Rig jitter for training data (`nexo synth --jitter`), so that a model meets rigs it has
//! not seen. Per scene (the frames of one drive share their rig), with probability ½ the
//! base rig is perturbed:
//! yaw ±5°, pitch ±3°, roll ±2°, focal length ×[0.85, 1.15], mounting ±0.10 m per axis.
//! Otherwise a new rig of 4–7 cameras is drawn: yaws evenly spaced (random offset, ±5°
//! each), horizontal FOV 60°–120°, pitch ±5°, roll ±2°, mounted around a 2 m × 1.8 m
//! footprint at 1.4–2.2 m height. Every camera renders at the dataset size.
//!
//! With lenses ([`with_lenses`], `nexo synth --jitter --lenses`): per scene, with
//! probability `fisheye_share` (¼ by default) the rig becomes a surround fisheye rig (four equidistant ~180–210°
//! cameras low on the body, tilted 15–50° down, focal length set by the drawn field of
//! view, coefficients around the shipped `fisheye4` lens); otherwise each camera gets
//! plumb_bob distortion with probability ½ (k1 −0.35…0.1, k2 −0.05…0.15, p1, p2 ±0.002,
//! k3 −0.02…0.02), kept only where it is valid over the image.

use nalgebra::{Rotation3, Vector3};

use crate::calib::{Camera, Rig};
use crate::rng::Rng;

fn perturb_rotation(
    base: &Rotation3<f64>,
    r: &mut Rng,
    yaw: f64,
    pitch: f64,
    roll: f64,
) -> Rotation3<f64> {
    let d = f64::to_radians;
    let ry = Rotation3::from_axis_angle(&Vector3::z_axis(), d(r.range(-yaw, yaw)));
    // Pitch and roll about the camera's own x and z axes (right-multiplied).
    let rp = Rotation3::from_axis_angle(&Vector3::x_axis(), d(r.range(-pitch, pitch)));
    let rr = Rotation3::from_axis_angle(&Vector3::z_axis(), d(r.range(-roll, roll)));
    ry * base * rp * rr
}

/// A jittered rig for one frame, every camera at `width × height`.
pub fn jitter_rig(base: &Rig, r: &mut Rng, width: u32, height: u32) -> Rig {
    let cameras: Vec<Camera> = if r.chance(0.5) {
        base.cameras
            .iter()
            .map(|c| {
                let mut c = c.resized(width, height);
                let s = r.range(0.85, 1.15);
                c.fx *= s;
                c.fy *= s;
                c.rotation = perturb_rotation(&c.rotation, r, 5.0, 3.0, 2.0);
                c.translation +=
                    Vector3::new(r.range(-0.1, 0.1), r.range(-0.1, 0.1), r.range(-0.1, 0.1));
                c
            })
            .collect()
    } else {
        let n = r.int(4, 7) as usize;
        let offset = r.range(-180.0 / n as f64, 180.0 / n as f64);
        (0..n)
            .map(|i| {
                let yaw = (offset + 360.0 * i as f64 / n as f64 + r.range(-5.0, 5.0)).to_radians();
                let hfov = r.range(60.0, 120.0).to_radians();
                let f = (width as f64 / 2.0) / (hfov / 2.0).tan();
                let rot = crate::calib::look_rotation(yaw, r.range(-5.0, 5.0).to_radians());
                let rot = perturb_rotation(&rot, r, 0.0, 0.0, 2.0);
                let t = Vector3::new(1.0 + 1.0 * yaw.cos(), 0.9 * yaw.sin(), r.range(1.4, 2.2));
                Camera {
                    name: format!("CAM_{i}"),
                    width,
                    height,
                    fx: f,
                    fy: f,
                    cx: (width as f64 - 1.0) / 2.0 + r.range(-0.02, 0.02) * width as f64,
                    cy: (height as f64 - 1.0) / 2.0 + r.range(-0.02, 0.02) * height as f64,
                    rotation: rot,
                    translation: t,
                    lens: crate::calib::Lens::PINHOLE,
                }
            })
            .collect()
    };
    Rig::new(cameras).expect("jittered rigs stay valid")
}

/// A jittered rig with lens models drawn for its cameras (see the module docs). The sizes
/// stay those of `rig`.
pub fn with_lenses(rig: &Rig, r: &mut Rng, fisheye_share: f64) -> Rig {
    use crate::calib::{Lens, LensModel};
    let (width, height) = (rig.cameras[0].width, rig.cameras[0].height);
    if r.chance(fisheye_share) {
        let fov = r.range(180.0, 210.0).to_radians();
        let k = [
            -0.02 + r.range(-0.01, 0.01),
            0.003 + r.range(-0.001, 0.001),
            -0.0004 + r.range(-0.0001, 0.0001),
            0.00002,
        ];
        let lens = Lens::new(LensModel::Equidistant, &k).expect("drawn fisheye lens is valid");
        // The focal length that puts half the field of view at the image's side edges.
        let half = fov / 2.0;
        let td = half
            * (1.0
                + half
                    * half
                    * (k[0] + half * half * (k[1] + half * half * (k[2] + half * half * k[3]))));
        let f = (width as f64 / 2.0) / td;
        let cams = [0.0f64, 90.0, 180.0, -90.0]
            .iter()
            .enumerate()
            .map(|(i, &yaw)| {
                let yaw = (yaw + r.range(-5.0, 5.0)).to_radians();
                let pitch = -r.range(15.0, 50.0).to_radians();
                let rot =
                    perturb_rotation(&crate::calib::look_rotation(yaw, pitch), r, 0.0, 0.0, 2.0);
                let t = Vector3::new(1.4 + 2.4 * yaw.cos(), 1.0 * yaw.sin(), r.range(0.5, 1.1));
                Camera {
                    name: format!("FISH_{i}"),
                    width,
                    height,
                    fx: f,
                    fy: f,
                    cx: (width as f64 - 1.0) / 2.0 + r.range(-0.01, 0.01) * width as f64,
                    cy: (height as f64 - 1.0) / 2.0 + r.range(-0.01, 0.01) * height as f64,
                    rotation: rot,
                    translation: t,
                    lens,
                }
            })
            .collect();
        return Rig::new(cams).expect("drawn fisheye rigs are valid");
    }
    let cams = rig
        .cameras
        .iter()
        .map(|c| {
            let mut c = c.clone();
            if r.chance(0.5) {
                let k = [
                    r.range(-0.35, 0.1),
                    r.range(-0.05, 0.15),
                    r.range(-0.002, 0.002),
                    r.range(-0.002, 0.002),
                    r.range(-0.02, 0.02),
                ];
                if let Ok(lens) = Lens::new(LensModel::PlumbBob, &k) {
                    let before = c.lens;
                    c.lens = lens;
                    if c.validate().is_err() {
                        c.lens = before;
                    }
                }
            }
            c
        })
        .collect();
    Rig::new(cams).expect("cameras stay valid")
}
