use crate::alloc::ThreadCounters;
use crate::anchors::AnchorStats;

/// What one frame cost and saw.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FrameStats {
    /// Frames inferred by this runtime so far, this one included.
    pub sequence: u64,
    pub timestamp_us: u64,
    /// Calibration generation the frame was inferred with.
    pub calibration_generation: u64,
    pub preprocess_ns: u64,
    pub anchors_ns: u64,
    pub inference_ns: u64,
    pub postprocess_ns: u64,
    pub total_ns: u64,
    pub anchors: AnchorStats,
    /// LiDAR points not used because the sweep was over `max_lidar_points`.
    pub lidar_dropped: u32,
    /// Heap allocations of the inference thread during the frame: nexo's own, tract's,
    /// and those that reached the system allocator while the pool was active.
    pub allocations: ThreadCounters,
    /// Minor page faults of the inference thread during the frame (when measured).
    pub minor_faults: u64,
    /// CPU time of the frame's threads (the inference thread and the workers, summed;
    /// CLOCK_THREAD_CPUTIME_ID) per stage: what the software itself costs, without the
    /// host's preemptions that wall time includes.
    pub cpu: StageTimes,
    /// Per camera in rig order (entries past the rig's cameras are `Ok`): whether it was
    /// used, missing or frozen this frame.
    pub camera_status: [CameraStatus; crate::calib::MAX_CAMERAS],
    /// Cameras that did not contribute to the frame (missing, or frozen and masked).
    pub cameras_masked: u32,
    /// Whether a streaming network used the previous frame, or why it reset.
    pub stream: super::StreamStatus,
    /// The anchor selection phase of the frame (0 or 1; `RuntimeConfig::alternate_anchors`).
    pub anchor_phase: u8,
}

/// What became of one camera in a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(u32)]
pub enum CameraStatus {
    /// Its image was used.
    #[default]
    Ok = 0,
    /// It was marked missing: masked (blank image, no anchors), depth NaN, confidence 0.
    Missing = 1,
    /// Its image repeated for `RuntimeConfig::frozen_after` frames; used as it is.
    Frozen = 2,
    /// Frozen, and masked like a missing camera (`RuntimeConfig::mask_frozen`).
    FrozenMasked = 3,
}

impl CameraStatus {
    /// Whether the camera was left out of the frame.
    pub fn masked(self) -> bool {
        matches!(self, CameraStatus::Missing | CameraStatus::FrozenMasked)
    }
}

/// Nanoseconds per frame stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StageTimes {
    pub preprocess_ns: u64,
    pub anchors_ns: u64,
    pub inference_ns: u64,
    pub postprocess_ns: u64,
    pub total_ns: u64,
}
