//! Importer for nuScenes calibration tables: `calibrated_sensor.json` (sensor→ego
//! translation in metres, rotation quaternion w x y z, `camera_intrinsic` 3×3) joined with
//! `sensor.json` (channel names and modality). One camera per channel: the first
//! calibrated_sensor row of each camera channel, cameras ordered around the vehicle as in
//! nuScenes (FRONT, FRONT_RIGHT, BACK_RIGHT, BACK, BACK_LEFT, FRONT_LEFT), other channels
//! after them in file order. nuScenes images are 1600×900 and already undistorted.

use nalgebra::Vector3;
use serde::Deserialize;

use super::camera::rotation_from_wxyz;
use super::{CalibError, Camera, Rig};

#[derive(Deserialize)]
struct Sensor {
    token: String,
    channel: String,
    modality: String,
}

#[derive(Deserialize)]
struct CalibratedSensor {
    sensor_token: String,
    translation: Vec<f64>,
    rotation: Vec<f64>,
    #[serde(default)]
    camera_intrinsic: Vec<Vec<f64>>,
}

const RING_ORDER: [&str; 6] = [
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_FRONT_LEFT",
];

/// Imports the camera rig from the two JSON tables; `width`/`height` is the image size
/// (1600×900 for nuScenes).
pub fn import_nuscenes(
    calibrated_sensor_json: &str,
    sensor_json: &str,
    width: u32,
    height: u32,
) -> Result<Rig, CalibError> {
    let sensors: Vec<Sensor> = serde_json::from_str(sensor_json)
        .map_err(|e| CalibError::Import(format!("sensor.json: {e}")))?;
    let calibs: Vec<CalibratedSensor> = serde_json::from_str(calibrated_sensor_json)
        .map_err(|e| CalibError::Import(format!("calibrated_sensor.json: {e}")))?;
    let mut channels: Vec<(&str, &CalibratedSensor)> = Vec::new();
    for c in &calibs {
        let Some(s) = sensors.iter().find(|s| s.token == c.sensor_token) else {
            continue;
        };
        if s.modality != "camera" || channels.iter().any(|(ch, _)| *ch == s.channel) {
            continue;
        }
        channels.push((s.channel.as_str(), c));
    }
    if channels.is_empty() {
        return Err(CalibError::Import(
            "no camera channel found in sensor.json/calibrated_sensor.json".into(),
        ));
    }
    let rank = |ch: &str| {
        RING_ORDER
            .iter()
            .position(|r| *r == ch)
            .unwrap_or(RING_ORDER.len())
    };
    channels.sort_by_key(|(ch, _)| rank(ch)); // stable: unknown channels keep file order
    let mut cameras = Vec::with_capacity(channels.len());
    for (channel, c) in channels {
        cameras.push(camera_from_row(channel, c, width, height)?);
    }
    Rig::new(cameras)
}

fn camera_from_row(
    channel: &str,
    c: &CalibratedSensor,
    width: u32,
    height: u32,
) -> Result<Camera, CalibError> {
    let arity = |field, expected, got| CalibError::Arity {
        camera: channel.into(),
        field,
        expected,
        got,
    };
    if c.rotation.len() != 4 {
        return Err(arity("rotation", 4, c.rotation.len()));
    }
    if c.translation.len() != 3 {
        return Err(arity("translation", 3, c.translation.len()));
    }
    if c.camera_intrinsic.len() != 3 || c.camera_intrinsic.iter().any(|r| r.len() != 3) {
        return Err(arity(
            "camera_intrinsic",
            9,
            c.camera_intrinsic.iter().map(Vec::len).sum(),
        ));
    }
    let k = &c.camera_intrinsic;
    let q = &c.rotation;
    let cam = Camera {
        name: channel.into(),
        width,
        height,
        fx: k[0][0],
        fy: k[1][1],
        cx: k[0][2],
        cy: k[1][2],
        rotation: rotation_from_wxyz(channel, [q[0], q[1], q[2], q[3]])?,
        translation: Vector3::new(c.translation[0], c.translation[1], c.translation[2]),
        lens: crate::calib::Lens::PINHOLE,
    };
    cam.validate()?;
    Ok(cam)
}

/// Writes a rig as nuScenes tables (the inverse of [`import_nuscenes`]), returning
/// `(calibrated_sensor.json, sensor.json)`.
pub fn export_nuscenes(rig: &Rig) -> (String, String) {
    let mut calib = Vec::new();
    let mut sensors = Vec::new();
    for (i, c) in rig.cameras.iter().enumerate() {
        let q = c.quaternion();
        let q = q.quaternion();
        calib.push(serde_json::json!({
            "token": format!("calib{i:04}"),
            "sensor_token": format!("sensor{i:04}"),
            "translation": [c.translation.x, c.translation.y, c.translation.z],
            "rotation": [q.w, q.i, q.j, q.k],
            "camera_intrinsic": [[c.fx, 0.0, c.cx], [0.0, c.fy, c.cy], [0.0, 0.0, 1.0]],
        }));
        sensors.push(serde_json::json!({
            "token": format!("sensor{i:04}"), "channel": c.name, "modality": "camera",
        }));
    }
    (
        serde_json::Value::from(calib).to_string(),
        serde_json::Value::from(sensors).to_string(),
    )
}
