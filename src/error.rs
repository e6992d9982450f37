//! The crate's error type: every rejection is typed and says what differs.

use crate::calib::CalibError;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("calibration: {0}")]
    Calibration(#[from] CalibError),
    /// The model file is missing, unreadable, not ONNX, or tract cannot run it.
    #[error("model {path}: {reason}")]
    Model { path: String, reason: String },
    /// The model loads but its inputs, outputs or metadata differ from the nexo contract.
    #[error("model {path} breaks the nexo contract: {what}")]
    Contract { path: String, what: String },
    /// Frame or tensor shapes do not fit the runtime's layout.
    #[error("shape: {0}")]
    Shape(String),
    /// A caller buffer is too small.
    #[error("capacity: {what} needs {needed} elements, got {got}")]
    Capacity {
        what: &'static str,
        needed: usize,
        got: usize,
    },
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    #[error("io: {0}")]
    Io(String),
    /// tract failed while running the network.
    #[error("inference: {0}")]
    Inference(String),
    /// Every camera of the frame is marked missing: there is nothing to infer from (a
    /// status of its own, so that no NaN depth is ever presented as a result).
    #[error("every camera of the frame is missing")]
    NoCameras,
}

pub type Result<T> = std::result::Result<T, Error>;
