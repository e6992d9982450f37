//! `nexo eval`: depth accuracy, cross-view consistency, 3-D reconstruction and prompt
//! robustness of the runtime on a dataset, side by side with the IDW densification
//! baseline and optionally a second model.
//!
//! - [`dataset`], [`nuscenes`], [`recording`]: frames from `nexo synth` output,
//!   nuScenes-format folders and ROS 2 recordings (MCAP) with ground-truth depth topics;
//! - [`prompt`]: which sparse depth the runtime is given (LiDAR beam subsets, random pixels);
//!   [`prompt_anchors`] writes those prompts' anchors into a training set;
//! - [`metrics`]: AbsRel, SqRel, RMSE, RMSElog, δ < 1.25ᵏ;
//! - [`consistency`]: cross-view consistency between adjacent cameras;
//! - [`recon`], [`kdtree`]: ICP alignment and accuracy/completeness of the fused cloud;
//! - [`baseline`]: inverse-distance-weighted densification of the anchors;
//! - [`vis`]: depth/error PNGs and PLY clouds;
//! - [`run`], [`report`]: the loop and its JSON/Markdown report.

pub mod baseline;
pub mod consistency;
pub mod dataset;
mod error;
pub mod kdtree;
pub mod metrics;
pub mod nuscenes;
pub mod prompt;
pub mod prompt_anchors;
pub mod recon;
pub mod recording;
pub mod report;
pub mod run;
pub mod vis;

pub use dataset::{Dataset, Frame};
pub use error::EvalError;
pub use metrics::{Caps, DepthMetrics};
pub use prompt::Prompt;
pub use report::Report;
pub use run::{evaluate, EvalOptions, StreamOptions};
