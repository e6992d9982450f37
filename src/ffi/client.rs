//! `nexo_client_*`: the client side of the shared-memory sidecar for C and C++ programs.
//! Frames are written in place into shared memory (`nexo_client_loan_frame` hands out
//! pointers), depth is read in place (`nexo_client_receive_depth` hands out pointers valid
//! until `nexo_client_release` or the next receive).

use std::ffi::c_char;
use std::time::Duration;

use super::runtime::{cstr, read_versioned, rig_from_c};
use super::types::nexo_camera;
use super::types::NEXO_CAMERA_V1_SIZE;
use super::types::NEXO_MAX_CAMERAS;
use super::{boundary, nexo_status, Fail};
use crate::calib::resolve_rig;
use crate::ipc::client::{Client, DepthSample, FrameLoan};
use crate::ipc::nexo_depth_header;

/// An opaque sidecar client.
pub struct nexo_client {
    inner: Client,
    loan: Option<FrameLoan>,
    held: Option<DepthSample>,
    max_points: usize,
    camera_stride: usize,
}

/// Client configuration; initialize with `nexo_client_config_init`.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct nexo_client_config {
    pub struct_size: usize,
    /// Base service name, e.g. "nexo/nuscenes".
    pub service: *const c_char,
    /// Rig TOML file or shipped rig name: the camera sizes of the frames.
    pub rig: *const c_char,
    /// LiDAR capacity per frame, points.
    pub max_lidar_points: usize,
    /// Floats per LiDAR point (≥ 3).
    pub lidar_stride: u32,
    /// `sizeof(nexo_camera)` as the caller knows it (set by `nexo_client_config_init`):
    /// the stride of the cameras of `nexo_client_send_calibration`. A caller whose config
    /// has no such field uses the layout without lens fields.
    pub camera_struct_size: usize,
}

/// One camera image to fill in a loaned frame.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct nexo_loan_image {
    pub data: *mut u8,
    pub width: u32,
    pub height: u32,
    pub stride: usize,
}

/// A frame loaned in shared memory: write the images and LiDAR, then publish.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct nexo_frame_loan {
    pub camera_count: usize,
    pub images: [nexo_loan_image; NEXO_MAX_CAMERAS],
    pub lidar: *mut f32,
    /// Points that fit.
    pub lidar_capacity: usize,
    pub lidar_stride: usize,
}

/// A received depth sample, valid until `nexo_client_release` or the next receive.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct nexo_depth_view {
    pub header: nexo_depth_header,
    /// [camera, height, width] metres (NULL for drop records).
    pub depth: *const f32,
    pub confidence: *const f32,
    /// Elements in each of `depth` and `confidence`.
    pub len: usize,
}

/// Monotonic clock (CLOCK_MONOTONIC) in microseconds, the clock of all header timestamps.
#[no_mangle]
pub extern "C" fn nexo_clock_us() -> u64 {
    crate::ipc::now_us()
}

/// Fills `config` with defaults (service "nexo/nuscenes", rig "nuscenes", 300k points of 4
/// floats).
///
/// # Safety
/// `config` must be NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn nexo_client_config_init(config: *mut nexo_client_config) -> nexo_status {
    boundary(|| {
        if config.is_null() {
            return Err(Fail::Null("config"));
        }
        // SAFETY: non-null and writable (contract).
        unsafe { config.write(client_defaults()) };
        Ok(())
    })
}

fn client_defaults() -> nexo_client_config {
    nexo_client_config {
        struct_size: std::mem::size_of::<nexo_client_config>(),
        service: c"nexo/nuscenes".as_ptr(),
        rig: c"nuscenes".as_ptr(),
        max_lidar_points: 300_000,
        lidar_stride: 4,
        camera_struct_size: std::mem::size_of::<nexo_camera>(),
    }
}

/// Opens the services of a sidecar. `*out` is written only on success.
///
/// # Safety
/// `config` must point to an initialized config with valid strings; `out` writable.
#[no_mangle]
pub unsafe extern "C" fn nexo_client_open(
    config: *const nexo_client_config,
    out: *mut *mut nexo_client,
) -> nexo_status {
    boundary(|| {
        if config.is_null() {
            return Err(Fail::Null("config"));
        }
        if out.is_null() {
            return Err(Fail::Null("out"));
        }
        let mut c = read_versioned(config, client_defaults())?;
        if c.0 < std::mem::offset_of!(nexo_client_config, camera_struct_size) + 8 {
            // A caller from before the lens fields: its cameras are the shorter struct.
            c.1.camera_struct_size = NEXO_CAMERA_V1_SIZE;
        }
        let c = c.1;
        let camera_stride = super::runtime::camera_stride(c.camera_struct_size)?;
        let service = cstr(c.service, "service")?.ok_or(Fail::Null("config.service"))?;
        let rig = cstr(c.rig, "rig")?.ok_or(Fail::Null("config.rig"))?;
        let rig = resolve_rig(rig).map_err(crate::Error::from)?;
        if c.lidar_stride < 3 || c.max_lidar_points > 10_000_000 {
            return Err(Fail::Invalid(format!(
                "lidar_stride {} must be ≥ 3 and max_lidar_points ≤ 1e7",
                c.lidar_stride
            )));
        }
        let client = Client::open(service, &rig, c.max_lidar_points, c.lidar_stride)
            .map_err(|e| Fail::Ipc(e.to_string()))?;
        let h = Box::into_raw(Box::new(nexo_client {
            inner: client,
            loan: None,
            held: None,
            max_points: c.max_lidar_points,
            camera_stride,
        }));
        // SAFETY: non-null, writable.
        unsafe { *out = h };
        Ok(())
    })
}

/// Frees a client (NULL accepted); an outstanding loan is discarded.
///
/// # Safety
/// `client` must be NULL or from `nexo_client_open`, not yet freed.
#[no_mangle]
pub unsafe extern "C" fn nexo_client_free(client: *mut nexo_client) {
    let _ = boundary(|| {
        if !client.is_null() {
            // SAFETY: from Box::into_raw in nexo_client_open, freed once.
            drop(unsafe { Box::from_raw(client) });
        }
        Ok(())
    });
}

fn client_mut<'a>(c: *mut nexo_client) -> Result<&'a mut nexo_client, Fail> {
    if c.is_null() {
        return Err(Fail::Null("client"));
    }
    // SAFETY: live handle, not used concurrently (contract).
    Ok(unsafe { &mut *c })
}

/// Loans a frame in shared memory and describes where to write it. One loan at a time.
///
/// # Safety
/// `client` must be a live handle; `loan` writable.
#[no_mangle]
pub unsafe extern "C" fn nexo_client_loan_frame(
    client: *mut nexo_client,
    loan: *mut nexo_frame_loan,
) -> nexo_status {
    boundary(|| {
        let c = client_mut(client)?;
        if loan.is_null() {
            return Err(Fail::Null("loan"));
        }
        if c.loan.is_some() {
            return Err(Fail::Invalid(
                "a frame is already loaned: publish it first".into(),
            ));
        }
        let mut l = c.inner.loan_frame().map_err(|e| Fail::Ipc(e.to_string()))?;
        let h = *l.header();
        let empty = nexo_loan_image {
            data: std::ptr::null_mut(),
            width: 0,
            height: 0,
            stride: 0,
        };
        let mut v = nexo_frame_loan {
            camera_count: h.camera_count as usize,
            images: [empty; NEXO_MAX_CAMERAS],
            lidar: std::ptr::null_mut(),
            lidar_capacity: c.max_points,
            lidar_stride: h.lidar_stride as usize,
        };
        for (i, slot) in h.cameras[..h.camera_count as usize].iter().enumerate() {
            v.images[i] = nexo_loan_image {
                data: l.image_mut(i).as_mut_ptr(),
                width: slot.width,
                height: slot.height,
                stride: slot.stride as usize,
            };
        }
        v.lidar = l.lidar_mut().as_mut_ptr();
        c.loan = Some(l);
        // SAFETY: non-null, writable.
        unsafe { loan.write(v) };
        Ok(())
    })
}

/// Marks camera `camera` of the loaned frame missing (no image this frame: the sidecar
/// masks it and answers its depth with NaN, confidence 0, and status
/// `NEXO_CAMERA_STATUS_MISSING` in the depth header). The loan's image pointer for that
/// camera must not be written afterwards.
///
/// # Safety
/// `client` must be a live handle.
#[no_mangle]
pub unsafe extern "C" fn nexo_client_mark_missing(
    client: *mut nexo_client,
    camera: usize,
) -> nexo_status {
    boundary(|| {
        let c = client_mut(client)?;
        let l = c
            .loan
            .as_mut()
            .ok_or_else(|| Fail::Invalid("no frame is loaned".into()))?;
        if !l.mark_missing(camera) {
            return Err(Fail::Invalid(format!(
                "camera {camera} is not a camera of the frame"
            )));
        }
        Ok(())
    })
}

/// Sets the ego pose of the loaned frame: `world_to_ego` is 16 doubles, row-major (the
/// rigid transform world → ego at the frame's capture time), or NULL to clear it. A
/// streaming network needs it to use the previous frame; without it the frame runs as a
/// reset frame (`nexo_depth_header::stream_status`).
///
/// # Safety
/// `client` must be a live handle; `world_to_ego` NULL or 16 readable doubles.
#[no_mangle]
pub unsafe extern "C" fn nexo_client_set_ego_pose(
    client: *mut nexo_client,
    world_to_ego: *const f64,
) -> nexo_status {
    boundary(|| {
        let c = client_mut(client)?;
        let l = c
            .loan
            .as_mut()
            .ok_or_else(|| Fail::Invalid("no frame is loaned".into()))?;
        if world_to_ego.is_null() {
            l.set_ego_pose(None);
            return Ok(());
        }
        // SAFETY: non-null; the caller guarantees 16 readable doubles for the call.
        let m = unsafe { std::slice::from_raw_parts(world_to_ego, 16) };
        l.set_ego_pose(crate::runtime::EgoPose::from_row_major(m).as_ref());
        Ok(())
    })
}

/// Publishes the loaned frame; `*sequence` (may be NULL) receives its sequence number.
///
/// # Safety
/// `client` must be a live handle; `sequence` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn nexo_client_publish(
    client: *mut nexo_client,
    capture_us: u64,
    lidar_count: usize,
    sequence: *mut u64,
) -> nexo_status {
    boundary(|| {
        let c = client_mut(client)?;
        if lidar_count > c.max_points {
            return Err(Fail::Invalid(format!(
                "lidar_count {lidar_count} exceeds the capacity {}",
                c.max_points
            )));
        }
        let l = c
            .loan
            .take()
            .ok_or_else(|| Fail::Invalid("no frame is loaned".into()))?;
        let seq = c
            .inner
            .publish(l, capture_us, lidar_count)
            .map_err(|e| Fail::Ipc(e.to_string()))?;
        if !sequence.is_null() {
            // SAFETY: non-null, writable.
            unsafe { *sequence = seq };
        }
        Ok(())
    })
}

/// Receives the next depth sample (a previous one is released first). `timeout_us`: < 0
/// waits forever, 0 does not wait. Returns NEXO_STATUS_TIMEOUT when nothing arrived.
///
/// # Safety
/// `client` must be a live handle; `view` writable.
#[no_mangle]
pub unsafe extern "C" fn nexo_client_receive_depth(
    client: *mut nexo_client,
    timeout_us: i64,
    view: *mut nexo_depth_view,
) -> nexo_status {
    boundary(|| {
        let c = client_mut(client)?;
        if view.is_null() {
            return Err(Fail::Null("view"));
        }
        c.held = None;
        let timeout = match timeout_us {
            t if t < 0 => Some(Duration::from_secs(u32::MAX as u64)),
            0 => None,
            t => Some(Duration::from_micros(t as u64)),
        };
        let s = c
            .inner
            .receive_depth(timeout)
            .map_err(|e| Fail::Ipc(e.to_string()))?
            .ok_or(Fail::Timeout)?;
        let d = s.depth();
        let v = nexo_depth_view {
            header: *s.header(),
            depth: if d.is_empty() {
                std::ptr::null()
            } else {
                d.as_ptr()
            },
            confidence: if d.is_empty() {
                std::ptr::null()
            } else {
                s.confidence().as_ptr()
            },
            len: d.len(),
        };
        c.held = Some(s);
        // SAFETY: non-null, writable.
        unsafe { view.write(v) };
        Ok(())
    })
}

/// Releases the depth sample of the last receive (its pointers become invalid).
///
/// # Safety
/// `client` must be a live handle.
#[no_mangle]
pub unsafe extern "C" fn nexo_client_release(client: *mut nexo_client) -> nexo_status {
    boundary(|| {
        client_mut(client)?.held = None;
        Ok(())
    })
}

/// Sends a new calibration to the sidecar (applied before its next frame).
///
/// # Safety
/// `client` must be a live handle; `cameras` must point to `count` cameras.
#[no_mangle]
pub unsafe extern "C" fn nexo_client_send_calibration(
    client: *mut nexo_client,
    cameras: *const nexo_camera,
    count: usize,
) -> nexo_status {
    boundary(|| {
        let c = client_mut(client)?;
        let rig = rig_from_c(cameras, count, c.camera_stride)?;
        c.inner
            .send_calibration(&rig)
            .map_err(|e| Fail::Ipc(e.to_string()))?;
        Ok(())
    })
}
