//! `#[repr(C)]` structs of the C ABI.

use std::ffi::c_char;

/// Most cameras a rig may have.
pub const NEXO_MAX_CAMERAS: usize = 12;
const _: () = assert!(NEXO_MAX_CAMERAS == crate::calib::MAX_CAMERAS);

/// Maximum camera name length in `nexo_camera::name`, NUL included.
pub const NEXO_CAMERA_NAME_LEN: usize = 64;

/// Lens models of `nexo_camera::distortion_model` (ROS names). Values are stable.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum nexo_distortion_model {
    /// Pinhole (rectified images); `distortion` all zero.
    None = 0,
    /// Radial–tangential: k1 k2 p1 p2 k3.
    PlumbBob = 1,
    /// k1 k2 p1 p2 k3 k4 k5 k6.
    RationalPolynomial = 2,
    /// Fisheye (OpenCV / Kannala–Brandt): k1 k2 k3 k4 of θd = θ(1 + k1θ² + …). Its depth
    /// is range along the ray, not z.
    Equidistant = 3,
}

/// One camera: intrinsics (OpenCV convention, pixel centres at integers), the lens and the
/// camera→ego extrinsic. Ego frame: x forward, y left, z up; camera: x right, y down,
/// z forward. Callers built before the lens fields existed pass arrays of the shorter
/// struct: `nexo_runtime_config::camera_struct_size` tells nexo which.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct nexo_camera {
    /// NUL-terminated UTF-8 name, unique in the rig.
    pub name: [c_char; NEXO_CAMERA_NAME_LEN],
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Camera→ego rotation quaternion, w x y z (nuScenes order).
    pub rotation: [f64; 4],
    /// Camera centre in the ego frame, metres.
    pub translation: [f64; 3],
    /// A `nexo_distortion_model` value (carried as an integer: an out-of-range value is
    /// refused, never trusted as an enum).
    pub distortion_model: u32,
    pub reserved: u32,
    /// Coefficients in ROS D order; the slots past the model's count must be 0.
    pub distortion: [f64; 8],
}

/// `sizeof(nexo_camera)` before the lens fields (name … translation): the layout of
/// callers whose `nexo_runtime_config` has no `camera_struct_size`.
pub const NEXO_CAMERA_V1_SIZE: usize = std::mem::offset_of!(nexo_camera, distortion_model);

impl From<&crate::calib::Camera> for nexo_camera {
    /// The C struct of a camera (name truncated to `NEXO_CAMERA_NAME_LEN − 1` bytes).
    fn from(c: &crate::calib::Camera) -> nexo_camera {
        let mut name = [0 as c_char; NEXO_CAMERA_NAME_LEN];
        for (d, s) in name
            .iter_mut()
            .zip(c.name.bytes().take(NEXO_CAMERA_NAME_LEN - 1))
        {
            *d = s as c_char;
        }
        let q = c.quaternion();
        let q = q.quaternion();
        let (distortion_model, distortion) = crate::calib::lens_to_c(&c.lens);
        nexo_camera {
            name,
            width: c.width,
            height: c.height,
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            rotation: [q.w, q.i, q.j, q.k],
            translation: [c.translation.x, c.translation.y, c.translation.z],
            distortion_model,
            reserved: 0,
            distortion,
        }
    }
}

/// Network precision of the embedded models.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum nexo_precision {
    F32 = 0,
    Int8 = 1,
}

/// How the ERPE table reaches the network.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum nexo_erpe_mode {
    /// Fed as an input each frame.
    Input = 0,
    /// Folded into the graph per calibration (re-optimized on every calibration change).
    Baked = 1,
}

/// Byte order of 8-bit 3-channel images.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum nexo_pixel_format {
    Rgb8 = 0,
    Bgr8 = 1,
}

/// What became of a camera in a frame (`nexo_runtime_camera_status`, and
/// `nexo_depth_header::camera_status` of the sidecar).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum nexo_camera_status {
    /// Its image was used.
    Ok = 0,
    /// Missing (a `nexo_image` with `data == NULL` and a zero size, or a frame slot marked
    /// `NEXO_CAMERA_SLOT_STATUS_MISSING`): blank to the network, no anchors; its depth is NaN
    /// and its confidence 0.
    Missing = 1,
    /// Its image content repeated for `frozen_after` frames; still used.
    Frozen = 2,
    /// Frozen and masked like a missing camera.
    FrozenMasked = 3,
}

/// Runtime configuration. Initialize with `nexo_runtime_config_init`, which sets
/// `struct_size`; fields past the `struct_size` a caller was built with take their
/// defaults, so the struct can grow.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct nexo_runtime_config {
    /// `sizeof(nexo_runtime_config)` as the caller knows it.
    pub struct_size: usize,
    /// Network ONNX file, or NULL for the embedded model of `precision`
    /// (`NEXO_STATUS_MODEL` from a library built without the embedded networks).
    pub model_path: *const c_char,
    /// ERPE MLP ONNX file, or NULL for `erpe_mlp.onnx` beside `model_path` (or the
    /// embedded one when `model_path` is NULL).
    pub erpe_mlp_path: *const c_char,
    /// Rig TOML file or shipped rig name ("nuscenes", "ddad", "waymo5"); used when
    /// `cameras` is NULL.
    pub rig: *const c_char,
    /// The rig as an array of cameras (takes precedence over `rig`).
    pub cameras: *const nexo_camera,
    pub camera_count: usize,
    /// A `nexo_precision` value (carried as an integer: an out-of-range value from C is
    /// rejected, never trusted as an enum).
    pub precision: u32,
    /// Threads that run a frame: the calling thread and `threads − 1` workers started
    /// with the runtime (1 ..= the cores the process may run on). Depth is bitwise identical
    /// whatever the count.
    pub threads: u32,
    /// Core to pin the inference thread to, or -1. With `pin_cores`, leave it -1.
    pub pin_core: i32,
    /// A `nexo_erpe_mode` value.
    pub erpe_mode: u32,
    /// Prefaulted pool for the frame loop, bytes (0 = the default, 1 GiB).
    pub pool_bytes: usize,
    /// Non-zero: prepare native-size depth output.
    pub native_output: u32,
    /// Warm-up frames at start-up.
    pub warmup_frames: u32,
    /// The network ONNX in memory (e.g. a blob whose signature the caller has checked),
    /// `model_len` bytes, read during `nexo_runtime_new` only; NULL to use `model_path` or
    /// the embedded model. Setting both this and `model_path` is refused.
    pub model_data: *const u8,
    pub model_len: usize,
    /// The ERPE MLP ONNX in memory, `erpe_mlp_len` bytes; NULL for the embedded one (with
    /// `model_data`) or the file rule of `erpe_mlp_path`. Setting both is refused.
    pub erpe_mlp_data: *const u8,
    pub erpe_mlp_len: usize,
    /// Cores to pin the frame's threads to, `pin_core_count` of them (≤ `threads`): entry t
    /// pins thread t (0 = the inference thread); threads past the list are not pinned. NULL
    /// with a count of 0 for none. Each must be a core the process may run on, listed once.
    pub pin_cores: *const u32,
    pub pin_core_count: usize,
    /// `sizeof(nexo_camera)` as the caller knows it (set by `nexo_runtime_config_init`):
    /// the stride of `cameras` here and in every later call on the runtime that takes or
    /// fills cameras. A caller whose config has no such field uses the layout without lens
    /// fields.
    pub camera_struct_size: usize,
    /// A camera whose image content repeats for this many frames is reported frozen
    /// (`NEXO_CAMERA_STATUS_FROZEN`); 0 turns the check off. Default 10.
    pub frozen_after: u32,
    /// Non-zero: a frozen camera is also masked like a missing one (blank image, no anchors,
    /// NaN depth, confidence 0; `NEXO_CAMERA_STATUS_FROZEN_MASKED`). Default 0.
    pub mask_frozen: u32,
    /// With a streaming network: non-zero (the default) uses the previous frame; 0 runs
    /// every frame as a reset frame (`NEXO_STREAM_STATUS_DISABLED`).
    pub temporal: u32,
    /// With a streaming network: past LiDAR sweeps kept (0 ..= 8; default 1) to fill in the
    /// anchors of cameras that a sparse sweep leaves short, moved into the current ego
    /// frame with the frames' poses; used on frames that use the past only. 0: none.
    pub past_sweeps: u32,
}

/// Static information about a runtime.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct nexo_runtime_info {
    pub camera_count: usize,
    /// Network input size; depth and confidence outputs are [camera_count, height, width].
    pub input_width: u32,
    pub input_height: u32,
    /// Elements needed in `nexo_depth_out::depth` (and `confidence`).
    pub output_len: usize,
    /// Elements needed in `nexo_depth_out::native_depth` (0 when not prepared).
    pub native_output_len: usize,
    pub anchors_per_camera: u32,
    /// Calibration generation in use (1 at creation, +1 per applied calibration).
    pub calibration_generation: u64,
}

/// One camera image, borrowed for the duration of a call.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct nexo_image {
    /// At least `stride * (height - 1) + 3 * width` readable bytes.
    pub data: *const u8,
    pub width: u32,
    pub height: u32,
    /// Bytes between rows (≥ 3·width).
    pub stride: usize,
    /// A `nexo_pixel_format` value.
    pub format: u32,
}

/// A frame: one image per rig camera (rig order) and the LiDAR sweep in the ego frame.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct nexo_frame {
    pub images: *const nexo_image,
    pub image_count: usize,
    /// `lidar_count` points of `lidar_stride` floats (x, y, z first); may be NULL when
    /// `lidar_count` is 0.
    pub lidar: *const f32,
    pub lidar_count: usize,
    pub lidar_stride: usize,
    pub timestamp_us: u64,
}

/// Per-frame inputs beyond `nexo_frame`, for `nexo_runtime_infer_ext`. Versioned:
/// initialize with `nexo_frame_ext_init`, which sets `struct_size`; fields past the
/// `struct_size` a caller was built with take their defaults, so the struct can grow.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct nexo_frame_ext {
    /// `sizeof(nexo_frame_ext)` as the caller knows it.
    pub struct_size: usize,
    /// The ego pose at the frame's timestamp: the rigid transform world → ego as 16
    /// doubles, row-major (`p_ego = R·p_world + t`; the last row 0 0 0 1), in any fixed
    /// world frame (odometry's will do: only the motion between frames is used); read
    /// during the call. NULL: no pose, and a streaming network runs the frame as a reset
    /// frame (`NEXO_STREAM_STATUS_NO_POSE`). A pose that is not a rigid transform is not an
    /// error: the frame runs as a reset frame (`NEXO_STREAM_STATUS_BAD_POSE`).
    pub world_to_ego: *const f64,
}

/// Whether a streaming network used the previous frame, or why it ran a frame as a reset
/// frame (`nexo_runtime_stream_status`; the sidecar's `nexo_depth_header::stream_status`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum nexo_stream_status {
    /// The network is not a streaming one.
    NotStreaming = 0,
    /// The previous frame's tokens were used.
    Past = 1,
    /// Reset: the first frame.
    First = 2,
    /// Reset: `nexo_runtime_reset_stream` was called.
    Requested = 3,
    /// Reset: the calibration changed.
    Calibration = 4,
    /// Reset: this frame or the previous one carried no ego pose.
    NoPose = 5,
    /// Reset: the pose is not a rigid transform (NaN, not orthonormal, a reflection).
    BadPose = 6,
    /// Reset: more time passed since the previous frame than the runtime's limit (250 ms).
    Gap = 7,
    /// Reset: the timestamp did not advance (out of order, or another stream interleaved).
    Backwards = 8,
    /// Reset: the ego moved faster than 70 m/s or turned faster than 2 rad/s since the
    /// previous frame.
    Motion = 9,
    /// Reset: temporal fusion is off.
    Disabled = 10,
}

/// Caller-owned outputs. `depth` is required; `confidence` and `native_depth` may be NULL.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct nexo_depth_out {
    /// [camera, height, width] metres at the network size, rig camera order.
    pub depth: *mut f32,
    pub depth_capacity: usize,
    pub confidence: *mut f32,
    pub confidence_capacity: usize,
    /// Every camera's depth at its native size, concatenated in rig order.
    pub native_depth: *mut f32,
    pub native_capacity: usize,
}

/// Per-frame figures.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct nexo_frame_stats {
    pub sequence: u64,
    pub timestamp_us: u64,
    pub calibration_generation: u64,
    pub preprocess_ns: u64,
    pub anchors_ns: u64,
    pub inference_ns: u64,
    pub postprocess_ns: u64,
    pub total_ns: u64,
    pub lidar_points: u32,
    pub lidar_nonfinite: u32,
    pub lidar_dropped: u32,
    pub anchors_selected: u32,
    /// Heap allocations of nexo's own code during the frame (0 after warm-up).
    pub allocations_nexo: u64,
    /// tract's allocations, served by the prefaulted pool.
    pub allocations_tract: u64,
    /// Allocations that reached the system allocator (0 when the pool suffices).
    pub allocations_system: u64,
    pub minor_faults: u64,
}
