//! Rigs that ship with nexo, selectable by name.
//!
//! - `nuscenes`: the six cameras of nuScenes log n015 (yaw, mounting and fx from
//!   FIELD-NOTES; CAM_FRONT's rotation is the logged quaternion; the other rotations are
//!   built from their yaw with zero pitch/roll, and cx/cy are typical nuScenes values).
//! - `ddad`: six 1936×1216 cameras at 60° intervals (≈85° horizontal FOV).
//! - `waymo5`: Waymo's five cameras (three 1920×1280 front cameras, two 1920×886 sides).
//! - `fisheye4`: a surround-view parking rig: four 1280×800 equidistant (Kannala–Brandt)
//!   fisheyes of ~195° horizontal field of view, low on the body and tilted down (front
//!   grille, mirrors, tailgate) — the layout of WoodScape-style rigs.

use nalgebra::{Matrix3, Rotation3, Vector3};

use super::camera::rotation_from_wxyz;
use super::{Camera, Rig};

/// Names accepted by [`shipped_rig`].
pub const SHIPPED_RIGS: [&str; 4] = ["nuscenes", "ddad", "waymo5", "fisheye4"];

/// The `fisheye4` lens: θd = θ(1 − 0.02θ² + 0.003θ⁴ − 0.0004θ⁶ + 0.00002θ⁸), increasing up
/// to π; f = 392 px puts 97.5° (θd 1.632) at the left and right image edges: 195°.
const FISHEYE4_K: [f64; 4] = [-0.02, 0.003, -0.0004, 0.00002];

/// Camera→ego rotation of a camera looking along ego yaw `yaw` (radians, + = left) and
/// pitch `pitch` (radians, + = up), with no roll.
pub fn look_rotation(yaw: f64, pitch: f64) -> Rotation3<f64> {
    // Optical frame → ego for a forward-looking camera: cam z → ego x, cam x → −ego y,
    // cam y → −ego z.
    let base = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
    let base = Rotation3::from_matrix_unchecked(base);
    // Pitch up is a rotation about ego −y (nose up), then yaw about ego z.
    Rotation3::from_axis_angle(&Vector3::z_axis(), yaw)
        * Rotation3::from_axis_angle(&-Vector3::y_axis(), pitch)
        * base
}

#[allow(clippy::too_many_arguments)]
fn cam(
    name: &str,
    w: u32,
    h: u32,
    f: f64,
    cx: f64,
    cy: f64,
    rot: Rotation3<f64>,
    t: [f64; 3],
) -> Camera {
    Camera {
        name: name.into(),
        width: w,
        height: h,
        fx: f,
        fy: f,
        cx,
        cy,
        rotation: rot,
        translation: Vector3::from(t),
        lens: crate::calib::Lens::PINHOLE,
    }
}

/// A shipped rig by name, or `None`.
pub fn shipped_rig(name: &str) -> Option<Rig> {
    let d = f64::to_radians;
    let cameras = match name {
        "nuscenes" => {
            let front = rotation_from_wxyz("CAM_FRONT", [0.4998, -0.5030, 0.4997, -0.4973])
                .expect("shipped quaternion is valid");
            vec![
                cam(
                    "CAM_FRONT",
                    1600,
                    900,
                    1266.4,
                    816.3,
                    491.5,
                    front,
                    [1.70, 0.02, 1.51],
                ),
                cam(
                    "CAM_FRONT_RIGHT",
                    1600,
                    900,
                    1260.8,
                    807.4,
                    495.4,
                    look_rotation(d(-56.4), 0.0),
                    [1.55, -0.49, 1.50],
                ),
                cam(
                    "CAM_BACK_RIGHT",
                    1600,
                    900,
                    1259.5,
                    807.9,
                    501.9,
                    look_rotation(d(-110.8), 0.0),
                    [1.01, -0.48, 1.56],
                ),
                cam(
                    "CAM_BACK",
                    1600,
                    900,
                    809.2,
                    829.2,
                    481.8,
                    look_rotation(d(179.9), 0.0),
                    [0.03, 0.00, 1.58],
                ),
                cam(
                    "CAM_BACK_LEFT",
                    1600,
                    900,
                    1256.7,
                    792.1,
                    492.8,
                    look_rotation(d(108.6), 0.0),
                    [1.04, 0.48, 1.59],
                ),
                cam(
                    "CAM_FRONT_LEFT",
                    1600,
                    900,
                    1272.6,
                    826.6,
                    479.8,
                    look_rotation(d(55.2), 0.0),
                    [1.52, 0.49, 1.51],
                ),
            ]
        }
        "ddad" => (0..6)
            .map(|i| {
                let yaw = d(-60.0 * i as f64);
                let t = [1.2 + 0.9 * yaw.cos(), 0.9 * yaw.sin(), 1.6];
                let name = format!("CAMERA_{:02}", i + 1);
                cam(
                    &name,
                    1936,
                    1216,
                    1060.0,
                    967.5,
                    607.5,
                    look_rotation(yaw, 0.0),
                    t,
                )
            })
            .collect(),
        "waymo5" => vec![
            cam(
                "FRONT",
                1920,
                1280,
                2060.0,
                959.5,
                639.5,
                look_rotation(0.0, 0.0),
                [1.54, -0.02, 2.12],
            ),
            cam(
                "FRONT_LEFT",
                1920,
                1280,
                2060.0,
                959.5,
                639.5,
                look_rotation(d(45.0), 0.0),
                [1.50, 0.09, 2.12],
            ),
            cam(
                "FRONT_RIGHT",
                1920,
                1280,
                2060.0,
                959.5,
                639.5,
                look_rotation(d(-45.0), 0.0),
                [1.50, -0.13, 2.12],
            ),
            cam(
                "SIDE_LEFT",
                1920,
                886,
                2060.0,
                959.5,
                442.5,
                look_rotation(d(90.0), 0.0),
                [1.43, 0.10, 2.12],
            ),
            cam(
                "SIDE_RIGHT",
                1920,
                886,
                2060.0,
                959.5,
                442.5,
                look_rotation(d(-90.0), 0.0),
                [1.43, -0.15, 2.12],
            ),
        ],
        "fisheye4" => [
            ("FRONT", 0.0, -25.0, [3.80, 0.00, 0.60]),
            ("LEFT", 90.0, -45.0, [2.05, 1.02, 1.05]),
            ("REAR", 180.0, -25.0, [-0.95, 0.00, 0.85]),
            ("RIGHT", -90.0, -45.0, [2.05, -1.02, 1.05]),
        ]
        .into_iter()
        .map(|(name, yaw, pitch, t)| {
            let mut c = cam(
                name,
                1280,
                800,
                392.0,
                639.5,
                399.5,
                look_rotation(d(yaw), d(pitch)),
                t,
            );
            c.lens = super::Lens::new(super::LensModel::Equidistant, &FISHEYE4_K)
                .expect("the fisheye4 lens is valid");
            c
        })
        .collect(),
        _ => return None,
    };
    Some(Rig::new(cameras).expect("shipped rigs are valid"))
}
