//! The second pass: the recording streamed in file order (one chunk in memory at a time,
//! plus a few images per camera waiting for their sweep), grouped into frames.
//!
//! Each LiDAR sweep makes a frame; each camera contributes the image whose header stamp
//! is nearest the sweep's, within the sync window. Cameras of a rig fire at different
//! times, so the offsets are reported. A sweep is complete when every camera has an image
//! stamped past the window, or when the recording has moved on (log time) by twice the
//! window plus a margin: a camera with nothing in the window is missing from that frame.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::io::BufReader;
use std::path::{Path, PathBuf};

use nalgebra::Isometry3;

use super::msgs::{decode_image_f32, decode_tf, peek_stamp, CameraInfo, Header};
use super::rig::{container_error, reader_options, RecordingOptions, RecordingRig};
use super::sensors::{decode_image, decode_points, to_base};
use super::tf::TfTree;
use super::topics::TF_MESSAGE;
use super::RecordingError;

/// Images (and ground-truth images) kept per camera while their sweep is awaited.
const QUEUE: usize = 32;
/// How far past a sweep's window the recording must move before the sweep is complete.
const MARGIN_NS: u64 = 100_000_000;
/// Reasons kept verbatim for the summary.
const KEEP_ERRORS: usize = 8;

/// One camera's image in a frame.
#[derive(Debug, Clone)]
pub struct Shot {
    pub header: Header,
    pub log_time: u64,
    /// Index of the message on its topic.
    pub index: u64,
    /// Image stamp − sweep stamp.
    pub offset_ns: i64,
    /// Tightly packed RGB at the camera's size.
    pub rgb: Vec<u8>,
    /// `/<ns>/depth/ground_truth` at the image's stamp, when asked for and present.
    pub ground_truth: Option<Vec<f32>>,
}

/// One frame: a sweep and the cameras' images around it.
#[derive(Debug, Clone)]
pub struct RecordedFrame {
    /// Index of the sweep on the LiDAR topic.
    pub index: u64,
    pub stamp_ns: u64,
    pub log_time: u64,
    /// Ego-frame points, stride [`super::sensors::POINT_STRIDE`].
    pub lidar: Vec<f32>,
    /// Rig order; `None` = missing this frame.
    pub cameras: Vec<Option<Shot>>,
}

/// What the stream saw.
#[derive(Debug, Clone, Default)]
pub struct StreamStats {
    pub messages: u64,
    pub sweeps: u64,
    pub frames: u64,
    /// Frames not given out, by reason.
    pub skipped_frames: BTreeMap<String, u64>,
    /// Per camera (rig order): frames it was missing from.
    pub camera_missing: Vec<u64>,
    /// Images dropped, by reason (undecodable, no sweep near them).
    pub images_dropped: BTreeMap<String, u64>,
    /// The first reasons, verbatim (topic and message index).
    pub errors: Vec<String>,
}

impl StreamStats {
    fn note(&mut self, what: String) {
        if self.errors.len() < KEEP_ERRORS {
            self.errors.push(what);
        }
    }
}

struct Pending {
    stamp: u64,
    log_time: u64,
    index: u64,
    data: Vec<u8>,
}

#[derive(Clone, Copy)]
enum Role {
    Sweep,
    Camera(usize),
    Info(usize),
    GroundTruth(usize),
    Tf,
    Other,
}

/// Frames out of a recording, in order.
pub struct FrameStream {
    path: PathBuf,
    reader: mcap::io::MessageReader<BufReader<std::fs::File>>,
    rig: RecordingRig,
    roles: HashMap<u16, (Role, String)>,
    counts: HashMap<u16, u64>,
    tf: TfTree,
    lidar_pose: Option<(String, Isometry3<f64>)>,
    images: Vec<VecDeque<Pending>>,
    truth: Vec<VecDeque<Pending>>,
    sweeps: VecDeque<Pending>,
    sync: u64,
    window: (u64, u64),
    last_log_time: u64,
    eof: bool,
    stats: StreamStats,
    gt_topics: Vec<String>,
    base_frame: String,
}

impl FrameStream {
    pub fn open(
        path: &Path,
        rig: RecordingRig,
        opts: &RecordingOptions,
    ) -> Result<FrameStream, RecordingError> {
        let file = std::fs::File::open(path).map_err(|e| RecordingError::io(path, e))?;
        let reader =
            mcap::io::MessageReader::new_with_options(BufReader::new(file), reader_options());
        let v = rig.rig.len();
        let start = rig.first_log_time.saturating_add(opts.start_ns);
        let end = opts
            .duration_ns
            .map_or(u64::MAX, |d| start.saturating_add(d));
        let gt_topics = if opts.ground_truth {
            rig.selection
                .cameras
                .iter()
                .map(|c| format!("{}/depth/ground_truth", c.namespace))
                .collect()
        } else {
            Vec::new()
        };
        Ok(FrameStream {
            path: path.to_path_buf(),
            reader,
            tf: rig.tf.clone(),
            rig,
            roles: HashMap::new(),
            counts: HashMap::new(),
            lidar_pose: None,
            images: (0..v).map(|_| VecDeque::new()).collect(),
            truth: (0..v).map(|_| VecDeque::new()).collect(),
            sweeps: VecDeque::new(),
            sync: opts.sync_ns,
            window: (start, end),
            last_log_time: 0,
            eof: false,
            stats: StreamStats {
                camera_missing: vec![0; v],
                ..Default::default()
            },
            gt_topics,
            base_frame: opts.base_frame.clone(),
        })
    }

    pub fn rig(&self) -> &RecordingRig {
        &self.rig
    }

    pub fn stats(&self) -> &StreamStats {
        &self.stats
    }

    fn role(&mut self, ch: &mcap::Channel<'_>) -> (Role, String) {
        if let Some(r) = self.roles.get(&ch.id) {
            return r.clone();
        }
        let schema = ch.schema.as_ref().map_or("", |s| s.name.as_str());
        let sel = &self.rig.selection;
        let role = if ch.topic == sel.lidar_topic {
            Role::Sweep
        } else if let Some(i) = sel.cameras.iter().position(|c| c.image_topic == ch.topic) {
            Role::Camera(i)
        } else if let Some(i) = sel.cameras.iter().position(|c| c.info_topic == ch.topic) {
            Role::Info(i)
        } else if let Some(i) = self.gt_topics.iter().position(|t| *t == ch.topic) {
            Role::GroundTruth(i)
        } else if (ch.topic == "/tf" || ch.topic == "/tf_static") && schema == TF_MESSAGE {
            Role::Tf
        } else {
            Role::Other
        };
        self.roles.insert(ch.id, (role, ch.topic.clone()));
        (role, ch.topic.clone())
    }

    fn drop_image(&mut self, reason: &str, detail: String) {
        *self.stats.images_dropped.entry(reason.into()).or_insert(0) += 1;
        self.stats.note(detail);
    }

    /// Reads one message; false at the end of the recording (or of the window).
    fn pump(
        &mut self,
        on_message: &mut dyn FnMut(&mcap::Message<'static>) -> Result<(), RecordingError>,
    ) -> Result<bool, RecordingError> {
        let Some(m) = self.reader.next() else {
            return Ok(false);
        };
        let m = m.map_err(|e| container_error(&self.path, e))?;
        self.stats.messages += 1;
        self.last_log_time = self.last_log_time.max(m.log_time);
        let (role, topic) = self.role(&m.channel);
        let index = {
            let n = self.counts.entry(m.channel.id).or_insert(0);
            *n += 1;
            *n - 1
        };
        let (start, end) = self.window;
        if m.log_time > end.saturating_add(2 * self.sync + MARGIN_NS) {
            return Ok(false);
        }
        let inside = m.log_time >= start && m.log_time <= end;
        if inside {
            on_message(&m)?;
        }
        match role {
            Role::Tf => {
                let ts = decode_tf(&m.data).map_err(|e| RecordingError::Message {
                    topic: topic.clone(),
                    index,
                    reason: e.to_string(),
                })?;
                for t in &ts {
                    self.tf.insert(t).map_err(|source| RecordingError::Tf {
                        topic: topic.clone(),
                        index,
                        source,
                    })?;
                }
                self.lidar_pose = None;
            }
            Role::Info(c) => {
                // One rig per run: a calibration that changes mid-drive is not silently
                // ignored (split the drive with --start / --duration instead).
                let info = CameraInfo::decode(&m.data).map_err(|e| RecordingError::Message {
                    topic: topic.clone(),
                    index,
                    reason: e.to_string(),
                })?;
                let first = &self.rig.infos[c];
                let same = (info.width, info.height) == (first.width, first.height)
                    && info.distortion_model == first.distortion_model
                    && info.d == first.d
                    && info.k == first.k
                    && info.r == first.r
                    && info.p == first.p;
                if !same {
                    return Err(RecordingError::Message {
                        topic,
                        index,
                        reason: "the calibration differs from the camera's first CameraInfo: \
                                 nexo runs one rig per recording; split the drive with \
                                 --start / --duration"
                            .into(),
                    });
                }
            }
            Role::Sweep if inside => match peek_stamp(&m.data) {
                Ok(stamp) => {
                    self.stats.sweeps += 1;
                    self.sweeps.push_back(Pending {
                        stamp,
                        log_time: m.log_time,
                        index,
                        data: m.data.into_owned(),
                    });
                }
                Err(e) => {
                    *self
                        .stats
                        .skipped_frames
                        .entry("undecodable sweep".into())
                        .or_insert(0) += 1;
                    self.stats.note(format!("{topic} message #{index}: {e}"));
                }
            },
            Role::Camera(c) | Role::GroundTruth(c) => match peek_stamp(&m.data) {
                Ok(stamp) => {
                    let q = match role {
                        Role::Camera(_) => &mut self.images[c],
                        _ => &mut self.truth[c],
                    };
                    q.push_back(Pending {
                        stamp,
                        log_time: m.log_time,
                        index,
                        data: m.data.into_owned(),
                    });
                    if q.len() > QUEUE {
                        q.pop_front();
                        if matches!(role, Role::Camera(_)) {
                            *self
                                .stats
                                .images_dropped
                                .entry("no sweep near it".into())
                                .or_insert(0) += 1;
                        }
                    }
                }
                Err(e) => self.drop_image("undecodable", format!("{topic} message #{index}: {e}")),
            },
            _ => {}
        }
        Ok(true)
    }

    fn sweep_complete(&self) -> bool {
        let Some(s) = self.sweeps.front() else {
            return false;
        };
        if self.eof || self.last_log_time > s.log_time + 2 * self.sync + MARGIN_NS {
            return true;
        }
        let edge = s.stamp + self.sync;
        self.images.iter().all(|q| q.iter().any(|p| p.stamp > edge))
    }

    fn lidar_pose(&mut self, frame: &str, index: u64) -> Result<Isometry3<f64>, RecordingError> {
        if let Some((f, p)) = &self.lidar_pose {
            if f == frame {
                return Ok(*p);
            }
        }
        let pose =
            self.tf
                .resolve(frame, &self.base_frame)
                .map_err(|source| RecordingError::Tf {
                    topic: self.rig.selection.lidar_topic.clone(),
                    index,
                    source,
                })?;
        self.lidar_pose = Some((frame.to_string(), pose));
        Ok(pose)
    }

    fn assemble(&mut self) -> Result<Option<RecordedFrame>, RecordingError> {
        let s = self.sweeps.pop_front().expect("a complete sweep");
        let lidar_topic = self.rig.selection.lidar_topic.clone();
        // Decoded once in the sensor frame, then moved by the pose tf gives its frame.
        let mut lidar = Vec::new();
        let header = match decode_points(&s.data, &mut lidar) {
            Ok((header, _)) => header,
            Err(e) => {
                return self.skip_frame(
                    "undecodable sweep",
                    format!("{lidar_topic} message #{}: {e}", s.index),
                )
            }
        };
        let pose = self.lidar_pose(&header.frame_id, s.index)?;
        to_base(&mut lidar, &pose);
        let mut cameras = Vec::with_capacity(self.images.len());
        for c in 0..self.images.len() {
            // Nearest image within the window; older ones can serve no later sweep.
            let lo = s.stamp.saturating_sub(self.sync);
            let best = self.images[c]
                .iter()
                .enumerate()
                .filter(|(_, p)| p.stamp.abs_diff(s.stamp) <= self.sync)
                .min_by_key(|(_, p)| p.stamp.abs_diff(s.stamp))
                .map(|(i, _)| i);
            let shot = match best {
                Some(i) => {
                    let p = self.images[c].remove(i).expect("index from the queue");
                    let cam = &self.rig.selection.cameras[c];
                    let (w, h) = (
                        self.rig.rig.cameras[c].width,
                        self.rig.rig.cameras[c].height,
                    );
                    let mut rgb = Vec::new();
                    match decode_image(cam.kind, &p.data, &mut rgb) {
                        Ok((header, iw, ih)) if (iw, ih) == (w, h) => {
                            let ground_truth = self.take_truth(c, p.stamp, w, h);
                            Some(Shot {
                                header,
                                log_time: p.log_time,
                                index: p.index,
                                offset_ns: p.stamp as i64 - s.stamp as i64,
                                rgb,
                                ground_truth,
                            })
                        }
                        Ok((_, iw, ih)) => {
                            self.drop_image(
                                "size differs from CameraInfo",
                                format!(
                                    "{} message #{}: image is {iw}x{ih}, its CameraInfo says {w}x{h}",
                                    cam.image_topic, p.index
                                ),
                            );
                            None
                        }
                        Err(e) => {
                            self.drop_image(
                                "undecodable",
                                format!("{} message #{}: {e}", cam.image_topic, p.index),
                            );
                            None
                        }
                    }
                }
                None => None,
            };
            self.images[c].retain(|p| p.stamp >= lo);
            self.truth[c].retain(|p| p.stamp >= lo);
            if shot.is_none() {
                self.stats.camera_missing[c] += 1;
            }
            cameras.push(shot);
        }
        if cameras.iter().all(Option::is_none) {
            return self.skip_frame(
                "no camera image within the sync window",
                format!(
                    "{lidar_topic} message #{}: no camera image within {} ms of its stamp",
                    s.index,
                    self.sync / 1_000_000
                ),
            );
        }
        self.stats.frames += 1;
        Ok(Some(RecordedFrame {
            index: s.index,
            stamp_ns: s.stamp,
            log_time: s.log_time,
            lidar,
            cameras,
        }))
    }

    fn take_truth(&mut self, c: usize, stamp: u64, w: u32, h: u32) -> Option<Vec<f32>> {
        let i = self.truth[c].iter().position(|p| p.stamp == stamp)?;
        let p = self.truth[c].remove(i)?;
        match decode_image_f32(&p.data) {
            Ok((_, gw, gh, d)) if (gw, gh) == (w, h) => Some(d),
            Ok((_, gw, gh, _)) => {
                self.stats.note(format!(
                    "{} message #{}: ground truth is {gw}x{gh}, the camera {w}x{h}",
                    self.gt_topics[c], p.index
                ));
                None
            }
            Err(e) => {
                self.stats
                    .note(format!("{} message #{}: {e}", self.gt_topics[c], p.index));
                None
            }
        }
    }

    fn skip_frame(
        &mut self,
        reason: &str,
        detail: String,
    ) -> Result<Option<RecordedFrame>, RecordingError> {
        *self.stats.skipped_frames.entry(reason.into()).or_insert(0) += 1;
        self.stats.note(detail);
        Ok(None)
    }

    /// The next frame, `None` at the end. `on_message` sees every message of the window,
    /// in file order, as it is read (to copy it to an output recording).
    pub fn next_frame(
        &mut self,
        on_message: &mut dyn FnMut(&mcap::Message<'static>) -> Result<(), RecordingError>,
    ) -> Result<Option<RecordedFrame>, RecordingError> {
        loop {
            while self.sweep_complete() {
                if let Some(f) = self.assemble()? {
                    return Ok(Some(f));
                }
            }
            if self.eof {
                return Ok(None);
            }
            if !self.pump(on_message)? {
                self.eof = true;
            }
        }
    }
}
