//! Rig jitter for training data (`nexo synth --jitter`), so that a model meets rigs it has
//! not seen. Per frame, with probability ½ the base rig is perturbed:
//! yaw ±5°, pitch ±3°, roll ±2°, focal length ×[0.85, 1.15], mounting ±0.10 m per axis.
//! Otherwise a new rig of 4–7 cameras is drawn: yaws evenly spaced (random offset, ±5°
//! each), horizontal FOV 60°–120°, pitch ±5°, roll ±2°, mounted around a 2 m × 1.8 m
//! footprint at 1.4–2.2 m height. Every camera renders at the dataset size.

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
