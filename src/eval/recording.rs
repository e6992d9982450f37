//! A ROS 2 recording as an evaluation dataset: frames grouped around LiDAR sweeps exactly
//! as `nexo infer --mcap` groups them, ground truth from `/<ns>/depth/ground_truth`
//! (32FC1, REP 118: NaN = none) at each image's stamp. The recording is streamed, so
//! frames load in order only — which is how the evaluation loop reads them.

use std::cell::RefCell;
use std::path::{Path, PathBuf};

use super::dataset::Frame;
use super::error::EvalError;
use crate::recording::{discover, FrameStream, RecordingOptions};

pub struct RecordingDataset {
    path: PathBuf,
    sweeps: usize,
    stream: RefCell<(usize, FrameStream)>,
}

impl RecordingDataset {
    pub fn open(path: &Path) -> Result<RecordingDataset, EvalError> {
        let opts = RecordingOptions {
            ground_truth: true,
            ..Default::default()
        };
        let found = discover(path, &opts).map_err(|e| EvalError::dataset(path, e))?;
        let sweeps = match found.selection.lidar_messages {
            Some(n) => n as usize,
            None => return Err(EvalError::dataset(
                path,
                "the recording has no summary (message counts): re-index it with `mcap recover`",
            )),
        };
        let stream =
            FrameStream::open(path, found, &opts).map_err(|e| EvalError::dataset(path, e))?;
        Ok(RecordingDataset {
            path: path.to_path_buf(),
            sweeps,
            stream: RefCell::new((0, stream)),
        })
    }

    /// Sweeps on the LiDAR topic: the frames there can be at most.
    pub fn len(&self) -> usize {
        self.sweeps
    }

    pub fn is_empty(&self) -> bool {
        self.sweeps == 0
    }

    pub fn frame_name(&self, i: usize) -> String {
        format!("frame {i}")
    }

    pub fn load(&self, i: usize) -> Result<Frame, EvalError> {
        let name = self.frame_name(i);
        let fail = |reason: String| EvalError::frame(&name, &self.path, reason);
        let mut guard = self.stream.borrow_mut();
        let (next, stream) = &mut *guard;
        if i != *next {
            return Err(fail(format!(
                "a recording is read in order: frame {i} asked for after frame {}",
                *next as i64 - 1
            )));
        }
        *next += 1;
        let frame = stream
            .next_frame(&mut |_| Ok(()))
            .map_err(|e| EvalError::dataset(&self.path, e))?
            .ok_or_else(|| {
                fail(format!(
                    "no frame left (sweeps skipped: {:?})",
                    stream.stats().skipped_frames
                ))
            })?;
        let rig = stream.rig().rig.clone();
        let mut images = Vec::with_capacity(rig.len());
        let mut gt = Vec::with_capacity(rig.len());
        for (c, shot) in frame.cameras.into_iter().enumerate() {
            let cam = &rig.cameras[c].name;
            let shot = shot.ok_or_else(|| {
                fail(format!(
                    "sweep #{}: camera {cam} has no image in the sync window",
                    frame.index
                ))
            })?;
            let truth = shot.ground_truth.ok_or_else(|| {
                fail(format!(
                    "sweep #{}: camera {cam} has no ground truth at its image's stamp",
                    frame.index
                ))
            })?;
            images.push(shot.rgb);
            // REP 118's NaN (and ±inf, and ≤ 0) is "no ground truth" here.
            gt.push(
                truth
                    .into_iter()
                    .map(|v| if v.is_finite() && v > 0.0 { v } else { 0.0 })
                    .collect(),
            );
        }
        Ok(Frame {
            name: format!("{name} (sweep #{})", frame.index),
            rig,
            images,
            gt,
            gt_range: false,
            dense_gt: true,
            lidar: frame.lidar,
            timestamp_us: frame.stamp_ns / 1000,
            ego_pose: None,
            scene: None,
        })
    }
}
