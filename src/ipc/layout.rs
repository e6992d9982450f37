//! The `#[repr(C)]` messages of the sidecar's services, and the validation of frame headers
//! against the slice they arrived with. These layouts are exported in `include/nexo.h` and
//! carry fixed iceoryx2 type names, so a C++ program using iceoryx2 directly can
//! interoperate.
//!
//! A frame is one slice of bytes: the images of every camera (row stride ≥ 3·width) and the
//! LiDAR points (f32, `lidar_stride` floats per point), at the offsets the header gives.

use iceoryx2::prelude::ZeroCopySend;

use crate::calib::MAX_CAMERAS;
use crate::ffi::NEXO_MAX_CAMERAS;

pub const NEXO_FRAME_MAGIC: u32 = 0x4E58_4F46; // "NXOF"
pub const NEXO_DEPTH_MAGIC: u32 = 0x4E58_4F44; // "NXOD"
pub const NEXO_CALIBRATION_MAGIC: u32 = 0x4E58_4F43; // "NXOC"
/// Version of every shared-memory layout here (2: lens fields in the calibration
/// message; 3: a status per camera in the frame and depth headers, for missing cameras;
/// 4: the ego pose in the frame header and the stream status in the depth header, for a
/// streaming network). A frame of another version is refused with `NEXO_DEPTH_STATUS_REJECTED_VERSION`
/// and counted in `nexo_sidecar_stats::rejected_version`; a client built against another
/// calibration message cannot open the service (iceoryx2 checks its size).
pub const NEXO_LAYOUT_VERSION: u32 = 4;

/// Where one camera's image lies in a frame slice.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("nexo::CameraSlot")]
pub struct nexo_camera_slot {
    pub width: u32,
    pub height: u32,
    /// Bytes between rows.
    pub stride: u64,
    /// Byte offset of the first row in the slice.
    pub offset: u64,
    /// A `nexo_pixel_format` value.
    pub format: u32,
    /// A `nexo_camera_slot_status` value: `NEXO_CAMERA_SLOT_MISSING` for a camera without
    /// an image this frame (then width and height must be 0; the other fields are ignored).
    pub status: u32,
}

/// Whether a camera of a frame carries an image.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum nexo_camera_slot_status {
    Present = 0,
    Missing = 1,
}

/// User header of a `frames` sample.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("nexo::FrameHeader")]
pub struct nexo_frame_header {
    pub magic: u32,
    pub version: u32,
    /// Increasing per publisher stream; a smaller number than the last starts a new stream.
    pub sequence: u64,
    /// Capture time, CLOCK_MONOTONIC microseconds.
    pub capture_us: u64,
    /// When the client published it, CLOCK_MONOTONIC microseconds.
    pub publish_us: u64,
    /// Calibration generation the frame was captured with (0 = whatever is current).
    pub calibration_generation: u64,
    pub camera_count: u32,
    /// Floats per LiDAR point (≥ 3).
    pub lidar_stride: u32,
    pub lidar_count: u64,
    /// Byte offset of the LiDAR floats in the slice (4-byte aligned).
    pub lidar_offset: u64,
    pub cameras: [nexo_camera_slot; NEXO_MAX_CAMERAS],
    /// 1: `world_to_ego` holds the ego pose at `capture_us` (what a streaming network needs
    /// to use the previous frame); 0: no pose (the frame runs as a reset frame). Any other
    /// value is refused.
    pub pose_valid: u32,
    pub reserved: u32,
    /// The rigid transform world → ego, row-major 4×4 (`p_ego = R·p_world + t`), in any
    /// fixed world frame (odometry's will do).
    pub world_to_ego: [f64; 16],
}

impl Default for nexo_frame_header {
    fn default() -> Self {
        nexo_frame_header {
            magic: NEXO_FRAME_MAGIC,
            version: NEXO_LAYOUT_VERSION,
            sequence: 0,
            capture_us: 0,
            publish_us: 0,
            calibration_generation: 0,
            camera_count: 0,
            lidar_stride: 4,
            lidar_count: 0,
            lidar_offset: 0,
            cameras: [nexo_camera_slot::default(); NEXO_MAX_CAMERAS],
            pose_valid: 0,
            reserved: 0,
            world_to_ego: [0.0; 16],
        }
    }
}

/// Outcome of a frame, in the `depth` sample's header. Values are stable.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum nexo_depth_status {
    /// Depth follows in the payload.
    Ok = 0,
    /// A newer frame arrived before inference started.
    DroppedSuperseded = 1,
    /// Older than the sidecar's deadline when inference would start.
    DroppedDeadline = 2,
    /// The header did not fit the slice or the rig.
    RejectedMalformed = 3,
    /// The frame named a calibration generation the sidecar does not have.
    RejectedCalibration = 4,
    /// The runtime refused or failed the frame.
    Failed = 5,
    /// Overwritten in the transport queue before the sidecar read it (sequence gap).
    LostInTransport = 6,
    /// The frame header has another `version` than this sidecar's `NEXO_LAYOUT_VERSION`.
    RejectedVersion = 7,
}

/// User header of a `depth` sample; the payload is f32: depth [V,H,W] then confidence
/// [V,H,W] (empty for drop records).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("nexo::DepthHeader")]
pub struct nexo_depth_header {
    pub magic: u32,
    /// A `nexo_depth_status` value.
    pub status: u32,
    pub sequence: u64,
    pub capture_us: u64,
    pub frame_publish_us: u64,
    /// When the sidecar took the frame from shared memory.
    pub received_us: u64,
    /// When inference finished.
    pub inferred_us: u64,
    /// When this sample was sent.
    pub published_us: u64,
    pub calibration_generation: u64,
    pub camera_count: u32,
    pub width: u32,
    pub height: u32,
    /// Cameras left out of the frame (missing, or frozen and masked).
    pub cameras_masked: u32,
    /// Element offsets (f32) of depth and confidence in the payload.
    pub depth_offset: u64,
    pub confidence_offset: u64,
    pub preprocess_ns: u64,
    pub anchors_ns: u64,
    pub inference_ns: u64,
    pub postprocess_ns: u64,
    /// Per camera in rig order: a `nexo_camera_status` value (0 used, 1 missing, 2 frozen,
    /// 3 frozen and masked). A masked camera's depth is NaN and its confidence 0.
    pub camera_status: [u32; NEXO_MAX_CAMERAS],
    /// A `nexo_stream_status` value: whether a streaming network used the previous frame
    /// (1), or why it ran this one as a reset frame; 0 for a single-frame network.
    pub stream_status: u32,
    pub reserved: u32,
}

/// One camera of a `calibration` message.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("nexo::CalibrationCamera")]
pub struct nexo_calibration_camera {
    /// NUL-terminated UTF-8.
    pub name: [u8; 64],
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Camera→ego quaternion w x y z.
    pub rotation: [f64; 4],
    pub translation: [f64; 3],
    /// A `nexo_distortion_model` value and the coefficients in ROS D order (the slots
    /// past the model's count 0).
    pub distortion_model: u32,
    pub reserved: u32,
    pub distortion: [f64; 8],
}

/// Payload of a `calibration` sample: a new rig for the sidecar's hot swap.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("nexo::Calibration")]
pub struct nexo_calibration_msg {
    pub magic: u32,
    /// `NEXO_LAYOUT_VERSION`.
    pub version: u32,
    pub camera_count: u32,
    pub reserved: u32,
    pub cameras: [nexo_calibration_camera; NEXO_MAX_CAMERAS],
}

/// Payload of a `stats` sample, published about once a second.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("nexo::SidecarStats")]
pub struct nexo_sidecar_stats {
    pub uptime_us: u64,
    pub calibration_generation: u64,
    pub received: u64,
    pub inferred: u64,
    pub dropped_superseded: u64,
    pub dropped_deadline: u64,
    pub rejected_malformed: u64,
    pub rejected_calibration: u64,
    pub failed: u64,
    pub lost_in_transport: u64,
    pub stream_restarts: u64,
    pub calibration_swaps: u64,
    pub calibration_rejected: u64,
    /// Heap allocations of nexo's own code in the sidecar loop since the first frame
    /// (0 expected).
    pub loop_allocations: u64,
    /// iceoryx2's allocations in the loop (one small `Arc` per loaned depth sample in
    /// 0.10), served by the prefaulted pool.
    pub ipc_allocations: u64,
    /// Allocations that reached the system allocator in the loop (0 expected).
    pub system_allocations: u64,
    /// Receive → depth published, microseconds.
    pub latency_p50_us: f64,
    pub latency_p99_us: f64,
    pub latency_p999_us: f64,
    pub latency_max_us: f64,
    /// Frames of another layout version (refused).
    pub rejected_version: u64,
}

/// A frame header that does not describe its slice.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum HeaderError {
    #[error("bad magic {0:#x}")]
    Magic(u32),
    #[error("layout version {0}, this sidecar speaks {NEXO_LAYOUT_VERSION}")]
    Version(u32),
    #[error("camera count {got}, the rig has {want}")]
    CameraCount { got: u32, want: usize },
    #[error("camera {camera}: {width}x{height}, the rig has {rig_w}x{rig_h}")]
    CameraSize {
        camera: usize,
        width: u32,
        height: u32,
        rig_w: u32,
        rig_h: u32,
    },
    #[error("camera {camera}: stride {stride} below 3·width")]
    Stride { camera: usize, stride: u64 },
    #[error("camera {camera}: format {format} is not a pixel format")]
    Format { camera: usize, format: u32 },
    #[error("camera {camera}: status {status} is not a nexo_camera_slot_status")]
    Status { camera: usize, status: u32 },
    #[error("camera {camera}: marked missing but {width}x{height}")]
    MissingWithSize {
        camera: usize,
        width: u32,
        height: u32,
    },
    #[error("{what} [{start}, {end}) lies outside the {len}-byte slice")]
    OutOfBounds {
        what: &'static str,
        start: u64,
        end: u64,
        len: usize,
    },
    #[error("lidar stride {0} below 3 floats")]
    LidarStride(u32),
    #[error("lidar offset {0} is not 4-byte aligned")]
    LidarAlign(u64),
    #[error("pose_valid {0} is neither 0 nor 1")]
    PoseFlag(u32),
}

/// Checked geometry of a frame: byte ranges of every image and of the LiDAR floats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameLayout {
    pub cameras: usize,
    pub images: [(usize, usize); MAX_CAMERAS],
    pub lidar: (usize, usize),
}

fn range(
    what: &'static str,
    start: u64,
    size: u64,
    len: usize,
) -> Result<(usize, usize), HeaderError> {
    let end = start.checked_add(size).ok_or(HeaderError::OutOfBounds {
        what,
        start,
        end: u64::MAX,
        len,
    })?;
    if end > len as u64 {
        return Err(HeaderError::OutOfBounds {
            what,
            start,
            end,
            len,
        });
    }
    Ok((start as usize, end as usize))
}

impl nexo_frame_header {
    /// The ego pose the header carries (`None` when `pose_valid` is 0).
    pub fn ego_pose(&self) -> Option<crate::runtime::EgoPose> {
        (self.pose_valid == 1)
            .then(|| crate::runtime::EgoPose::from_row_major(&self.world_to_ego))
            .flatten()
    }

    /// Sets (or with `None` clears) the ego pose.
    pub fn set_ego_pose(&mut self, pose: Option<&crate::runtime::EgoPose>) {
        match pose {
            Some(p) => {
                for r in 0..3 {
                    self.world_to_ego[r * 4..r * 4 + 3].copy_from_slice(&p.rotation[r]);
                    self.world_to_ego[r * 4 + 3] = p.translation[r];
                }
                self.world_to_ego[12..].copy_from_slice(&[0.0, 0.0, 0.0, 1.0]);
                self.pose_valid = 1;
            }
            None => {
                self.world_to_ego = [0.0; 16];
                self.pose_valid = 0;
            }
        }
    }

    /// Validates the header against a slice of `len` bytes and the rig's camera sizes
    /// (`sizes[i]` = native width, height). Pure arithmetic: never reads the slice, never
    /// allocates, never panics.
    pub fn validate(&self, len: usize, sizes: &[(u32, u32)]) -> Result<FrameLayout, HeaderError> {
        if self.magic != NEXO_FRAME_MAGIC {
            return Err(HeaderError::Magic(self.magic));
        }
        if self.version != NEXO_LAYOUT_VERSION {
            return Err(HeaderError::Version(self.version));
        }
        if self.camera_count as usize != sizes.len() || sizes.len() > MAX_CAMERAS {
            return Err(HeaderError::CameraCount {
                got: self.camera_count,
                want: sizes.len(),
            });
        }
        let mut layout = FrameLayout {
            cameras: sizes.len(),
            images: [(0, 0); MAX_CAMERAS],
            lidar: (0, 0),
        };
        for (i, (slot, &(w, h))) in self.cameras.iter().zip(sizes).enumerate() {
            if slot.status == nexo_camera_slot_status::Missing as u32 {
                if (slot.width, slot.height) != (0, 0) {
                    return Err(HeaderError::MissingWithSize {
                        camera: i,
                        width: slot.width,
                        height: slot.height,
                    });
                }
                continue;
            }
            if slot.status != nexo_camera_slot_status::Present as u32 {
                return Err(HeaderError::Status {
                    camera: i,
                    status: slot.status,
                });
            }
            if (slot.width, slot.height) != (w, h) {
                return Err(HeaderError::CameraSize {
                    camera: i,
                    width: slot.width,
                    height: slot.height,
                    rig_w: w,
                    rig_h: h,
                });
            }
            if slot.format > 1 {
                return Err(HeaderError::Format {
                    camera: i,
                    format: slot.format,
                });
            }
            let row = 3 * w as u64;
            if slot.stride < row {
                return Err(HeaderError::Stride {
                    camera: i,
                    stride: slot.stride,
                });
            }
            // stride·(h−1) + row, overflow-checked.
            let size = slot
                .stride
                .checked_mul(h.saturating_sub(1) as u64)
                .and_then(|s| s.checked_add(row))
                .ok_or(HeaderError::OutOfBounds {
                    what: "image",
                    start: slot.offset,
                    end: u64::MAX,
                    len,
                })?;
            layout.images[i] = range("image", slot.offset, size, len)?;
        }
        if self.pose_valid > 1 {
            return Err(HeaderError::PoseFlag(self.pose_valid));
        }
        if self.lidar_stride < 3 {
            return Err(HeaderError::LidarStride(self.lidar_stride));
        }
        if !self.lidar_offset.is_multiple_of(4) {
            return Err(HeaderError::LidarAlign(self.lidar_offset));
        }
        let bytes = self
            .lidar_count
            .checked_mul(self.lidar_stride as u64)
            .and_then(|n| n.checked_mul(4))
            .ok_or(HeaderError::OutOfBounds {
                what: "lidar",
                start: self.lidar_offset,
                end: u64::MAX,
                len,
            })?;
        layout.lidar = range("lidar", self.lidar_offset, bytes, len)?;
        Ok(layout)
    }
}

/// Offsets of a tightly packed frame for camera sizes `sizes` and up to `max_points` LiDAR
/// points of `stride` floats: (header template, slice length). Images are 64-byte aligned.
pub fn pack(sizes: &[(u32, u32)], max_points: usize, stride: u32) -> (nexo_frame_header, usize) {
    let mut h = nexo_frame_header {
        camera_count: sizes.len() as u32,
        lidar_stride: stride,
        ..Default::default()
    };
    let mut off = 0u64;
    for (slot, &(w, hh)) in h.cameras.iter_mut().zip(sizes) {
        *slot = nexo_camera_slot {
            width: w,
            height: hh,
            stride: 3 * w as u64,
            offset: off,
            format: 0,
            status: nexo_camera_slot_status::Present as u32,
        };
        off = (off + 3 * w as u64 * hh as u64).next_multiple_of(64);
    }
    h.lidar_offset = off;
    let len = off + max_points as u64 * stride as u64 * 4;
    (h, len as usize)
}
