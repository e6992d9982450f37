//! Importer for ROS camera calibration: a `sensor_msgs/CameraInfo` in YAML (either the
//! message as `ros2 topic echo` prints it — `width`, `height`, `k`, `p` — or the
//! camera_calibration_parsers file — `image_width`, `camera_matrix.data`,
//! `projection_matrix.data`; ROS 1 capitalised `K`/`P` too), plus the camera→ego extrinsic
//! as a `geometry_msgs/Transform` YAML (`translation: {x, y, z}`, `rotation: {x, y, z, w}`,
//! optionally under `transform:`). ROS quaternions are **x, y, z, w**.
//!
//! Intrinsics come from P (the rectified image's projection) when it is present and
//! non-zero, else from K: nexo expects undistorted images.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde_yaml::Value;

use super::{CalibError, Camera};

fn get<'a>(v: &'a Value, keys: &[&str]) -> Option<&'a Value> {
    keys.iter().find_map(|k| v.get(*k))
}

fn numbers(v: &Value, what: &str) -> Result<Vec<f64>, CalibError> {
    let seq = match v {
        Value::Sequence(s) => s,
        Value::Mapping(_) => match v.get("data") {
            Some(Value::Sequence(s)) => s,
            _ => {
                return Err(CalibError::Import(format!(
                    "{what}: expected a list or a mapping with `data`"
                )))
            }
        },
        _ => {
            return Err(CalibError::Import(format!(
                "{what}: expected a list of numbers"
            )))
        }
    };
    seq.iter()
        .map(|x| {
            x.as_f64()
                .ok_or_else(|| CalibError::Import(format!("{what}: not a number: {x:?}")))
        })
        .collect()
}

fn scalar(v: &Value, keys: &[&str], what: &str) -> Result<f64, CalibError> {
    get(v, keys)
        .and_then(Value::as_f64)
        .ok_or_else(|| CalibError::Import(format!("{what}: missing or not a number")))
}

/// Parses a geometry_msgs/Transform YAML into (translation, rotation camera→ego).
pub fn parse_extrinsic(yaml: &str) -> Result<(Vector3<f64>, UnitQuaternion<f64>), CalibError> {
    let doc: Value = serde_yaml::from_str(yaml)
        .map_err(|e| CalibError::Import(format!("extrinsic YAML: {e}")))?;
    let t = doc.get("transform").unwrap_or(&doc);
    let tr = t
        .get("translation")
        .ok_or_else(|| CalibError::Import("extrinsic: missing `translation`".into()))?;
    let rot = t
        .get("rotation")
        .ok_or_else(|| CalibError::Import("extrinsic: missing `rotation`".into()))?;
    let translation = Vector3::new(
        scalar(tr, &["x"], "extrinsic translation.x")?,
        scalar(tr, &["y"], "extrinsic translation.y")?,
        scalar(tr, &["z"], "extrinsic translation.z")?,
    );
    let (x, y, z, w) = (
        scalar(rot, &["x"], "extrinsic rotation.x")?,
        scalar(rot, &["y"], "extrinsic rotation.y")?,
        scalar(rot, &["z"], "extrinsic rotation.z")?,
        scalar(rot, &["w"], "extrinsic rotation.w")?,
    );
    let q = Quaternion::new(w, x, y, z);
    if !q.coords.iter().all(|v| v.is_finite()) || !translation.iter().all(|v| v.is_finite()) {
        return Err(CalibError::Import("extrinsic: non-finite number".into()));
    }
    if (q.norm() - 1.0).abs() > 1e-3 {
        return Err(CalibError::QuaternionNorm {
            camera: "extrinsic".into(),
            norm: q.norm(),
        });
    }
    Ok((translation, UnitQuaternion::from_quaternion(q)))
}

/// Builds one camera from a CameraInfo YAML and an extrinsic YAML. `name` overrides the
/// `camera_name` / `header.frame_id` of the file when given.
pub fn import_ros(
    camera_info_yaml: &str,
    extrinsic_yaml: &str,
    name: Option<&str>,
) -> Result<Camera, CalibError> {
    let doc: Value = serde_yaml::from_str(camera_info_yaml)
        .map_err(|e| CalibError::Import(format!("CameraInfo YAML: {e}")))?;
    let file_name = get(&doc, &["camera_name"])
        .and_then(Value::as_str)
        .or_else(|| {
            doc.get("header")
                .and_then(|h| h.get("frame_id"))
                .and_then(Value::as_str)
        });
    let name = name.or(file_name).unwrap_or("camera").to_string();
    let size = |keys: &[&str], what: &str| -> Result<u32, CalibError> {
        let v = get(&doc, keys).and_then(Value::as_u64).ok_or_else(|| {
            CalibError::Import(format!("CameraInfo: missing or invalid `{what}`"))
        })?;
        u32::try_from(v)
            .map_err(|_| CalibError::Import(format!("CameraInfo: `{what}` = {v} too large")))
    };
    let width = size(&["width", "image_width"], "width")?;
    let height = size(&["height", "image_height"], "height")?;
    let k = match get(&doc, &["k", "K", "camera_matrix"]) {
        Some(v) => Some(numbers(v, "CameraInfo K")?),
        None => None,
    };
    let p = match get(&doc, &["p", "P", "projection_matrix"]) {
        Some(v) => Some(numbers(v, "CameraInfo P")?),
        None => None,
    };
    let (fx, fy, cx, cy) = match (&p, &k) {
        (Some(p), _) if p.len() == 12 && p[0] != 0.0 => (p[0], p[5], p[2], p[6]),
        (_, Some(k)) if k.len() == 9 => (k[0], k[4], k[2], k[5]),
        _ => {
            return Err(CalibError::Import(
                "CameraInfo: need K (9 numbers) or P (12 numbers)".into(),
            ))
        }
    };
    let (translation, q) = parse_extrinsic(extrinsic_yaml)?;
    let cam = Camera {
        name,
        width,
        height,
        fx,
        fy,
        cx,
        cy,
        rotation: q.to_rotation_matrix(),
        translation,
    };
    cam.validate()?;
    Ok(cam)
}
