//! nuScenes-format folders:
//!
//! ```text
//! DIR/
//!   samples/CAM_*/<name>.jpg          key-frame images (undistorted)
//!   samples/LIDAR_TOP/<name>.pcd.bin  float32 × 5 per point: x, y, z (LiDAR sensor frame,
//!                                     metres), intensity, ring
//!   v1.0-*/sensor.json                token, channel, modality
//!   v1.0-*/calibrated_sensor.json     token, sensor_token, translation, rotation (w x y z,
//!                                     sensor → ego), camera_intrinsic
//!   v1.0-*/sample_data.json           token, sample_token, calibrated_sensor_token, filename,
//!                                     width, height, timestamp (µs), is_key_frame
//! ```
//!
//! A frame is a sample: its key-frame sample_data rows, one per camera channel plus the
//! LiDAR. The rig of each frame comes from its rows' calibrated sensors (cameras in the
//! nuScenes ring order, other camera channels after them by name). The sweep is moved into
//! the ego frame with the LiDAR's calibrated sensor, and the ground truth of each camera is
//! the sweep projected into it (nearest point per pixel). The sensors' small timestamp
//! differences are not compensated (that needs ego_pose.json, which this reader does not
//! require).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Quaternion, Rotation3, UnitQuaternion, Vector3};
use serde::Deserialize;

use super::dataset::Frame;
use super::error::EvalError;
use crate::calib::{Camera, Rig};

#[derive(Deserialize)]
struct Sensor {
    token: String,
    channel: String,
    modality: String,
}

#[derive(Deserialize)]
struct CalibratedSensor {
    token: String,
    sensor_token: String,
    translation: Vec<f64>,
    rotation: Vec<f64>,
    #[serde(default)]
    camera_intrinsic: Vec<Vec<f64>>,
}

#[derive(Deserialize)]
struct SampleData {
    sample_token: String,
    calibrated_sensor_token: String,
    filename: String,
    #[serde(default)]
    width: u32,
    #[serde(default)]
    height: u32,
    #[serde(default)]
    timestamp: u64,
    #[serde(default)]
    is_key_frame: bool,
}

/// One sensor reading of a frame.
#[derive(Clone)]
struct Reading {
    channel: String,
    calib: usize,
    file: String,
    width: u32,
    height: u32,
}

#[derive(Clone)]
struct Sample {
    token: String,
    timestamp: u64,
    cameras: Vec<Reading>,
    lidar: Option<Reading>,
}

/// An opened nuScenes-format folder.
pub struct NuScenes {
    root: PathBuf,
    calibs: Vec<CalibratedSensor>,
    /// Every camera channel of the dataset, in rig order.
    channels: Vec<String>,
    samples: Vec<Sample>,
}

const RING_ORDER: [&str; 6] = [
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_FRONT_LEFT",
];

fn read_table<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<Vec<T>, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|e| EvalError::dataset(path, e))?;
    serde_json::from_str(&text).map_err(|e| EvalError::dataset(path, e))
}

/// The first `v1.0-*` folder (by name) that holds `sample_data.json`.
fn table_dir(root: &Path) -> Result<PathBuf, EvalError> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(|e| EvalError::dataset(root, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_dir()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("v1.0-"))
                && p.join("sample_data.json").is_file()
        })
        .collect();
    dirs.sort();
    dirs.into_iter()
        .next()
        .ok_or_else(|| EvalError::dataset(root, "no v1.0-*/ folder with sample_data.json"))
}

impl NuScenes {
    pub fn open(root: &Path) -> Result<NuScenes, EvalError> {
        let tables = table_dir(root)?;
        let sensors: Vec<Sensor> = read_table(&tables.join("sensor.json"))?;
        let calibs: Vec<CalibratedSensor> = read_table(&tables.join("calibrated_sensor.json"))?;
        let data: Vec<SampleData> = read_table(&tables.join("sample_data.json"))?;
        // calibrated_sensor rows name their sensor; sensor.json gives channel and modality.
        let mut calib_of: BTreeMap<&str, (usize, &Sensor)> = BTreeMap::new();
        for (i, c) in calibs.iter().enumerate() {
            if let Some(s) = sensors.iter().find(|s| s.token == c.sensor_token) {
                calib_of.insert(c.token.as_str(), (i, s));
            }
        }
        let mut samples: BTreeMap<String, Sample> = BTreeMap::new();
        let mut channels: Vec<String> = Vec::new();
        for d in data.iter().filter(|d| d.is_key_frame) {
            let Some(&(calib, sensor)) = calib_of.get(d.calibrated_sensor_token.as_str()) else {
                return Err(EvalError::dataset(
                    &tables.join("sample_data.json"),
                    format!(
                        "{}: calibrated_sensor_token {} is not in calibrated_sensor.json",
                        d.filename, d.calibrated_sensor_token
                    ),
                ));
            };
            let s = samples
                .entry(d.sample_token.clone())
                .or_insert_with(|| Sample {
                    token: d.sample_token.clone(),
                    timestamp: d.timestamp,
                    cameras: Vec::new(),
                    lidar: None,
                });
            let r = Reading {
                channel: sensor.channel.clone(),
                calib,
                file: d.filename.clone(),
                width: d.width,
                height: d.height,
            };
            match sensor.modality.as_str() {
                "camera" => {
                    if !channels.contains(&sensor.channel) {
                        channels.push(sensor.channel.clone());
                    }
                    s.cameras.push(r);
                }
                // The top LiDAR when a sample has several.
                "lidar" if s.lidar.is_none() || sensor.channel == "LIDAR_TOP" => {
                    s.timestamp = d.timestamp;
                    s.lidar = Some(r);
                }
                _ => {}
            }
        }
        let rank = |ch: &str| RING_ORDER.iter().position(|r| *r == ch).unwrap_or(6);
        channels.sort_by(|a, b| rank(a).cmp(&rank(b)).then(a.cmp(b)));
        let mut samples: Vec<Sample> = samples.into_values().collect();
        samples.sort_by(|a, b| a.timestamp.cmp(&b.timestamp).then(a.token.cmp(&b.token)));
        if samples.is_empty() {
            return Err(EvalError::dataset(
                &tables.join("sample_data.json"),
                "no key-frame sample_data rows",
            ));
        }
        Ok(NuScenes {
            root: root.to_path_buf(),
            calibs,
            channels,
            samples,
        })
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    pub fn frame_name(&self, i: usize) -> String {
        format!("sample {}", self.samples[i].token)
    }

    fn rotation(&self, name: &str, c: &CalibratedSensor) -> Result<Rotation3<f64>, String> {
        let q = &c.rotation;
        if q.len() != 4 || c.translation.len() != 3 {
            return Err(format!(
                "{name}: calibrated_sensor {} needs rotation [w, x, y, z] and translation [x, y, z]",
                c.token
            ));
        }
        let quat = Quaternion::new(q[0], q[1], q[2], q[3]);
        let n = quat.norm();
        if !n.is_finite() || (n - 1.0).abs() > 1e-3 {
            return Err(format!(
                "{name}: calibrated_sensor {} rotation has norm {n}, not 1",
                c.token
            ));
        }
        Ok(UnitQuaternion::from_quaternion(quat).to_rotation_matrix())
    }

    pub fn load(&self, i: usize) -> Result<Frame, EvalError> {
        let s = &self.samples[i];
        let name = self.frame_name(i);
        let tables = self.root.join("v1.0-*/calibrated_sensor.json");
        let table_err = |e: String| EvalError::frame(&name, &tables, e);
        let mut cameras = Vec::new();
        let mut images = Vec::new();
        for ch in &self.channels {
            let Some(r) = s.cameras.iter().find(|r| &r.channel == ch) else {
                return Err(EvalError::frame(
                    &name,
                    &self.root.join("v1.0-*/sample_data.json"),
                    format!("no key-frame image of {ch}"),
                ));
            };
            let path = self.root.join(&r.file);
            let (w, h, rgb) = decode_jpeg(&path).map_err(|e| EvalError::frame(&name, &path, e))?;
            if r.width != 0 && (w, h) != (r.width, r.height) {
                return Err(EvalError::frame(
                    &name,
                    &path,
                    format!(
                        "image is {w}x{h}, sample_data says {}x{}",
                        r.width, r.height
                    ),
                ));
            }
            let c = &self.calibs[r.calib];
            let k = &c.camera_intrinsic;
            if k.len() != 3 || k.iter().any(|row| row.len() != 3) {
                return Err(table_err(format!(
                    "{ch}: calibrated_sensor {} has no 3x3 camera_intrinsic",
                    c.token
                )));
            }
            let cam = Camera {
                name: ch.clone(),
                width: w,
                height: h,
                fx: k[0][0],
                fy: k[1][1],
                cx: k[0][2],
                cy: k[1][2],
                rotation: self.rotation(ch, c).map_err(table_err)?,
                translation: Vector3::new(c.translation[0], c.translation[1], c.translation[2]),
                lens: crate::calib::Lens::PINHOLE,
            };
            cameras.push(cam);
            images.push(rgb);
        }
        let rig = Rig::new(cameras).map_err(|e| table_err(e.to_string()))?;
        let Some(l) = &s.lidar else {
            return Err(EvalError::frame(
                &name,
                &self.root.join("v1.0-*/sample_data.json"),
                "no key-frame LiDAR sweep",
            ));
        };
        let path = self.root.join(&l.file);
        let c = &self.calibs[l.calib];
        let r = self.rotation(&l.channel, c).map_err(table_err)?;
        let t = Vector3::new(c.translation[0], c.translation[1], c.translation[2]);
        let lidar = read_sweep(&path, &r, &t).map_err(|e| EvalError::frame(&name, &path, e))?;
        let gt = rig
            .cameras
            .iter()
            .map(|cam| project_sweep(cam, &lidar))
            .collect();
        Ok(Frame {
            name,
            rig,
            images,
            gt,
            gt_range: false,
            dense_gt: false,
            lidar,
            timestamp_us: s.timestamp,
            ego_pose: None,
            scene: None,
        })
    }
}

/// Decodes a JPEG file into tightly packed RGB.
pub fn decode_jpeg(path: &Path) -> Result<(u32, u32, Vec<u8>), String> {
    let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
    crate::image::decode_jpeg_rgb(&bytes)
}

/// Reads a `.pcd.bin` sweep (5 × f32 per point, sensor frame) into the ego frame.
pub fn read_sweep(path: &Path, r: &Rotation3<f64>, t: &Vector3<f64>) -> Result<Vec<f32>, String> {
    let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
    if bytes.is_empty() || !bytes.len().is_multiple_of(20) {
        return Err(format!(
            "{} bytes is not a whole number of 5-float points",
            bytes.len()
        ));
    }
    let f: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    let mut out = Vec::with_capacity(f.len());
    for p in f.chunks_exact(5) {
        let e = r * Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) + t;
        out.extend_from_slice(&[e.x as f32, e.y as f32, e.z as f32, p[3], p[4]]);
    }
    Ok(out)
}

/// Ground truth of one camera from an ego-frame sweep: z-depth of the nearest point per
/// pixel (points round to the pixel whose centre is nearest), 0 elsewhere.
pub fn project_sweep(cam: &Camera, lidar: &[f32]) -> Vec<f32> {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut map = vec![0f32; w * h];
    for p in lidar.chunks_exact(super::prompt::STRIDE) {
        if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
            continue;
        }
        let q = cam.ego_to_cam(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
        if q.z <= 1e-3 {
            continue;
        }
        let Some((u, v)) = cam.project_cam(&q) else {
            continue;
        };
        if !cam.contains(u, v) {
            continue;
        }
        let k = (v.round() as usize).min(h - 1) * w + (u.round() as usize).min(w - 1);
        let z = q.z as f32;
        if map[k] == 0.0 || z < map[k] {
            map[k] = z;
        }
    }
    map
}
