//! Why an evaluation (or one of its frames) cannot go on: every case names the file.

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// The dataset as a whole cannot be read (no such folder, no manifest, bad tables).
    #[error("dataset {path}: {reason}")]
    Dataset { path: String, reason: String },
    /// One frame is missing a file or has a corrupt one; the frame is skipped.
    #[error("frame {frame}: {path}: {reason}")]
    Frame {
        frame: String,
        path: String,
        reason: String,
    },
    /// The runtime refused the model or a frame.
    #[error("{0}")]
    Runtime(#[from] crate::Error),
    /// A visual output could not be written.
    #[error("{path}: {reason}")]
    Output { path: String, reason: String },
    #[error("invalid argument: {0}")]
    Argument(String),
    /// Every frame was skipped.
    #[error("no frame of {data} could be evaluated (first problem: {first})")]
    NoFrames { data: String, first: String },
}

impl EvalError {
    pub(crate) fn frame(
        frame: &str,
        path: &std::path::Path,
        reason: impl std::fmt::Display,
    ) -> EvalError {
        EvalError::Frame {
            frame: frame.to_string(),
            path: path.display().to_string(),
            reason: reason.to_string(),
        }
    }

    pub(crate) fn dataset(path: &std::path::Path, reason: impl std::fmt::Display) -> EvalError {
        EvalError::Dataset {
            path: path.display().to_string(),
            reason: reason.to_string(),
        }
    }
}
