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
