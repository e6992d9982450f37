//! nexo: a runtime for SurroundNEXO, a surround-view metric depth network.
//!
//! The geometry layer (this crate's foundation):
//! - [`calib`]: rigs, rig files, importers, validation;
//! - [`erpe`]: Ego-Ray Positional Encoding tables, computed once per calibration;
//! - [`anchors`]: LiDAR → per-camera sparse metric anchors for SMA, allocation-free;
//! - [`synth`]: a procedural street world with a renderer and LiDAR simulator.
//!
//! The runtime:
//! - [`model`]: the shipped ONNX networks, their contract, tract plans;
//! - [`runtime`]: [`Runtime`] — calibration-time preparation, then frames → depth;
//! - [`alloc`]: the global allocator that counts and serves the frame loop from a pool.

pub mod alloc;
pub mod anchors;
pub mod bench;
pub mod calib;
pub mod erpe;
mod error;
pub mod eval;
pub mod ffi;
pub mod image;
pub mod ipc;
pub mod kernels;
pub mod model;
pub mod npy;
pub mod recording;
pub mod rng;
pub mod runtime;
pub mod synth;

pub use error::{Error, Result};
pub use model::{ModelSource, Precision};
pub use runtime::{
    CameraImage, CameraState, CameraStatus, DepthOut, EgoPose, FrameStats, FrameView, PixelFormat,
    Runtime, RuntimeConfig, StreamStatus,
};

#[cfg(feature = "pool-allocator")]
#[global_allocator]
static GLOBAL: alloc::NexoAllocator = alloc::NexoAllocator;

/// Parses `WxH` (e.g. `288x160`).
pub fn parse_size(s: &str) -> std::result::Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("size {s:?} is not WxH (e.g. 288x160)"))?;
    let w: u32 = w
        .trim()
        .parse()
        .map_err(|_| format!("size {s:?}: bad width"))?;
    let h: u32 = h
        .trim()
        .parse()
        .map_err(|_| format!("size {s:?}: bad height"))?;
    if w == 0 || h == 0 || w > 16384 || h > 16384 {
        return Err(format!("size {s:?}: width and height must be in 1..=16384"));
    }
    Ok((w, h))
}
