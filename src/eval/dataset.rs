//! Evaluation datasets: one [`Frame`] at a time from a `nexo synth` output folder (its rig
//! files, PNG images, rendered ground-truth depth and LiDAR sweep) or from a
//! nuScenes-format folder ([`super::nuscenes`], ground truth = projected LiDAR). The rig
//! comes from the dataset, per frame, so any camera count works.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::error::EvalError;
use super::nuscenes::NuScenes;
use crate::calib::{parse_rig_toml, Rig};
use crate::{image, npy};

/// One frame, every per-camera vector in rig order at the camera's native size.
#[derive(Debug, Clone)]
pub struct Frame {
    /// How errors and outputs name the frame (the synth frame folder, the nuScenes sample).
    pub name: String,
    pub rig: Rig,
    /// Tightly packed RGB u8.
    pub images: Vec<Vec<u8>>,
    /// Ground-truth depth (metres), 0 = none: each camera's own quantity (z; range along
    /// the ray for a fisheye), or range for every camera where [`Frame::gt_range`] says.
    pub gt: Vec<Vec<f32>>,
    /// The ground truth is range along the ray for every camera (`nexo synth
    /// --depth-range`, a training set), not each camera's own quantity.
    pub gt_range: bool,
    /// Rendered (every pixel) rather than projected LiDAR.
    pub dense_gt: bool,
    /// The sweep in the ego frame, [`super::prompt::STRIDE`] floats per point: x, y, z,
    /// intensity, ring.
    pub lidar: Vec<f32>,
    pub timestamp_us: u64,
    /// The ego pose (world → ego) where the dataset records one.
    pub ego_pose: Option<crate::runtime::EgoPose>,
    /// The scene (drive segment) the frame belongs to, where the dataset says.
    pub scene: Option<u64>,
}

/// An opened dataset: the list of frames; [`Dataset::load`] reads one.
pub enum Dataset {
    Synth(SynthDataset),
    NuScenes(NuScenes),
    Recording(Box<super::recording::RecordingDataset>),
}

impl Dataset {
    /// Recognizes the layout of `dir`: `manifest.json` (nexo synth), `samples/` plus a
    /// `v1.0-*` table folder (nuScenes), or a `.mcap` file or rosbag2 bag folder (a ROS 2
    /// recording).
    pub fn open(dir: &Path) -> Result<Dataset, EvalError> {
        let bag = dir.is_dir() && dir.join("metadata.yaml").is_file();
        if bag || (dir.is_file() && dir.extension().is_some_and(|e| e == "mcap")) {
            let file =
                crate::recording::recording_file(dir).map_err(|e| EvalError::dataset(dir, e))?;
            let rec = super::recording::RecordingDataset::open(&file)?;
            return Ok(Dataset::Recording(Box::new(rec)));
        }
        if !dir.is_dir() {
            return Err(EvalError::dataset(dir, "no such folder"));
        }
        if dir.join("manifest.json").is_file() {
            return Ok(Dataset::Synth(SynthDataset::open(dir)?));
        }
        if dir.join("samples").is_dir() {
            return Ok(Dataset::NuScenes(NuScenes::open(dir)?));
        }
        Err(EvalError::dataset(
            dir,
            "neither a nexo synth dataset (manifest.json) nor a nuScenes-format folder \
             (samples/, v1.0-*/)",
        ))
    }

    /// `nexo-synth` or `nuscenes`.
    pub fn format(&self) -> &'static str {
        match self {
            Dataset::Synth(_) => "nexo-synth",
            Dataset::NuScenes(_) => "nuscenes",
            Dataset::Recording(_) => "ros2-mcap",
        }
    }

    pub fn len(&self) -> usize {
        match self {
            Dataset::Synth(d) => d.frames.len(),
            Dataset::NuScenes(d) => d.len(),
            Dataset::Recording(d) => d.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The ground truth is range along the ray for every camera ([`Frame::gt_range`]).
    pub fn gt_range(&self) -> bool {
        matches!(self, Dataset::Synth(d) if d.gt_range)
    }

    /// The name of frame `i` (also for frames that fail to load).
    pub fn frame_name(&self, i: usize) -> String {
        match self {
            Dataset::Synth(d) => d.frames[i].dir.clone(),
            Dataset::NuScenes(d) => d.frame_name(i),
            Dataset::Recording(d) => d.frame_name(i),
        }
    }

    pub fn load(&self, i: usize) -> Result<Frame, EvalError> {
        match self {
            Dataset::Synth(d) => d.load(i),
            Dataset::NuScenes(d) => d.load(i),
            Dataset::Recording(d) => d.load(i),
        }
    }
}

#[derive(Deserialize)]
struct Manifest {
    format: String,
    #[serde(default)]
    frame_list: Vec<ManifestFrame>,
    /// `camera` (each camera's own quantity) or `range`; datasets before lens support
    /// have none and are `camera`.
    #[serde(default)]
    depth_quantity: Option<String>,
    /// Anchors per camera of the frames' `anchors.npy` (written only for rigs whose
    /// cameras share one size).
    #[serde(default)]
    anchors: Option<usize>,
}

#[derive(Deserialize, Clone)]
struct ManifestFrame {
    dir: String,
    #[serde(default)]
    timestamp_us: u64,
    #[serde(default)]
    cameras: Vec<String>,
    /// Row-major world → ego (datasets written before ego poses have none).
    #[serde(default)]
    world_to_ego: Option<[[f64; 4]; 4]>,
    #[serde(default)]
    scene: Option<u64>,
}

/// A `nexo synth` output folder (layout in `crate::synth::dataset`).
pub struct SynthDataset {
    root: PathBuf,
    frames: Vec<ManifestFrame>,
    gt_range: bool,
    anchors: Option<usize>,
}

impl SynthDataset {
    pub fn open(root: &Path) -> Result<SynthDataset, EvalError> {
        let p = root.join("manifest.json");
        let text = std::fs::read_to_string(&p).map_err(|e| EvalError::dataset(&p, e))?;
        let m: Manifest = serde_json::from_str(&text).map_err(|e| EvalError::dataset(&p, e))?;
        if !m.format.starts_with("nexo-synth/") {
            return Err(EvalError::dataset(
                &p,
                format!("format {:?} is not nexo-synth/1", m.format),
            ));
        }
        let gt_range = match m.depth_quantity.as_deref() {
            None | Some("camera") => false,
            Some("range") => true,
            Some(other) => {
                return Err(EvalError::dataset(
                    &p,
                    format!("depth_quantity {other:?}: expected \"camera\" or \"range\""),
                ))
            }
        };
        Ok(SynthDataset {
            root: root.to_path_buf(),
            frames: m.frame_list,
            gt_range,
            anchors: m.anchors,
        })
    }

    /// The manifest's anchors per camera.
    pub fn anchor_count(&self) -> Option<usize> {
        self.anchors
    }

    pub fn load(&self, i: usize) -> Result<Frame, EvalError> {
        let rec = &self.frames[i];
        let name = rec.dir.clone();
        let dir = self.root.join(&rec.dir);
        let err = |p: &Path, e: &dyn std::fmt::Display| EvalError::frame(&name, p, e);
        // Frames rendered with --jitter carry their own rig; others share the base rig.
        let mut rig_path = dir.join("rig.toml");
        if !rig_path.is_file() {
            rig_path = self.root.join("rig.toml");
        }
        let text = std::fs::read_to_string(&rig_path).map_err(|e| err(&rig_path, &e))?;
        let rig = parse_rig_toml(&text).map_err(|e| err(&rig_path, &e))?;
        let names: Vec<&str> = rig.cameras.iter().map(|c| c.name.as_str()).collect();
        if !rec.cameras.is_empty() && rec.cameras != names {
            return Err(err(
                &rig_path,
                &format!(
                    "rig cameras {names:?} differ from the manifest's {:?}",
                    rec.cameras
                ),
            ));
        }
        let mut images = Vec::with_capacity(rig.len());
        let mut gt = Vec::with_capacity(rig.len());
        for cam in &rig.cameras {
            let p = dir.join(format!("{}.png", cam.name));
            let (w, h, rgb) = image::read_png_rgb(&p).map_err(|e| err(&p, &e))?;
            if (w, h) != (cam.width, cam.height) {
                return Err(err(
                    &p,
                    &format!(
                        "image is {w}x{h}, the rig says {}x{}",
                        cam.width, cam.height
                    ),
                ));
            }
            images.push(rgb);
            let p = dir.join(format!("{}.depth.npy", cam.name));
            let (shape, d) = npy::load::<f32>(&p).map_err(|e| err(&p, &e))?;
            if shape != [cam.height as usize, cam.width as usize] {
                return Err(err(
                    &p,
                    &format!(
                        "depth shape {shape:?}, expected [{}, {}]",
                        cam.height, cam.width
                    ),
                ));
            }
            gt.push(d);
        }
        let p = dir.join("lidar.npy");
        let (shape, pts) = npy::load::<f32>(&p).map_err(|e| err(&p, &e))?;
        let lidar = match shape.as_slice() {
            [_, 5] => pts,
            [n, c] if *c >= 3 => pts
                .chunks_exact(*c)
                .take(*n)
                // No ring column: NaN, and beam subsets bin such points by elevation.
                .flat_map(|q| [q[0], q[1], q[2], q.get(3).copied().unwrap_or(0.0), f32::NAN])
                .collect(),
            _ => {
                return Err(err(
                    &p,
                    &format!("shape {shape:?}, expected [P, 5] (x, y, z, intensity, ring)"),
                ))
            }
        };
        Ok(Frame {
            name,
            rig,
            images,
            gt,
            gt_range: self.gt_range,
            dense_gt: true,
            lidar,
            timestamp_us: rec.timestamp_us,
            ego_pose: rec
                .world_to_ego
                .as_ref()
                .map(crate::runtime::EgoPose::from_matrix),
            scene: rec.scene,
        })
    }
}
