//! ROS 2 recordings (MCAP, the default rosbag2 storage): drives in, depth out.
//!
//! - [`topics`]: the channel list and the choice of cameras and LiDAR;
//! - [`rig`]: the first pass — CameraInfo and tf into a [`crate::calib::Rig`];
//! - [`stream`]: the second pass — messages grouped into frames around LiDAR sweeps;
//! - [`writer`]: output recordings (REP 118 depth images, confidence, camera_info);
//! - [`cdr`], [`msgs`], [`sensors`], [`tf`]: the messages themselves.
//!
//! Recordings are streamed: one chunk is in memory at a time (the chunk CRC is checked
//! before any of its messages is used), plus the few images per camera that wait for
//! their sweep.

pub mod cdr;
mod error;
pub mod msgs;
pub mod rig;
pub mod sensors;
pub mod stream;
pub mod tf;
pub mod topics;
pub mod writer;

pub use error::RecordingError;
pub use rig::{discover, ImagesRule, RecordingOptions, RecordingRig};
pub use stream::{FrameStream, RecordedFrame, Shot, StreamStats};
pub use writer::{ChunkCompression, RecordingWriter};

/// The MCAP file of `path`: the file itself, or the one `.mcap` file of a rosbag2 bag
/// folder (what `ros2 bag record -s mcap` leaves: `metadata.yaml` beside `<name>_0.mcap`).
/// A bag split into several files is refused with their names: pass one at a time.
pub fn recording_file(path: &std::path::Path) -> Result<std::path::PathBuf, RecordingError> {
    if !path.is_dir() {
        return Ok(path.to_path_buf());
    }
    let rd = std::fs::read_dir(path).map_err(|e| RecordingError::io(path, e))?;
    let mut files: Vec<std::path::PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    match files.len() {
        1 => Ok(files.remove(0)),
        0 => Err(RecordingError::Io {
            path: path.display().to_string(),
            reason: "a folder without an .mcap file (a rosbag2 bag in another storage format?)"
                .into(),
        }),
        _ => Err(RecordingError::Io {
            path: path.display().to_string(),
            reason: format!(
                "a bag split into {} files ({}): pass one file at a time",
                files.len(),
                files
                    .iter()
                    .filter_map(|f| f.file_name().map(|n| n.to_string_lossy().into_owned()))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        }),
    }
}
