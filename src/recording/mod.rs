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
