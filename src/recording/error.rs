//! Why a recording cannot be read or written: every case names the file, or the topic and
//! the index of the message on it.

#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("{path}: {reason}")]
    Io { path: String, reason: String },
    /// The MCAP container itself: truncated, a bad CRC, an unknown chunk compression.
    #[error("{path}: not a readable MCAP recording: {reason}")]
    Container { path: String, reason: String },
    /// A topic nexo reads uses an encoding or schema it does not understand.
    #[error("{topic}: {reason}")]
    Topic { topic: String, reason: String },
    /// One message of a topic nexo needs does not decode or is invalid.
    #[error("{topic} message #{index}: {reason}")]
    Message {
        topic: String,
        index: u64,
        reason: String,
    },
    /// Topics, cameras or the base frame cannot be chosen or are missing.
    #[error("{0}")]
    Selection(String),
    /// The calibration from CameraInfo and tf does not make a rig.
    #[error("rig from {topic}: {reason}")]
    Rig { topic: String, reason: String },
    #[error("tf ({topic} message #{index}): {source}")]
    Tf {
        topic: String,
        index: u64,
        source: super::tf::TfError,
    },
    #[error("runtime: {0}")]
    Runtime(#[from] crate::Error),
    /// No frame could be inferred: the first reason a frame was skipped.
    #[error("no frame of {path} could be inferred: {first}")]
    NoFrames { path: String, first: String },
}

impl RecordingError {
    pub fn io(path: &std::path::Path, e: impl std::fmt::Display) -> RecordingError {
        RecordingError::Io {
            path: path.display().to_string(),
            reason: e.to_string(),
        }
    }
}
