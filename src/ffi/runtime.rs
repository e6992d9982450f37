//! `nexo_runtime_*`: the runtime behind an opaque handle.

use std::ffi::{c_char, CStr};
use std::path::PathBuf;
use std::sync::Arc;

use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use super::types::*;
use super::{boundary, nexo_status, Fail};
use crate::calib::{resolve_rig, Camera, Rig, MAX_CAMERAS};
use crate::model::{ModelSource, Precision};
use crate::runtime::{
    CameraImage, DepthOut, ErpeMode, FrameView, PixelFormat, Runtime, RuntimeConfig,
};

/// An opaque runtime.
pub struct nexo_runtime {
    inner: Runtime,
    /// `sizeof(nexo_camera)` of the caller that created it (see `camera_struct_size`).
    camera_stride: usize,
}

pub(crate) fn cstr<'a>(p: *const c_char, what: &str) -> Result<Option<&'a str>, Fail> {
    if p.is_null() {
        return Ok(None);
    }
    // SAFETY: non-null; the caller guarantees a NUL-terminated string that outlives the call.
    let s = unsafe { CStr::from_ptr(p) };
    s.to_str()
        .map(Some)
        .map_err(|_| Fail::Invalid(format!("{what} is not valid UTF-8")))
}

fn camera_from_c(i: usize, c: &nexo_camera) -> Result<Camera, Fail> {
    let bytes: Vec<u8> = c.name.iter().map(|&b| b as u8).collect();
    let end = bytes
        .iter()
        .position(|&b| b == 0)
        .ok_or_else(|| Fail::Invalid(format!("camera {i}: name is not NUL-terminated")))?;
    let name = std::str::from_utf8(&bytes[..end])
        .map_err(|_| Fail::Invalid(format!("camera {i}: name is not UTF-8")))?;
    let q = Quaternion::new(c.rotation[0], c.rotation[1], c.rotation[2], c.rotation[3]);
    let (qn, finite) = (q.norm(), q.coords.iter().all(|v| v.is_finite()));
    if !finite || (qn - 1.0).abs() > 1e-3 {
        return Err(Fail::Nexo(crate::Error::Calibration(if finite {
            crate::calib::CalibError::QuaternionNorm {
                camera: name.into(),
                norm: qn,
            }
        } else {
            crate::calib::CalibError::NonFinite {
                camera: name.into(),
                field: "rotation",
                value: f64::NAN,
            }
        })));
    }
    Ok(Camera {
        name: name.to_string(),
        width: c.width,
        height: c.height,
        fx: c.fx,
        fy: c.fy,
        cx: c.cx,
        cy: c.cy,
        rotation: UnitQuaternion::from_quaternion(q).to_rotation_matrix(),
        translation: Vector3::from(c.translation),
        lens: crate::calib::lens_from_c(name, c.distortion_model, &c.distortion)
            .map_err(crate::Error::from)?,
    })
}

/// Checks a caller's `sizeof(nexo_camera)`: the layout without lens fields or this one.
pub(crate) fn camera_stride(size: usize) -> Result<usize, Fail> {
    if size == NEXO_CAMERA_V1_SIZE || size == std::mem::size_of::<nexo_camera>() {
        Ok(size)
    } else {
        Err(Fail::Invalid(format!(
            "camera_struct_size {size} is not sizeof(nexo_camera) ({}) nor the layout before \
             lens fields ({NEXO_CAMERA_V1_SIZE})",
            std::mem::size_of::<nexo_camera>()
        )))
    }
}

/// Camera `i` of a caller's array whose elements are `stride` bytes (an older, shorter
/// layout gets the lens fields' defaults: a pinhole).
fn camera_at(cameras: *const nexo_camera, i: usize, stride: usize) -> nexo_camera {
    let mut c = nexo_camera {
        name: [0; NEXO_CAMERA_NAME_LEN],
        width: 0,
        height: 0,
        fx: 0.0,
        fy: 0.0,
        cx: 0.0,
        cy: 0.0,
        rotation: [0.0; 4],
        translation: [0.0; 3],
        distortion_model: 0,
        reserved: 0,
        distortion: [0.0; 8],
    };
    let n = stride.min(std::mem::size_of::<nexo_camera>());
    // SAFETY: the caller guarantees `count` elements of `stride` bytes from `cameras` (i <
    // count, checked by the caller of this function); `c` is a valid destination of at least
    // `n` bytes; the older layout is a prefix of this one.
    unsafe {
        std::ptr::copy_nonoverlapping(
            cameras.cast::<u8>().add(i * stride),
            (&mut c as *mut nexo_camera).cast::<u8>(),
            n,
        )
    };
    c
}

pub(crate) fn rig_from_c(
    cameras: *const nexo_camera,
    count: usize,
    stride: usize,
) -> Result<Rig, Fail> {
    if cameras.is_null() {
        return Err(Fail::Null("cameras"));
    }
    if count == 0 || count > MAX_CAMERAS {
        return Err(Fail::Invalid(format!(
            "camera_count {count} must be in 1..={MAX_CAMERAS}"
        )));
    }
    let cams = (0..count)
        .map(|i| camera_from_c(i, &camera_at(cameras, i, stride)))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Rig::new(cams).map_err(crate::Error::from)?)
}

fn defaults() -> nexo_runtime_config {
    let d = RuntimeConfig::default();
    nexo_runtime_config {
        struct_size: std::mem::size_of::<nexo_runtime_config>(),
        model_path: std::ptr::null(),
        erpe_mlp_path: std::ptr::null(),
        rig: std::ptr::null(),
        cameras: std::ptr::null(),
        camera_count: 0,
        precision: nexo_precision::F32 as u32,
        threads: d.threads as u32,
        pin_core: -1,
        erpe_mode: nexo_erpe_mode::Input as u32,
        pool_bytes: d.pool_bytes,
        native_output: d.native_output as u32,
        warmup_frames: d.warmup_frames as u32,
        model_data: std::ptr::null(),
        model_len: 0,
        erpe_mlp_data: std::ptr::null(),
        erpe_mlp_len: 0,
        pin_cores: std::ptr::null(),
        pin_core_count: 0,
        camera_struct_size: std::mem::size_of::<nexo_camera>(),
        frozen_after: d.frozen_after,
        mask_frozen: d.mask_frozen as u32,
        temporal: d.temporal as u32,
        past_sweeps: d.past_sweeps as u32,
    }
}

/// The pin list of a config: `pin_core` or `pin_cores`, never both.
fn pin_list(c: &nexo_runtime_config) -> Result<Vec<usize>, Fail> {
    if c.pin_core < -1 {
        return Err(Fail::Invalid(format!(
            "pin_core {} must be a core number or -1",
            c.pin_core
        )));
    }
    if c.pin_core_count == 0 {
        return Ok((c.pin_core >= 0)
            .then_some(c.pin_core as usize)
            .into_iter()
            .collect());
    }
    if c.pin_cores.is_null() {
        return Err(Fail::Null("pin_cores"));
    }
    if c.pin_core >= 0 {
        return Err(Fail::Invalid(
            "both pin_core and pin_cores are set: give one".into(),
        ));
    }
    if c.pin_core_count > MAX_PIN_CORES {
        return Err(Fail::Invalid(format!(
            "pin_core_count {} is more than {MAX_PIN_CORES}",
            c.pin_core_count
        )));
    }
    // SAFETY: non-null; the caller guarantees `pin_core_count` (≤ MAX_PIN_CORES) values.
    let cores = unsafe { std::slice::from_raw_parts(c.pin_cores, c.pin_core_count) };
    Ok(cores.iter().map(|&c| c as usize).collect())
}

/// Most entries a pin list may have (more than any core count `threads` may take).
const MAX_PIN_CORES: usize = 1024;

/// A model given as bytes in the config: `None` when `data` is NULL and `len` 0; a typed
/// model error for a NULL pointer with a length or an empty buffer.
fn model_bytes(data: *const u8, len: usize, what: &str) -> Result<Option<Arc<[u8]>>, Fail> {
    let refuse = |reason: String| {
        Fail::Nexo(crate::Error::Model {
            path: format!("<memory {what}>"),
            reason,
        })
    };
    match (data.is_null(), len) {
        (true, 0) => Ok(None),
        (true, n) => Err(refuse(format!("{what}_data is NULL with {what}_len {n}"))),
        (false, 0) => Err(refuse(format!("{what}_len is 0"))),
        (false, n) if n > isize::MAX as usize => {
            Err(refuse(format!("{what}_len {n} is too large")))
        }
        // SAFETY: non-null; the caller guarantees `n` readable bytes for the call; n ≤
        // isize::MAX. They are copied before the call returns.
        (false, n) => Ok(Some(Arc::from(unsafe {
            std::slice::from_raw_parts(data, n)
        }))),
    }
}

/// Fills `config` with the defaults (embedded f32 model, 1 thread, input ERPE, 1 GiB pool,
/// native output, 2 warm-up frames) and sets `struct_size`.
///
/// # Safety
/// `config` must be NULL or point to a writable `nexo_runtime_config`.
#[no_mangle]
pub unsafe extern "C" fn nexo_runtime_config_init(config: *mut nexo_runtime_config) -> nexo_status {
    boundary(|| {
        if config.is_null() {
            return Err(Fail::Null("config"));
        }
        // SAFETY: non-null and writable (caller contract).
        unsafe { config.write(defaults()) };
        Ok(())
    })
}

/// Reads a caller's versioned struct (`struct_size` first) over `defaults`: fields past the
/// size the caller knows keep their defaults. Returns the caller's size and the struct.
pub(crate) fn read_versioned<T: Copy>(p: *const T, defaults: T) -> Result<(usize, T), Fail> {
    // SAFETY: non-null (checked by the callers); every versioned struct starts with its
    // `struct_size`, which every version has.
    let size = unsafe { p.cast::<usize>().read_unaligned() };
    if size < std::mem::size_of::<usize>() {
        return Err(Fail::Invalid(format!(
            "struct_size {size} is too small: call the struct's _init function"
        )));
    }
    let mut out = defaults;
    let n = size.min(std::mem::size_of::<T>());
    // SAFETY: the caller's struct has at least `n` readable bytes (its struct_size, capped
    // at ours); `out` is a valid destination of size_of::<T>() ≥ n bytes; the layouts of a
    // struct's versions share their prefix and T is plain data.
    unsafe { std::ptr::copy_nonoverlapping(p.cast::<u8>(), (&mut out as *mut T).cast::<u8>(), n) };
    Ok((size, out))
}

/// Reads the caller's config honouring its `struct_size`: fields it does not have keep
/// their defaults.
fn read_config(config: *const nexo_runtime_config) -> Result<nexo_runtime_config, Fail> {
    let (size, mut out) = read_versioned(config, defaults())?;
    if size < std::mem::offset_of!(nexo_runtime_config, camera_struct_size) + 8 {
        // A caller from before the lens fields: its cameras are the shorter struct.
        out.camera_struct_size = NEXO_CAMERA_V1_SIZE;
    }
    out.struct_size = std::mem::size_of::<nexo_runtime_config>();
    Ok(out)
}

/// Creates a runtime: loads and validates the model, prepares the rig's calibration,
/// reserves and prefaults memory, warms up. `*out` is written only on success.
///
/// # Safety
/// `config` must point to an initialized `nexo_runtime_config` whose pointers are valid
/// for the call; `out` must point to a writable pointer.
#[no_mangle]
pub unsafe extern "C" fn nexo_runtime_new(
    config: *const nexo_runtime_config,
    out: *mut *mut nexo_runtime,
) -> nexo_status {
    boundary(|| {
        if config.is_null() {
            return Err(Fail::Null("config"));
        }
        if out.is_null() {
            return Err(Fail::Null("out"));
        }
        let c = read_config(config)?;
        let precision = match c.precision {
            x if x == nexo_precision::F32 as u32 => Precision::F32,
            x if x == nexo_precision::Int8 as u32 => Precision::Int8,
            x => {
                return Err(Fail::Invalid(format!(
                    "precision {x} is not a nexo_precision"
                )))
            }
        };
        let network_bytes = model_bytes(c.model_data, c.model_len, "model")?;
        let erpe_bytes = model_bytes(c.erpe_mlp_data, c.erpe_mlp_len, "erpe_mlp")?;
        let model_path = cstr(c.model_path, "model_path")?;
        let erpe_path = cstr(c.erpe_mlp_path, "erpe_mlp_path")?;
        if network_bytes.is_some() && model_path.is_some() {
            return Err(Fail::Invalid(
                "both model_data and model_path are set: give one".into(),
            ));
        }
        if erpe_bytes.is_some() && erpe_path.is_some() {
            return Err(Fail::Invalid(
                "both erpe_mlp_data and erpe_mlp_path are set: give one".into(),
            ));
        }
        let read = |p: &str| -> Result<Arc<[u8]>, Fail> {
            std::fs::read(p).map(Arc::from).map_err(|e| {
                Fail::Nexo(crate::Error::Model {
                    path: p.into(),
                    reason: e.to_string(),
                })
            })
        };
        let source = match (network_bytes, model_path, erpe_bytes, erpe_path) {
            (None, None, None, None) => ModelSource::Embedded(precision),
            (None, None, _, _) => {
                return Err(Fail::Invalid(
                    "an ERPE MLP was given without a network (model_data or model_path)".into(),
                ))
            }
            // Both from files: the ERPE MLP defaults to `erpe_mlp.onnx` beside the network.
            (None, Some(p), None, e) => {
                let network = PathBuf::from(p);
                let erpe_mlp = match e {
                    Some(m) => PathBuf::from(m),
                    None => network.with_file_name("erpe_mlp.onnx"),
                };
                ModelSource::Files { network, erpe_mlp }
            }
            // Any of them from memory: the ERPE MLP is the embedded one unless given.
            (net, p, e, ep) => ModelSource::Bytes {
                network: match net {
                    Some(b) => b,
                    None => read(p.ok_or(Fail::Null("model_path"))?)?,
                },
                erpe_mlp: match (e, ep) {
                    (Some(b), _) => Some(b),
                    (None, Some(p)) => Some(read(p)?),
                    (None, None) => None,
                },
            },
        };
        let stride = camera_stride(c.camera_struct_size)?;
        let rig = if !c.cameras.is_null() {
            rig_from_c(c.cameras, c.camera_count, stride)?
        } else {
            match cstr(c.rig, "rig")? {
                Some(spec) => resolve_rig(spec).map_err(crate::Error::from)?,
                None => return Err(Fail::Null("config.cameras and config.rig")),
            }
        };
        let d = RuntimeConfig::default();
        let cfg = RuntimeConfig {
            threads: c.threads as usize,
            pin: pin_list(&c)?,
            erpe_mode: match c.erpe_mode {
                x if x == nexo_erpe_mode::Input as u32 => ErpeMode::Input,
                x if x == nexo_erpe_mode::Baked as u32 => ErpeMode::Baked,
                x => {
                    return Err(Fail::Invalid(format!(
                        "erpe_mode {x} is not a nexo_erpe_mode"
                    )))
                }
            },
            pool_bytes: if c.pool_bytes == 0 {
                d.pool_bytes
            } else {
                c.pool_bytes
            },
            native_output: c.native_output != 0,
            warmup_frames: c.warmup_frames as usize,
            frozen_after: c.frozen_after,
            mask_frozen: c.mask_frozen != 0,
            temporal: c.temporal != 0,
            past_sweeps: c.past_sweeps as usize,
            ..d
        };
        let rt = Runtime::new(&source, &rig, cfg)?;
        let handle = Box::into_raw(Box::new(nexo_runtime {
            inner: rt,
            camera_stride: stride,
        }));
        // SAFETY: `out` is non-null and writable (caller contract).
        unsafe { *out = handle };
        Ok(())
    })
}

/// Frees a runtime; NULL is accepted and ignored.
///
/// # Safety
/// `runtime` must be NULL or a pointer from `nexo_runtime_new` not yet freed.
#[no_mangle]
pub unsafe extern "C" fn nexo_runtime_free(runtime: *mut nexo_runtime) {
    let _ = boundary(|| {
        if !runtime.is_null() {
            // SAFETY: created by Box::into_raw in nexo_runtime_new, freed once (contract).
            drop(unsafe { Box::from_raw(runtime) });
        }
        Ok(())
    });
}

fn runtime_mut<'a>(rt: *mut nexo_runtime) -> Result<&'a mut Runtime, Fail> {
    if rt.is_null() {
        return Err(Fail::Null("runtime"));
    }
    // SAFETY: non-null handle from nexo_runtime_new, not used concurrently (contract).
    Ok(unsafe { &mut (*rt).inner })
}

/// Static information: camera count, input size, output lengths.
///
/// # Safety
/// `runtime` must be a live handle; `info` must point to a writable `nexo_runtime_info`.
#[no_mangle]
pub unsafe extern "C" fn nexo_runtime_get_info(
    runtime: *const nexo_runtime,
    info: *mut nexo_runtime_info,
) -> nexo_status {
    boundary(|| {
        if runtime.is_null() {
            return Err(Fail::Null("runtime"));
        }
        if info.is_null() {
            return Err(Fail::Null("info"));
        }
        // SAFETY: live handle (contract), only read.
        let rt = unsafe { &(*runtime).inner };
        let i = rt.info();
        let v = nexo_runtime_info {
            camera_count: i.cameras,
            input_width: i.input_width,
            input_height: i.input_height,
            output_len: rt.output_len(),
            native_output_len: rt.native_output_len(),
            anchors_per_camera: i.anchors as u32,
            calibration_generation: rt.calibration().generation,
        };
        // SAFETY: non-null and writable (contract).
        unsafe { info.write(v) };
        Ok(())
    })
}

/// The calibration of camera `index` (rig order) in use: name, native size, intrinsics,
/// extrinsic.
///
/// # Safety
/// `runtime` must be a live handle; `camera` must point to a writable `nexo_camera`.
#[no_mangle]
pub unsafe extern "C" fn nexo_runtime_camera(
    runtime: *const nexo_runtime,
    index: usize,
    camera: *mut nexo_camera,
) -> nexo_status {
    boundary(|| {
        if runtime.is_null() {
            return Err(Fail::Null("runtime"));
        }
        if camera.is_null() {
            return Err(Fail::Null("camera"));
        }
        // SAFETY: live handle (contract), only read.
        let handle = unsafe { &*runtime };
        let rig = &handle.inner.calibration().rig;
        let c = rig.cameras.get(index).ok_or_else(|| {
            Fail::Invalid(format!("camera index {index} out of 0..{}", rig.len()))
        })?;
        let v = nexo_camera::from(c);
        // A caller with the layout before lens fields gets that prefix only.
        // SAFETY: non-null and writable for the caller's struct size (contract), which is
        // `camera_stride` ≤ size_of::<nexo_camera>() bytes.
        unsafe {
            std::ptr::copy_nonoverlapping(
                (&v as *const nexo_camera).cast::<u8>(),
                camera.cast::<u8>(),
                handle.camera_stride,
            )
        };
        Ok(())
    })
}

/// Replaces the calibration (same camera count and image sizes) before the next frame.
/// A refused calibration leaves the current one in place.
///
/// # Safety
/// `runtime` must be a live handle; `cameras` must point to `count` cameras.
#[no_mangle]
pub unsafe extern "C" fn nexo_runtime_set_calibration(
    runtime: *mut nexo_runtime,
    cameras: *const nexo_camera,
    count: usize,
) -> nexo_status {
    boundary(|| {
        if runtime.is_null() {
            return Err(Fail::Null("runtime"));
        }
        // SAFETY: non-null handle from nexo_runtime_new, not used concurrently (contract).
        let stride = unsafe { (*runtime).camera_stride };
        let rig = rig_from_c(cameras, count, stride)?;
        runtime_mut(runtime)?.set_calibration(&rig)?;
        Ok(())
    })
}

/// Like `nexo_runtime_set_calibration`, from a rig TOML file or shipped rig name.
///
/// # Safety
/// `runtime` must be a live handle; `rig` a NUL-terminated string.
#[no_mangle]
pub unsafe extern "C" fn nexo_runtime_set_calibration_file(
    runtime: *mut nexo_runtime,
    rig: *const c_char,
) -> nexo_status {
    boundary(|| {
        let rt = runtime_mut(runtime)?;
        let spec = cstr(rig, "rig")?.ok_or(Fail::Null("rig"))?;
        let rig = resolve_rig(spec).map_err(crate::Error::from)?;
        rt.set_calibration(&rig)?;
        Ok(())
    })
}

fn image_view<'a>(i: usize, img: &nexo_image) -> Result<CameraImage<'a>, Fail> {
    // A missing camera: `data == NULL` and a zero size (nothing else means missing).
    if img.data.is_null() && img.width == 0 && img.height == 0 {
        return Ok(CameraImage::missing());
    }
    if img.data.is_null() {
        return Err(Fail::Null("frame image data"));
    }
    let row = (img.width as usize)
        .checked_mul(3)
        .ok_or_else(|| Fail::Invalid(format!("image {i}: width overflows")))?;
    if img.width == 0 || img.height == 0 {
        return Err(Fail::Nexo(crate::Error::Shape(format!(
            "image {i}: zero size {}x{}",
            img.width, img.height
        ))));
    }
    if img.stride < row {
        return Err(Fail::Nexo(crate::Error::Shape(format!(
            "image {i}: stride {} below 3·width = {row}",
            img.stride
        ))));
    }
    let len = img
        .stride
        .checked_mul(img.height as usize - 1)
        .and_then(|x| x.checked_add(row))
        .filter(|&n| n <= isize::MAX as usize)
        .ok_or_else(|| Fail::Invalid(format!("image {i}: stride × height overflows")))?;
    // SAFETY: non-null; the caller guarantees `stride·(height−1) + 3·width` readable bytes
    // that stay valid and unmodified for the call; len ≤ isize::MAX.
    let data = unsafe { std::slice::from_raw_parts(img.data, len) };
    let format = match img.format {
        x if x == nexo_pixel_format::Rgb8 as u32 => PixelFormat::Rgb8,
        x if x == nexo_pixel_format::Bgr8 as u32 => PixelFormat::Bgr8,
        x => {
            return Err(Fail::Invalid(format!(
                "image {i}: format {x} is not a nexo_pixel_format"
            )))
        }
    };
    Ok(CameraImage {
        data,
        width: img.width,
        height: img.height,
        stride: img.stride,
        format,
        state: crate::runtime::CameraState::Present,
    })
}

fn out_slice<'a>(
    p: *mut f32,
    cap: usize,
    what: &'static str,
) -> Result<Option<&'a mut [f32]>, Fail> {
    if p.is_null() {
        return Ok(None);
    }
    if cap > isize::MAX as usize / 4 {
        return Err(Fail::Invalid(format!("{what} capacity {cap} is too large")));
    }
    // SAFETY: non-null; the caller guarantees `cap` writable floats not aliased during the
    // call.
    Ok(Some(unsafe { std::slice::from_raw_parts_mut(p, cap) }))
}

/// What became of each camera in the last frame `runtime` inferred (or refused with
/// `NEXO_STATUS_NO_CAMERAS`): `status[i]` (rig order) receives a `nexo_camera_status`
/// value — 0 used, 1 missing (masked: depth NaN, confidence 0), 2 frozen (its image repeated `frozen_after` frames; used), 3 frozen and
/// masked. `*written` (may be NULL) receives the camera count. `len` below the camera count
/// is `NEXO_STATUS_CAPACITY` and writes nothing.
///
/// # Safety
/// `runtime` must be a live handle; `status` must point to `len` writable `uint32_t`.
#[no_mangle]
pub unsafe extern "C" fn nexo_runtime_camera_status(
    runtime: *const nexo_runtime,
    status: *mut u32,
    len: usize,
    written: *mut usize,
) -> nexo_status {
    boundary(|| {
        if runtime.is_null() {
            return Err(Fail::Null("runtime"));
        }
        if status.is_null() {
            return Err(Fail::Null("status"));
        }
        // SAFETY: non-null live handle (contract), only read.
        let rt = unsafe { &(*runtime).inner };
        let st = rt.last_camera_status();
        if len < st.len() {
            return Err(Fail::Nexo(crate::Error::Capacity {
                what: "camera statuses",
                needed: st.len(),
                got: len,
            }));
        }
        // SAFETY: non-null; the caller guarantees `len` ≥ st.len() writable u32.
        let out = unsafe { std::slice::from_raw_parts_mut(status, st.len()) };
        for (o, s) in out.iter_mut().zip(st) {
            *o = *s as u32;
        }
        if !written.is_null() {
            // SAFETY: non-null, writable (contract).
            unsafe { *written = st.len() };
        }
        Ok(())
    })
}

/// Infers one frame into the caller's buffers; `stats` (may be NULL) receives the frame's
/// figures. Outputs are written only on success; a rejected frame changes nothing and
/// the runtime stays usable. Makes no heap allocation after warm-up.
///
/// # Safety
/// `runtime` must be a live handle; `frame` and `out` must point to valid structs whose
/// pointers and sizes describe readable (inputs) and writable (outputs) memory; `stats`
/// must be NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn nexo_runtime_infer(
    runtime: *mut nexo_runtime,
    frame: *const nexo_frame,
    out: *const nexo_depth_out,
    stats: *mut nexo_frame_stats,
) -> nexo_status {
    // SAFETY: forwarded under this function's contract; no extension.
    unsafe { nexo_runtime_infer_ext(runtime, frame, std::ptr::null(), out, stats) }
}

/// Fills `ext` with the defaults (no pose) and sets `struct_size`.
///
/// # Safety
/// `ext` must be NULL or point to a writable `nexo_frame_ext`.
#[no_mangle]
pub unsafe extern "C" fn nexo_frame_ext_init(ext: *mut nexo_frame_ext) -> nexo_status {
    boundary(|| {
        if ext.is_null() {
            return Err(Fail::Null("ext"));
        }
        // SAFETY: non-null and writable (caller contract).
        unsafe { ext.write(frame_ext_defaults()) };
        Ok(())
    })
}

fn frame_ext_defaults() -> nexo_frame_ext {
    nexo_frame_ext {
        struct_size: std::mem::size_of::<nexo_frame_ext>(),
        world_to_ego: std::ptr::null(),
    }
}

/// The pose of a frame extension (NULL: none).
fn ext_pose(ext: *const nexo_frame_ext) -> Result<Option<crate::runtime::EgoPose>, Fail> {
    if ext.is_null() {
        return Ok(None);
    }
    let (_, e) = read_versioned(ext, frame_ext_defaults())?;
    if e.world_to_ego.is_null() {
        return Ok(None);
    }
    // SAFETY: non-null; the caller guarantees 16 readable doubles for the call.
    let m = unsafe { std::slice::from_raw_parts(e.world_to_ego, 16) };
    Ok(crate::runtime::EgoPose::from_row_major(m))
}

/// `nexo_runtime_infer` with per-frame inputs beyond `nexo_frame`: `ext` (may be NULL)
/// carries the ego pose a streaming network needs to use the previous frame.
///
/// # Safety
/// As `nexo_runtime_infer`; `ext` must be NULL or point to an initialized
/// `nexo_frame_ext` whose pointers are valid for the call.
#[no_mangle]
pub unsafe extern "C" fn nexo_runtime_infer_ext(
    runtime: *mut nexo_runtime,
    frame: *const nexo_frame,
    ext: *const nexo_frame_ext,
    out: *const nexo_depth_out,
    stats: *mut nexo_frame_stats,
) -> nexo_status {
    boundary(|| {
        // The frame's pointers and sizes are checked before the handle is touched, so
        // the checks can run (under Miri too) without a model.
        if frame.is_null() {
            return Err(Fail::Null("frame"));
        }
        if out.is_null() {
            return Err(Fail::Null("out"));
        }
        // SAFETY: non-null structs (contract).
        let (f, o) = unsafe { (&*frame, &*out) };
        if f.image_count > MAX_CAMERAS {
            return Err(Fail::Nexo(crate::Error::Shape(format!(
                "frame has {} images, more than {MAX_CAMERAS}",
                f.image_count
            ))));
        }
        if f.images.is_null() && f.image_count > 0 {
            return Err(Fail::Null("frame.images"));
        }
        let mut cams: heapless::Vec<CameraImage<'_>, MAX_CAMERAS> = heapless::Vec::new();
        if f.image_count > 0 {
            // SAFETY: non-null; the caller guarantees `image_count` (≤ MAX_CAMERAS) images.
            let imgs = unsafe { std::slice::from_raw_parts(f.images, f.image_count) };
            for (i, img) in imgs.iter().enumerate() {
                let _ = cams.push(image_view(i, img)?);
            }
        }
        if f.lidar_stride < 3 {
            return Err(Fail::Nexo(crate::Error::Shape(format!(
                "lidar_stride {} is below 3",
                f.lidar_stride
            ))));
        }
        let lidar: &[f32] = if f.lidar_count == 0 {
            &[]
        } else {
            if f.lidar.is_null() {
                return Err(Fail::Null("frame.lidar"));
            }
            let n = f
                .lidar_count
                .checked_mul(f.lidar_stride)
                .filter(|&n| n <= isize::MAX as usize / 4)
                .ok_or_else(|| Fail::Invalid("lidar_count × lidar_stride overflows".into()))?;
            // SAFETY: non-null; the caller guarantees `lidar_count · lidar_stride` floats.
            unsafe { std::slice::from_raw_parts(f.lidar, n) }
        };
        if o.depth.is_null() {
            return Err(Fail::Null("out.depth"));
        }
        let depth =
            out_slice(o.depth, o.depth_capacity, "depth")?.ok_or(Fail::Null("out.depth"))?;
        let confidence = out_slice(o.confidence, o.confidence_capacity, "confidence")?;
        let native_depth = out_slice(o.native_depth, o.native_capacity, "native_depth")?;
        let ego_pose = ext_pose(ext)?;
        let rt = runtime_mut(runtime)?;
        let view = FrameView {
            cameras: &cams,
            lidar,
            lidar_stride: f.lidar_stride,
            timestamp_us: f.timestamp_us,
            ego_pose,
        };
        let st = rt.infer(
            &view,
            DepthOut {
                depth,
                confidence,
                native_depth,
            },
        )?;
        if !stats.is_null() {
            let s = nexo_frame_stats {
                sequence: st.sequence,
                timestamp_us: st.timestamp_us,
                calibration_generation: st.calibration_generation,
                preprocess_ns: st.preprocess_ns,
                anchors_ns: st.anchors_ns,
                inference_ns: st.inference_ns,
                postprocess_ns: st.postprocess_ns,
                total_ns: st.total_ns,
                lidar_points: st.anchors.points,
                lidar_nonfinite: st.anchors.nonfinite,
                lidar_dropped: st.lidar_dropped,
                anchors_selected: st.anchors.selected,
                allocations_nexo: st.allocations.own,
                allocations_tract: st.allocations.tract,
                allocations_system: st.allocations.system,
                minor_faults: st.minor_faults,
            };
            // SAFETY: non-null and writable (contract).
            unsafe { stats.write(s) };
        }
        Ok(())
    })
}

/// Forgets a streaming network's past: the next frame runs as a reset frame
/// (`NEXO_STREAM_STATUS_REQUESTED`). A no-op for a single-frame network.
///
/// # Safety
/// `runtime` must be a live handle not used by another thread during the call.
#[no_mangle]
pub unsafe extern "C" fn nexo_runtime_reset_stream(runtime: *mut nexo_runtime) -> nexo_status {
    boundary(|| {
        runtime_mut(runtime)?.reset_stream();
        Ok(())
    })
}

/// The streaming state: `*status` (may be NULL) receives the `nexo_stream_status` of the
/// last frame inferred (`NEXO_STREAM_STATUS_NOT_STREAMING` for a single-frame network or
/// before the first frame), `*frames_with_past` and `*reset_frames` (may be NULL) the
/// counts since start-up, `*past_bytes` (may be NULL) the memory the past takes, reserved at
/// start-up: the cached tokens and pose-aware inputs, and the past LiDAR sweeps
/// (`nexo_runtime_config::past_sweeps` of them).
///
/// # Safety
/// `runtime` must be a live handle; the out pointers NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn nexo_runtime_stream_status(
    runtime: *const nexo_runtime,
    status: *mut u32,
    frames_with_past: *mut u64,
    reset_frames: *mut u64,
    past_bytes: *mut usize,
) -> nexo_status {
    boundary(|| {
        if runtime.is_null() {
            return Err(Fail::Null("runtime"));
        }
        // SAFETY: non-null live handle (contract), only read.
        let rt = unsafe { &(*runtime).inner };
        let c = rt.stream_counters();
        let past = c.get(crate::runtime::StreamStatus::Past);
        let resets =
            c.frames.iter().sum::<u64>() - past - c.get(crate::runtime::StreamStatus::NotStreaming);
        // SAFETY: each pointer is NULL or writable (contract).
        unsafe {
            if !status.is_null() {
                *status = rt.last_stream_status() as u32;
            }
            if !frames_with_past.is_null() {
                *frames_with_past = past;
            }
            if !reset_frames.is_null() {
                *reset_frames = resets;
            }
            if !past_bytes.is_null() {
                let info = rt.info();
                *past_bytes = info.past_bytes + info.past_sweep_bytes;
            }
        }
        Ok(())
    })
}
