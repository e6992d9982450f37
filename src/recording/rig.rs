//! The rig of a recording, from its first pass: the cameras' CameraInfo and the tf tree
//! (`/tf_static`, and `/tf` for links that are only published there) resolved to the
//! base frame. With a summary section the pass stops as soon as every chosen camera has
//! its calibration and a chain to the base frame; without one it reads the whole file
//! (the channel list comes from the messages), which also finds a truncated recording
//! before anything is inferred.

use std::collections::HashMap;
use std::io::BufReader;
use std::path::Path;

use nalgebra::Vector3;

use super::msgs::{decode_tf, CameraInfo};
use super::tf::TfTree;
use super::topics::{self, ChannelInfo, Selection, CAMERA_INFO, TF_MESSAGE};
use super::RecordingError;
use crate::calib::ros::{camera_from_info, CameraInfoFields, RosImages};
use crate::calib::Rig;

/// What the images of the recording are (ROS `image_raw` vs `image_rect`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ImagesRule {
    /// Per camera from its topic: `image_rect*` rectified, anything else raw.
    #[default]
    Auto,
    Raw,
    Rectified,
}

/// How a recording is read.
#[derive(Debug, Clone)]
pub struct RecordingOptions {
    pub base_frame: String,
    pub lidar_topic: Option<String>,
    /// Cameras by name or namespace; empty = every camera.
    pub cameras: Vec<String>,
    /// Images further than this from a sweep's stamp are not part of its frame.
    pub sync_ns: u64,
    /// Frames from this long after the first message on.
    pub start_ns: u64,
    /// Frames up to this long after `start_ns`.
    pub duration_ns: Option<u64>,
    pub images: ImagesRule,
    /// Also read `/<ns>/depth/ground_truth` (32FC1) beside each camera's image.
    pub ground_truth: bool,
}

impl Default for RecordingOptions {
    fn default() -> Self {
        RecordingOptions {
            base_frame: "base_link".into(),
            lidar_topic: None,
            cameras: Vec::new(),
            sync_ns: 60_000_000,
            start_ns: 0,
            duration_ns: None,
            images: ImagesRule::Auto,
            ground_truth: false,
        }
    }
}

/// The rig of a recording and what made it.
#[derive(Debug, Clone)]
pub struct RecordingRig {
    pub rig: Rig,
    pub selection: Selection,
    /// The CameraInfo each camera was built from, rig order.
    pub infos: Vec<CameraInfo>,
    /// Raw or rectified, per camera.
    pub images: Vec<RosImages>,
    /// The tree after the first pass (the stream keeps it up to date).
    pub tf: TfTree,
    pub channels: Vec<ChannelInfo>,
    /// log_time of the first message (the origin of `start_ns`).
    pub first_log_time: u64,
    /// The pass read the whole file (no summary to stop early with).
    pub full_scan: bool,
}

/// The container's own options: chunk CRCs checked before any message of a chunk is
/// given out, so a corrupt chunk yields nothing.
pub(crate) fn reader_options() -> mcap::sans_io::LinearReaderOptions {
    mcap::sans_io::LinearReaderOptions::default()
        .with_prevalidate_chunk_crcs(true)
        .with_validate_chunk_crcs(true)
        .with_record_length_limit(1 << 31)
}

pub(crate) fn container_error(path: &Path, e: mcap::McapError) -> RecordingError {
    RecordingError::Container {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

fn is_tf(topic: &str, schema: &str) -> bool {
    (topic == "/tf" || topic == "/tf_static") && schema == TF_MESSAGE
}

/// First pass: channels, CameraInfo and tf → the rig.
pub fn discover(path: &Path, opts: &RecordingOptions) -> Result<RecordingRig, RecordingError> {
    let summary = topics::summary_channels(path)?;
    let mut selection = match &summary {
        Some(ch) => Some(topics::select(
            ch,
            &opts.cameras,
            opts.lidar_topic.as_deref(),
        )?),
        None => None,
    };
    let file = std::fs::File::open(path).map_err(|e| RecordingError::io(path, e))?;
    let reader = mcap::io::MessageReader::new_with_options(BufReader::new(file), reader_options());
    let mut channels: Vec<ChannelInfo> = Vec::new();
    let mut counts: HashMap<u16, u64> = HashMap::new();
    let mut infos: HashMap<String, CameraInfo> = HashMap::new();
    let mut tf = TfTree::new();
    let mut first_log_time = None;
    let mut full_scan = true;
    for m in reader {
        let m = m.map_err(|e| container_error(path, e))?;
        first_log_time.get_or_insert(m.log_time);
        let ch = &m.channel;
        let schema = ch.schema.as_ref().map_or("", |s| s.name.as_str());
        let index = {
            let n = counts.entry(ch.id).or_insert(0);
            *n += 1;
            *n - 1
        };
        if !channels.iter().any(|c| c.id == ch.id) {
            channels.push(ChannelInfo {
                id: ch.id,
                topic: ch.topic.clone(),
                schema: schema.to_string(),
                encoding: ch.message_encoding.clone(),
                messages: None,
            });
        }
        let mut changed = false;
        if is_tf(&ch.topic, schema) {
            if ch.message_encoding != "cdr" {
                return Err(RecordingError::Topic {
                    topic: ch.topic.clone(),
                    reason: format!("message encoding {:?}, expected cdr", ch.message_encoding),
                });
            }
            let ts = decode_tf(&m.data).map_err(|e| RecordingError::Message {
                topic: ch.topic.clone(),
                index,
                reason: e.to_string(),
            })?;
            for t in &ts {
                tf.insert(t).map_err(|source| RecordingError::Tf {
                    topic: ch.topic.clone(),
                    index,
                    source,
                })?;
            }
            changed = true;
        } else if schema == CAMERA_INFO && !infos.contains_key(&ch.topic) {
            let info = CameraInfo::decode(&m.data).map_err(|e| RecordingError::Message {
                topic: ch.topic.clone(),
                index,
                reason: e.to_string(),
            })?;
            infos.insert(ch.topic.clone(), info);
            changed = true;
        }
        if changed {
            if let Some(sel) = &selection {
                if ready(sel, &infos, &tf, &opts.base_frame) {
                    full_scan = false;
                    break;
                }
            }
        }
    }
    let channels = match summary {
        Some(ch) => ch,
        None => channels,
    };
    let selection = match selection.take() {
        Some(s) => s,
        None => topics::select(&channels, &opts.cameras, opts.lidar_topic.as_deref())?,
    };
    let mut cameras = Vec::new();
    let mut used_infos = Vec::new();
    let mut images = Vec::new();
    for cam in &selection.cameras {
        let info = infos
            .get(&cam.info_topic)
            .ok_or_else(|| RecordingError::Rig {
                topic: cam.info_topic.clone(),
                reason: "no CameraInfo message in the recording".into(),
            })?
            .clone();
        let rig_err = |reason: String| RecordingError::Rig {
            topic: cam.info_topic.clone(),
            reason,
        };
        let binned = info.binning_x > 1 || info.binning_y > 1;
        let (rx, ry, rh, rw, _) = info.roi;
        let cropped = (rx, ry) != (0, 0)
            || !((rh == 0 && rw == 0) || (rh == info.height && rw == info.width));
        if binned || cropped {
            return Err(rig_err(format!(
                "binning {}x{} / ROI {:?}: nexo takes full-resolution, uncropped calibrations",
                info.binning_x, info.binning_y, info.roi
            )));
        }
        if info.header.frame_id.is_empty() {
            return Err(rig_err("CameraInfo has no header.frame_id".into()));
        }
        let pose = tf
            .resolve(&info.header.frame_id, &opts.base_frame)
            .map_err(|e| rig_err(e.to_string()))?;
        let rule = match opts.images {
            ImagesRule::Raw => RosImages::Raw,
            ImagesRule::Rectified => RosImages::Rectified,
            ImagesRule::Auto if cam.rectified_topic => RosImages::Rectified,
            ImagesRule::Auto => RosImages::Raw,
        };
        let t = pose.translation.vector;
        let camera = camera_from_info(
            &CameraInfoFields {
                name: &cam.name,
                width: info.width,
                height: info.height,
                k: Some(&info.k),
                p: Some(&info.p),
                r: Some(&info.r),
                distortion_model: &info.distortion_model,
                d: &info.d,
            },
            rule,
            Vector3::new(t.x, t.y, t.z),
            pose.rotation,
        )
        .map_err(|e| rig_err(e.to_string()))?;
        cameras.push(camera);
        used_infos.push(info);
        images.push(rule);
    }
    let rig = Rig::new(cameras).map_err(|e| RecordingError::Rig {
        topic: "(all cameras)".into(),
        reason: e.to_string(),
    })?;
    Ok(RecordingRig {
        rig,
        selection,
        infos: used_infos,
        images,
        tf,
        channels,
        first_log_time: first_log_time.unwrap_or(0),
        full_scan,
    })
}

/// Every chosen camera has a CameraInfo whose frame reaches the base frame.
fn ready(sel: &Selection, infos: &HashMap<String, CameraInfo>, tf: &TfTree, base: &str) -> bool {
    sel.cameras.iter().all(|c| {
        infos
            .get(&c.info_topic)
            .is_some_and(|i| tf.resolve(&i.header.frame_id, base).is_ok())
    })
}
