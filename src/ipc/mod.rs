//! The shared-memory sidecar over iceoryx2: frames in, depth out, zero-copy.
//!
//! Services under a base name (default `nexo/<rig>`):
//! - `<base>/frames`: pub-sub, `[u8]` slice (images + LiDAR) with a [`nexo_frame_header`];
//! - `<base>/depth`: pub-sub, `[f32]` slice (depth then confidence) with a
//!   [`nexo_depth_header`] — one sample per frame sequence number: depth, or a drop record;
//! - `<base>/calibration`: pub-sub [`nexo_calibration_msg`] → the runtime's hot swap;
//! - `<base>/stats`: pub-sub [`nexo_sidecar_stats`], about once a second;
//! - `<base>/frames.wake`, `<base>/depth.wake`: event services for blocking wake-up
//!   (event id 1: a frame, 2: a calibration; on depth.wake: 1).

#![allow(non_camel_case_types)]

pub mod client;
mod clock;
pub mod echo;
pub mod layout;
mod services;
pub mod sidecar;
pub mod signals;

pub use clock::now_us;
pub use layout::*;
pub use services::{clean_dead_nodes, ServiceNames, Svc};

/// Event ids on `frames.wake`.
pub(crate) const EVENT_FRAME: usize = 1;
pub(crate) const EVENT_CALIBRATION: usize = 2;

/// Failures of the shared-memory transport.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("iceoryx2: {0}")]
    Iceoryx(String),
    #[error("service name {0:?} is not valid")]
    Name(String),
    #[error("{0}")]
    Runtime(#[from] crate::Error),
    #[error("frame: {0}")]
    Frame(String),
}

pub(crate) fn iox<E: std::fmt::Debug>(what: &str) -> impl Fn(E) -> IpcError + '_ {
    move |e| IpcError::Iceoryx(format!("{what}: {e:?}"))
}

/// Default base service name for a rig spec: `nexo/<rig name or file stem>`.
pub fn default_service(rig_spec: &str) -> String {
    let stem = std::path::Path::new(rig_spec)
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("rig");
    let clean: String = stem
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    format!("nexo/{clean}")
}
