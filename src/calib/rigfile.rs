//! The rig TOML format (see README "Rig files"):
//!
//! ```toml
//! [[camera]]
//! name = "CAM_FRONT"
//! width = 1600
//! height = 900
//! fx = 1266.4
//! fy = 1266.4
//! cx = 816.3
//! cy = 491.5
//! rotation = [0.4998, -0.5030, 0.4997, -0.4973]   # camera->ego quaternion, w x y z
//! translation = [1.70, 0.02, 1.51]
//! ```
//! `rotation_matrix = [9 numbers, row-major]` may be given instead of `rotation`.
//! `distortion_model = "plumb_bob" | "rational_polynomial" | "equidistant"` with
//! `distortion = [...]` (ROS D order) gives the lens; without them the camera is a pinhole.
//! Any other key is an error naming key and camera.

use std::fmt::Write as _;

use nalgebra::Vector3;
use toml::{Table, Value};

use super::camera::{rotation_from_rows, rotation_from_wxyz};
use super::{CalibError, Camera, Lens, LensModel, Rig};

/// Parses and validates a rig file.
pub fn parse_rig_toml(text: &str) -> Result<Rig, CalibError> {
    let table: Table = text
        .parse()
        .map_err(|e: toml::de::Error| CalibError::Parse(e.to_string()))?;
    let cams = match table.get("camera") {
        None => return Err(CalibError::NoCameras),
        Some(Value::Array(a)) => a,
        Some(_) => {
            return Err(CalibError::Parse(
                "`camera` must be an array of tables ([[camera]])".into(),
            ))
        }
    };
    let mut cameras = Vec::with_capacity(cams.len());
    for (index, entry) in cams.iter().enumerate() {
        let t = entry
            .as_table()
            .ok_or_else(|| CalibError::Parse(format!("camera #{index} is not a table")))?;
        cameras.push(parse_camera(index, t)?);
    }
    if cameras.len() > super::MAX_CAMERAS {
        return Err(CalibError::TooManyCameras {
            count: cameras.len(),
            max: super::MAX_CAMERAS,
        });
    }
    Rig::new(cameras)
}

/// The keys of a `[[camera]]` table; any other is refused (a field nexo does not
/// understand is an error, never silently dropped).
const CAMERA_KEYS: [&str; 12] = [
    "name",
    "width",
    "height",
    "fx",
    "fy",
    "cx",
    "cy",
    "rotation",
    "rotation_matrix",
    "translation",
    "distortion_model",
    "distortion",
];

fn parse_camera(index: usize, t: &Table) -> Result<Camera, CalibError> {
    let name = match t.get("name") {
        Some(Value::String(s)) => s.clone(),
        Some(_) => {
            return Err(CalibError::Parse(format!(
                "camera #{index}: `name` must be a string"
            )))
        }
        None => {
            return Err(CalibError::Parse(format!(
                "camera #{index}: missing field `name`"
            )))
        }
    };
    let num = |field: &'static str| -> Result<f64, CalibError> {
        match t.get(field) {
            Some(Value::Float(f)) => Ok(*f),
            Some(Value::Integer(i)) => Ok(*i as f64),
            Some(_) => Err(CalibError::Parse(format!(
                "camera {name}: `{field}` must be a number"
            ))),
            None => Err(CalibError::Parse(format!(
                "camera {name}: missing field `{field}`"
            ))),
        }
    };
    let size = |field: &'static str| -> Result<u32, CalibError> {
        match t.get(field) {
            Some(Value::Integer(i)) if *i == 0 => Err(CalibError::ZeroSize {
                camera: name.clone(),
                field,
            }),
            Some(Value::Integer(i)) if *i > 0 && *i <= 65535 => Ok(*i as u32),
            Some(Value::Integer(i)) => Err(CalibError::Parse(format!(
                "camera {name}: `{field}` = {i} is not an image size (1..=65535)"
            ))),
            Some(_) => Err(CalibError::Parse(format!(
                "camera {name}: `{field}` must be an integer"
            ))),
            None => Err(CalibError::Parse(format!(
                "camera {name}: missing field `{field}`"
            ))),
        }
    };
    let list = |field: &'static str| -> Result<Option<Vec<f64>>, CalibError> {
        match t.get(field) {
            None => Ok(None),
            Some(Value::Array(a)) => a
                .iter()
                .map(|v| match v {
                    Value::Float(f) => Ok(*f),
                    Value::Integer(i) => Ok(*i as f64),
                    _ => Err(CalibError::Parse(format!(
                        "camera {name}: `{field}` must hold numbers"
                    ))),
                })
                .collect::<Result<Vec<_>, _>>()
                .map(Some),
            Some(_) => Err(CalibError::Parse(format!(
                "camera {name}: `{field}` must be an array"
            ))),
        }
    };
    if let Some(field) = t.keys().find(|k| !CAMERA_KEYS.contains(&k.as_str())) {
        return Err(CalibError::UnknownField {
            camera: name,
            field: field.clone(),
        });
    }
    let width = size("width")?;
    let height = size("height")?;
    let (fx, fy, cx, cy) = (num("fx")?, num("fy")?, num("cx")?, num("cy")?);
    let rotation = match (list("rotation")?, list("rotation_matrix")?) {
        (Some(q), None) => {
            if q.len() != 4 {
                return Err(CalibError::Arity {
                    camera: name,
                    field: "rotation",
                    expected: 4,
                    got: q.len(),
                });
            }
            rotation_from_wxyz(&name, [q[0], q[1], q[2], q[3]])?
        }
        (None, Some(m)) => rotation_from_rows(&name, &m)?,
        _ => return Err(CalibError::RotationSpec { camera: name }),
    };
    let tr = list("translation")?
        .ok_or_else(|| CalibError::Parse(format!("camera {name}: missing field `translation`")))?;
    if tr.len() != 3 {
        return Err(CalibError::Arity {
            camera: name,
            field: "translation",
            expected: 3,
            got: tr.len(),
        });
    }
    let model = match t.get("distortion_model") {
        None => LensModel::Pinhole,
        Some(Value::String(m)) => {
            LensModel::from_name(m).ok_or_else(|| CalibError::UnknownLensModel {
                camera: name.clone(),
                value: m.clone(),
            })?
        }
        Some(_) => {
            return Err(CalibError::Parse(format!(
                "camera {name}: `distortion_model` must be a string"
            )))
        }
    };
    let coefficients = list("distortion")?.unwrap_or_default();
    let lens = lens_of(&name, model, &coefficients)?;
    let cam = Camera {
        name,
        width,
        height,
        fx,
        fy,
        cx,
        cy,
        rotation,
        translation: Vector3::new(tr[0], tr[1], tr[2]),
        lens,
    };
    cam.validate()?;
    Ok(cam)
}

/// The lens of `model` with `coefficients` (ROS D order), as a calibration error naming the
/// camera. A pinhole may list no coefficients or only zeros (what ROS writes for `none`).
pub(crate) fn lens_of(
    camera: &str,
    model: LensModel,
    coefficients: &[f64],
) -> Result<Lens, CalibError> {
    if model == LensModel::Pinhole && coefficients.iter().all(|&c| c == 0.0) {
        return Ok(Lens::PINHOLE);
    }
    Lens::new(model, coefficients).map_err(|e| CalibError::Distortion {
        camera: camera.into(),
        reason: e.to_string(),
    })
}

/// The lens of a C camera struct: a model value (0 = none, 1 = plumb_bob,
/// 2 = rational_polynomial, 3 = equidistant) and 8 coefficient slots, the ones past the
/// model's count zero.
pub fn lens_from_c(camera: &str, model: u32, coefficients: &[f64; 8]) -> Result<Lens, CalibError> {
    let m = LensModel::ALL.get(model as usize).copied().ok_or_else(|| {
        CalibError::UnknownLensModel {
            camera: camera.into(),
            value: model.to_string(),
        }
    })?;
    let n = m.coefficients();
    if let Some(i) = (n..8).find(|&i| coefficients[i] != 0.0) {
        return Err(CalibError::Distortion {
            camera: camera.into(),
            reason: format!(
                "{} takes {n} coefficients, but distortion[{i}] = {} is set",
                m.name(),
                coefficients[i]
            ),
        });
    }
    lens_of(camera, m, &coefficients[..n])
}

/// A lens as the C structs carry it: model value and 8 coefficient slots.
pub fn lens_to_c(lens: &Lens) -> (u32, [f64; 8]) {
    let mut d = [0.0; 8];
    d[..lens.coefficients().len()].copy_from_slice(lens.coefficients());
    let model = LensModel::ALL
        .iter()
        .position(|m| *m == lens.model())
        .unwrap_or(0) as u32;
    (model, d)
}

/// Writes a rig as TOML in the documented format (quaternions w x y z), with numbers in
/// shortest round-trip form so that parse(write(rig)) reproduces the rig.
pub fn rig_to_toml(rig: &Rig) -> String {
    let mut s = String::from(
        "# nexo rig file: camera->ego extrinsics, OpenCV intrinsics and lens models.\n",
    );
    s.push_str("# ego: x forward, y left, z up; camera: x right, y down, z forward.\n");
    for c in &rig.cameras {
        let q = c.quaternion();
        let q = q.quaternion();
        let _ = write!(
            s,
            "\n[[camera]]\nname = {}\nwidth = {}\nheight = {}\nfx = {:?}\nfy = {:?}\ncx = {:?}\ncy = {:?}\n\
             rotation = [{:?}, {:?}, {:?}, {:?}]   # w x y z, camera->ego\ntranslation = [{:?}, {:?}, {:?}]\n{}",
            toml_string(&c.name),
            c.width,
            c.height,
            c.fx,
            c.fy,
            c.cx,
            c.cy,
            q.w,
            q.i,
            q.j,
            q.k,
            c.translation.x,
            c.translation.y,
            c.translation.z,
            lens_toml(&c.lens)
        );
    }
    s
}

/// The `distortion_model` and `distortion` lines of a lens (none for a pinhole).
fn lens_toml(lens: &Lens) -> String {
    if lens.model() == LensModel::Pinhole {
        return String::new();
    }
    let k: Vec<String> = lens
        .coefficients()
        .iter()
        .map(|v| format!("{v:?}"))
        .collect();
    format!(
        "distortion_model = \"{}\"\ndistortion = [{}]\n",
        lens.model().name(),
        k.join(", ")
    )
}

/// A TOML basic string: quotes, backslashes and control characters escaped.
fn toml_string(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    out.push('"');
    for ch in s.chars() {
        match ch {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if (c as u32) < 0x20 || c as u32 == 0x7f => {
                let _ = write!(out, "\\u{:04X}", c as u32);
            }
            c => out.push(c),
        }
    }
    out.push('"');
    out
}
