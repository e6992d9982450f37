//! Which topics of a recording make the rig: the channel list (from the summary section
//! when the file has one, read from the end of the file without touching the data), and
//! the choice of camera namespaces, their CameraInfo topics and the LiDAR topic.
//!
//! A camera is a namespace with an image topic: `/<ns>/image_raw` (`sensor_msgs/Image`),
//! `/<ns>/image_raw/compressed` (`sensor_msgs/CompressedImage`), or any other image topic
//! whose parent is the namespace; `/<ns>/camera_info` is its calibration. Topics under a
//! `depth` segment are depth outputs (nexo's own among them), never cameras.

use std::collections::BTreeMap;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use super::sensors::ImageKind;
use super::RecordingError;

pub const IMAGE: &str = "sensor_msgs/msg/Image";
pub const COMPRESSED_IMAGE: &str = "sensor_msgs/msg/CompressedImage";
pub const CAMERA_INFO: &str = "sensor_msgs/msg/CameraInfo";
pub const POINT_CLOUD2: &str = "sensor_msgs/msg/PointCloud2";
pub const TF_MESSAGE: &str = "tf2_msgs/msg/TFMessage";

/// One channel: its topic, schema name and message encoding.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    pub id: u16,
    pub topic: String,
    pub schema: String,
    pub encoding: String,
    /// Messages on it, from the summary's statistics (when present).
    pub messages: Option<u64>,
}

/// The channels of the summary section, or `None` when the file has no summary (a
/// recording cut short, or written without one).
pub fn summary_channels(path: &Path) -> Result<Option<Vec<ChannelInfo>>, RecordingError> {
    const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
    let mut f = std::fs::File::open(path).map_err(|e| RecordingError::io(path, e))?;
    let len = f
        .seek(SeekFrom::End(0))
        .map_err(|e| RecordingError::io(path, e))?;
    // Footer record: opcode 0x02, length 20, summary_start, summary_offset_start, crc.
    const TAIL: u64 = 1 + 8 + 20 + 8;
    if len < TAIL + 8 {
        return Ok(None);
    }
    let mut tail = [0u8; TAIL as usize];
    f.seek(SeekFrom::Start(len - TAIL))
        .and_then(|_| f.read_exact(&mut tail))
        .map_err(|e| RecordingError::io(path, e))?;
    if &tail[29..] != MAGIC || tail[0] != 0x02 {
        return Ok(None);
    }
    let u64_at = |o: usize| u64::from_le_bytes(tail[o..o + 8].try_into().expect("8 bytes"));
    let (summary_start, offsets_start) = (u64_at(9), u64_at(17));
    let footer_start = len - TAIL;
    let end = if offsets_start != 0 {
        offsets_start
    } else {
        footer_start
    };
    if summary_start == 0 || summary_start >= end || end > footer_start {
        return Ok(None);
    }
    let mut summary = vec![0u8; (end - summary_start) as usize];
    f.seek(SeekFrom::Start(summary_start))
        .and_then(|_| f.read_exact(&mut summary))
        .map_err(|e| RecordingError::io(path, e))?;
    let mut schemas: BTreeMap<u16, String> = BTreeMap::new();
    let mut channels = Vec::new();
    let mut counts: BTreeMap<u16, u64> = BTreeMap::new();
    let mut at = 0usize;
    while at + 9 <= summary.len() {
        let op = summary[at];
        let n = u64::from_le_bytes(summary[at + 1..at + 9].try_into().expect("8 bytes")) as usize;
        let body = summary
            .get(at + 9..(at + 9).saturating_add(n))
            .ok_or_else(|| RecordingError::Container {
                path: path.display().to_string(),
                reason: "summary section ends inside a record".into(),
            })?;
        at += 9 + n;
        // A record of the summary that does not parse only costs the shortcut: the data
        // section is read in full instead.
        let Ok(rec) = mcap::parse_record(op, body) else {
            return Ok(None);
        };
        match rec {
            mcap::records::Record::Schema { header, .. } => {
                schemas.insert(header.id, header.name);
            }
            mcap::records::Record::Channel(c) => {
                channels.push((c.id, c.topic, c.schema_id, c.message_encoding))
            }
            mcap::records::Record::Statistics(s) => counts = s.channel_message_counts,
            _ => {}
        }
    }
    if channels.is_empty() {
        return Ok(None);
    }
    Ok(Some(
        channels
            .into_iter()
            .map(|(id, topic, schema_id, encoding)| ChannelInfo {
                id,
                topic,
                schema: schemas.get(&schema_id).cloned().unwrap_or_default(),
                encoding,
                messages: counts.get(&id).copied(),
            })
            .collect(),
    ))
}

/// One camera of the recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraTopics {
    /// `/<ns>`: the output topics go under it.
    pub namespace: String,
    /// The rig's camera name: the namespace without its leading slash, `/` → `_`.
    pub name: String,
    pub image_topic: String,
    pub kind: ImageKind,
    pub info_topic: String,
    /// The image topic says its images are rectified (`image_rect*`).
    pub rectified_topic: bool,
}

/// The topics of a rig.
#[derive(Debug, Clone)]
pub struct Selection {
    pub cameras: Vec<CameraTopics>,
    pub lidar_topic: String,
    /// Messages on the LiDAR topic, when the summary says.
    pub lidar_messages: Option<u64>,
}

fn is_depth_output(topic: &str) -> bool {
    topic.split('/').any(|s| s == "depth")
}

/// The camera of an image topic: (namespace, rectified).
fn camera_of(topic: &str, kind: ImageKind) -> Option<(String, bool)> {
    let t = match kind {
        ImageKind::Compressed => topic.strip_suffix("/compressed").unwrap_or(topic),
        ImageKind::Raw => topic,
    };
    let (ns, leaf) = t.rsplit_once('/')?;
    if ns.is_empty() {
        return None;
    }
    Some((ns.to_string(), leaf.starts_with("image_rect")))
}

/// Chooses cameras (all, or those `wanted` by name or namespace) and the LiDAR topic.
pub fn select(
    channels: &[ChannelInfo],
    wanted: &[String],
    lidar_topic: Option<&str>,
) -> Result<Selection, RecordingError> {
    let mut cams: Vec<CameraTopics> = Vec::new();
    for c in channels {
        let kind = match c.schema.as_str() {
            IMAGE => ImageKind::Raw,
            COMPRESSED_IMAGE => ImageKind::Compressed,
            _ => continue,
        };
        if is_depth_output(&c.topic) {
            continue;
        }
        let Some((ns, rectified_topic)) = camera_of(&c.topic, kind) else {
            continue;
        };
        // One image topic per camera: raw pixels over compressed ones, then the first.
        if let Some(prev) = cams.iter_mut().find(|p| p.namespace == ns) {
            if prev.kind == ImageKind::Compressed && kind == ImageKind::Raw {
                prev.image_topic = c.topic.clone();
                prev.kind = kind;
                prev.rectified_topic = rectified_topic;
            }
            continue;
        }
        let name = ns.trim_start_matches('/').replace('/', "_");
        cams.push(CameraTopics {
            info_topic: format!("{ns}/camera_info"),
            namespace: ns,
            name,
            image_topic: c.topic.clone(),
            kind,
            rectified_topic,
        });
    }
    if !wanted.is_empty() {
        let mut chosen = Vec::new();
        for w in wanted {
            let w = w.trim();
            let found = cams.iter().find(|c| {
                c.namespace == w || c.name == w || c.namespace.trim_start_matches('/') == w
            });
            match found {
                Some(c) if !chosen.contains(c) => chosen.push(c.clone()),
                Some(_) => {
                    return Err(RecordingError::Selection(format!(
                        "--cameras names {w:?} twice"
                    )))
                }
                None => {
                    return Err(RecordingError::Selection(format!(
                        "--cameras {w:?}: no image topic under that namespace; the recording's cameras: {}",
                        cams.iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(", ")
                    )))
                }
            }
        }
        cams = chosen;
    }
    if cams.is_empty() {
        return Err(RecordingError::Selection(
            "the recording has no sensor_msgs/msg/Image or CompressedImage topic".into(),
        ));
    }
    if cams.len() > crate::calib::MAX_CAMERAS {
        return Err(RecordingError::Selection(format!(
            "{} cameras, nexo takes at most {}: choose with --cameras",
            cams.len(),
            crate::calib::MAX_CAMERAS
        )));
    }
    for cam in &cams {
        match channels.iter().find(|c| c.topic == cam.info_topic) {
            Some(c) if c.schema == CAMERA_INFO => {}
            Some(c) => {
                return Err(RecordingError::Topic {
                    topic: c.topic.clone(),
                    reason: format!("schema {:?}, expected {CAMERA_INFO}", c.schema),
                })
            }
            None => {
                return Err(RecordingError::Selection(format!(
                    "camera {} ({}) has no {} topic: nexo needs its calibration",
                    cam.name, cam.image_topic, cam.info_topic
                )))
            }
        }
    }
    let clouds: Vec<&ChannelInfo> = channels
        .iter()
        .filter(|c| c.schema == POINT_CLOUD2)
        .collect();
    let lidar = match lidar_topic {
        Some(t) => {
            let c = channels.iter().find(|c| c.topic == t).ok_or_else(|| {
                RecordingError::Selection(format!("--lidar-topic {t}: no such topic"))
            })?;
            if c.schema != POINT_CLOUD2 {
                return Err(RecordingError::Topic {
                    topic: t.into(),
                    reason: format!("schema {:?}, expected {POINT_CLOUD2}", c.schema),
                });
            }
            c
        }
        None => match clouds.as_slice() {
            [one] => one,
            [] => {
                return Err(RecordingError::Selection(
                    "the recording has no sensor_msgs/msg/PointCloud2 topic: frames are \
                     grouped around LiDAR sweeps"
                        .into(),
                ))
            }
            many => {
                return Err(RecordingError::Selection(format!(
                    "several PointCloud2 topics ({}): choose one with --lidar-topic",
                    many.iter()
                        .map(|c| c.topic.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                )))
            }
        },
    };
    // Every topic nexo decodes must be CDR.
    let used = cams
        .iter()
        .flat_map(|c| [c.image_topic.as_str(), c.info_topic.as_str()])
        .chain([lidar.topic.as_str()]);
    for t in used {
        if let Some(c) = channels.iter().find(|c| c.topic == t) {
            if c.encoding != "cdr" {
                return Err(RecordingError::Topic {
                    topic: t.into(),
                    reason: format!(
                        "message encoding {:?}: nexo reads ROS 2 CDR (`cdr`) messages",
                        c.encoding
                    ),
                });
            }
        }
    }
    Ok(Selection {
        cameras: cams,
        lidar_topic: lidar.topic.clone(),
        lidar_messages: lidar.messages,
    })
}
