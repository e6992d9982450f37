//! Importer for ROS camera calibration: a `sensor_msgs/CameraInfo` in YAML (either the
//! message as `ros2 topic echo` prints it — `width`, `height`, `k`, `p` — or the
//! camera_calibration_parsers file — `image_width`, `camera_matrix.data`,
//! `projection_matrix.data`; ROS 1 capitalised `K`/`P` too), plus the camera→ego extrinsic
//! as a `geometry_msgs/Transform` YAML (`translation: {x, y, z}`, `rotation: {x, y, z, w}`,
//! optionally under `transform:`). ROS quaternions are **x, y, z, w**.
//!
//! Which images the calibration describes ([`RosImages`]): raw images by default (ROS
//! `image_raw`): intrinsics from K and the lens from `distortion_model` + D (plumb_bob,
//! rational_polynomial, equidistant; anything else is refused by name). Images rectified
//! upstream (`image_rect`) take P and no distortion, the rectification rotation R folded
//! into the extrinsic.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde_yaml::Value;

use super::rigfile::lens_of;
use super::{CalibError, Camera, Lens, LensModel};

/// What the camera's images are: as the sensor delivers them, or rectified upstream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RosImages {
    /// `image_raw`: K and the distortion model with D.
    #[default]
    Raw,
    /// `image_rect`: P, no distortion; the rectified frame is R · camera.
    Rectified,
}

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
    images: RosImages,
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
    let r = match get(&doc, &["r", "R", "rectification_matrix"]) {
        Some(v) => Some(numbers(v, "CameraInfo R")?),
        None => None,
    };
    let model_name = get(&doc, &["distortion_model"])
        .and_then(Value::as_str)
        .unwrap_or("");
    let d = match get(&doc, &["d", "D", "distortion_coefficients"]) {
        Some(v) => numbers(v, "CameraInfo D")?,
        None => Vec::new(),
    };
    let (translation, q) = parse_extrinsic(extrinsic_yaml)?;
    camera_from_info(
        &CameraInfoFields {
            name: &name,
            width,
            height,
            k: k.as_deref(),
            p: p.as_deref(),
            r: r.as_deref(),
            distortion_model: model_name,
            d: &d,
        },
        images,
        translation,
        q,
    )
}

/// The fields of a `sensor_msgs/CameraInfo` that make a camera, from whichever source.
#[derive(Debug, Clone, Copy)]
pub struct CameraInfoFields<'a> {
    pub name: &'a str,
    pub width: u32,
    pub height: u32,
    pub k: Option<&'a [f64]>,
    pub p: Option<&'a [f64]>,
    pub r: Option<&'a [f64]>,
    pub distortion_model: &'a str,
    pub d: &'a [f64],
}

/// Builds one camera from CameraInfo fields and its camera→ego pose, following the
/// raw-vs-rectified rule of [`RosImages`].
pub fn camera_from_info(
    info: &CameraInfoFields<'_>,
    images: RosImages,
    translation: Vector3<f64>,
    q: UnitQuaternion<f64>,
) -> Result<Camera, CalibError> {
    let name = info.name.to_string();
    let (width, height) = (info.width, info.height);
    let (k, p, r) = (info.k, info.p, info.r);
    let (fx, fy, cx, cy, lens, rect) = match images {
        RosImages::Raw => {
            let k = k.filter(|k| k.len() == 9).ok_or_else(|| {
                CalibError::Import("CameraInfo: raw images need K (9 numbers)".into())
            })?;
            if k.iter().all(|&v| v == 0.0) {
                return Err(CalibError::Import(format!(
                    "CameraInfo of {name}: K is all zero (an uncalibrated camera)"
                )));
            }
            let model_name = info.distortion_model;
            let model =
                LensModel::from_name(model_name).ok_or_else(|| CalibError::UnknownLensModel {
                    camera: name.clone(),
                    value: model_name.into(),
                })?;
            let d = info.d;
            // ROS writes plumb_bob with an empty or all-zero D for ideal cameras.
            let perspective = matches!(model, LensModel::PlumbBob | LensModel::RationalPolynomial);
            let lens = if perspective && d.iter().all(|&v| v == 0.0) {
                Lens::PINHOLE
            } else {
                lens_of(&name, model, d)?
            };
            (k[0], k[4], k[2], k[5], lens, None)
        }
        RosImages::Rectified => {
            let p = p.filter(|p| p.len() == 12 && p[0] != 0.0).ok_or_else(|| {
                CalibError::Import("CameraInfo: rectified images need P (12 numbers)".into())
            })?;
            let rect = match r {
                Some(r) if r.len() == 9 => Some(nalgebra::Matrix3::from_row_slice(r)),
                Some(_) => {
                    return Err(CalibError::Import(
                        "CameraInfo: R must have 9 numbers".into(),
                    ))
                }
                None => None,
            };
            (p[0], p[5], p[2], p[6], Lens::PINHOLE, rect)
        }
    };
    let mut rotation = q.to_rotation_matrix();
    if let Some(r) = rect {
        // x_rect = R x_cam, so rectified → ego is (camera → ego) · Rᵀ.
        super::camera::validate_rotation_matrix(&name, &r)?;
        rotation *= nalgebra::Rotation3::from_matrix(&r.transpose());
    }
    let cam = Camera {
        name,
        width,
        height,
        fx,
        fy,
        cx,
        cy,
        rotation,
        translation,
        lens,
    };
    cam.validate()?;
    Ok(cam)
}
