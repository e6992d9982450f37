//! What each fuzz target checks, shared by the cargo-fuzz targets (`fuzz/fuzz_targets/`) and
//! by `tests/fuzz_corpora.rs`, which replays the committed corpora and crash reproducers in
//! the README's test command. A check returns whether the input was accepted, or panics; libFuzzer reports a panic
//! (and AddressSanitizer an out-of-bounds access) as a crash.
//!
//! Only `std`, `nexo` and `serde_json` are used here, so both crates can `#[path]`-include
//! this file.

#![allow(dead_code)]

use std::ffi::CStr;
use std::path::Path;

use nexo::calib::{nuscenes, parse_rig_toml, rig_to_toml, ros};
use nexo::ffi::*;
use nexo::ipc::nexo_frame_header;

/// Reads little-endian numbers from the fuzzer's bytes; zeros once they run out.
pub struct Bytes<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Bytes<'a> {
    pub fn new(data: &'a [u8]) -> Self {
        Bytes { data, pos: 0 }
    }
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut out = [0u8; N];
        for b in out.iter_mut() {
            if let Some(&x) = self.data.get(self.pos) {
                *b = x;
            }
            self.pos += 1;
        }
        out
    }
    pub fn u8(&mut self) -> u8 {
        self.take::<1>()[0]
    }
    pub fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.take())
    }
    pub fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    pub fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take())
    }
    pub fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.take())
    }
    pub fn rest(&self) -> &'a [u8] {
        &self.data[self.pos.min(self.data.len())..]
    }
}

/// A rig as nuScenes `calibrated_sensor.json` and `sensor.json` texts (one camera per
/// channel): the seeds of `nuscenes_tables` and the mutation test's starting point.
pub fn nuscenes_json(rig: &nexo::calib::Rig) -> (String, String) {
    let calib: Vec<_> = rig
        .cameras
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let q = c.quaternion();
            serde_json::json!({"token": format!("c{i}"), "sensor_token": format!("s{i}"),
                "translation": [c.translation.x, c.translation.y, c.translation.z],
                "rotation": [q.w, q.i, q.j, q.k],
                "camera_intrinsic": [[c.fx, 0.0, c.cx], [0.0, c.fy, c.cy], [0.0, 0.0, 1.0]]})
        })
        .collect();
    let sensors: Vec<_> = rig
        .cameras
        .iter()
        .enumerate()
        .map(|(i, c)| serde_json::json!({"token": format!("s{i}"), "channel": c.name, "modality": "camera"}))
        .collect();
    (
        serde_json::Value::from(calib).to_string(),
        serde_json::Value::from(sensors).to_string(),
    )
}

/// Splits at the first NUL byte: two texts for the importers that take two files.
fn two_texts(data: &[u8]) -> (String, String) {
    let at = data.iter().position(|&b| b == 0).unwrap_or(data.len());
    let b = data.get(at + 1..).unwrap_or(&[]);
    (
        String::from_utf8_lossy(&data[..at]).into_owned(),
        String::from_utf8_lossy(b).into_owned(),
    )
}

/// Rig TOML: a typed error, or a rig that validates and survives a write → parse round trip
/// with the same cameras.
pub fn rig_toml(data: &[u8]) -> bool {
    let Ok(text) = std::str::from_utf8(data) else {
        return false;
    };
    match parse_rig_toml(text) {
        Ok(rig) => {
            rig.validate().expect("an accepted rig validates");
            let again = parse_rig_toml(&rig_to_toml(&rig)).expect("a written rig parses back");
            assert_eq!(again.len(), rig.len());
            for (a, b) in rig.cameras.iter().zip(&again.cameras) {
                assert_eq!(a.name, b.name);
                assert_eq!((a.width, a.height), (b.width, b.height));
            }
            true
        }
        Err(e) => {
            assert!(!e.to_string().is_empty());
            false
        }
    }
}

/// nuScenes `calibrated_sensor.json` NUL `sensor.json`: a typed error or a valid rig.
pub fn nuscenes_tables(data: &[u8]) -> bool {
    let (calib, sensors) = two_texts(data);
    match nuscenes::import_nuscenes(&calib, &sensors, 1600, 900) {
        Ok(rig) => {
            rig.validate().expect("an imported rig validates");
            true
        }
        Err(e) => {
            assert!(!e.to_string().is_empty());
            false
        }
    }
}

/// ROS CameraInfo YAML NUL extrinsic YAML: a typed error or a valid camera.
pub fn ros_yaml(data: &[u8]) -> bool {
    let (info, ext) = two_texts(data);
    match ros::import_ros(&info, &ext, None, ros::RosImages::Raw) {
        Ok(cam) => {
            cam.validate().expect("an imported camera validates");
            true
        }
        Err(e) => {
            assert!(!e.to_string().is_empty());
            false
        }
    }
}

/// ROS 2 messages of a recording (the first byte picks the type, the rest is the CDR
/// message): whatever decodes is consistent — an image holds exactly its pixels, a cloud
/// gives finite points in whole rows of five — and nothing else panics or reads out of
/// bounds.
pub fn ros_messages(data: &[u8]) -> bool {
    use nexo::recording::msgs::{decode_image_f32, decode_tf, peek_stamp, CameraInfo};
    use nexo::recording::sensors::{decode_image, decode_points, ImageKind, POINT_STRIDE};
    let Some((&kind, msg)) = data.split_first() else {
        return false;
    };
    let _ = peek_stamp(msg);
    match kind % 6 {
        k @ (0 | 1) => {
            let kind = if k == 0 {
                ImageKind::Raw
            } else {
                ImageKind::Compressed
            };
            let mut rgb = Vec::new();
            match decode_image(kind, msg, &mut rgb) {
                Ok((_, w, h)) => {
                    assert_eq!(rgb.len(), w as usize * h as usize * 3);
                    true
                }
                Err(e) => {
                    assert!(!e.is_empty());
                    false
                }
            }
        }
        2 => CameraInfo::decode(msg)
            .map(|info| {
                // What decodes re-encodes to the same message (compared as bytes: a NaN
                // coefficient is not equal to itself).
                let again = CameraInfo::decode(&info.encode()).expect("re-encoded decodes");
                assert_eq!(again.encode(), info.encode());
            })
            .is_ok(),
        3 => {
            let mut pts = Vec::new();
            match decode_points(msg, &mut pts) {
                Ok((_, n)) => {
                    assert_eq!(pts.len(), n * POINT_STRIDE);
                    assert!(pts
                        .chunks_exact(POINT_STRIDE)
                        .all(|p| p[..3].iter().all(|v| v.is_finite())));
                    true
                }
                Err(_) => false,
            }
        }
        4 => decode_tf(msg).is_ok(),
        _ => match decode_image_f32(msg) {
            Ok((_, w, h, d)) => {
                assert_eq!(d.len(), w as usize * h as usize);
                true
            }
            Err(_) => false,
        },
    }
}

/// Frame header (the bytes of a `nexo_frame_header`, then the slice length, then up to
/// `NEXO_MAX_CAMERAS` rig sizes): accepted layouts lie inside the slice and cover exactly
/// what the header describes.
pub fn frame_header(data: &[u8]) -> bool {
    const HDR: usize = std::mem::size_of::<nexo_frame_header>();
    let mut raw = [0u8; HDR];
    let n = data.len().min(HDR);
    raw[..n].copy_from_slice(&data[..n]);
    let mut h: nexo_frame_header = bytemuck_free_read(&raw);
    let mut b = Bytes::new(data.get(HDR..).unwrap_or(&[]));
    // Most inputs keep the magic so that the fuzzer reaches the arithmetic.
    if b.u8() & 1 == 0 {
        h.magic = nexo::ipc::NEXO_FRAME_MAGIC;
        h.version = nexo::ipc::NEXO_LAYOUT_VERSION;
    }
    let len = b.u64() as usize;
    let count = (b.u8() as usize) % (NEXO_MAX_CAMERAS + 2);
    let mut sizes = [(0u32, 0u32); NEXO_MAX_CAMERAS + 1];
    for s in sizes.iter_mut().take(count) {
        *s = (b.u32(), b.u32());
    }
    let sizes = &sizes[..count];
    match h.validate(len, sizes) {
        Ok(layout) => {
            assert_eq!(layout.cameras, sizes.len());
            for (i, &(start, end)) in layout.images[..layout.cameras].iter().enumerate() {
                let (w, hh) = sizes[i];
                let slot = &h.cameras[i];
                if slot.status == 1 {
                    // Missing: no image, no size.
                    assert_eq!((start, end, slot.width, slot.height), (0, 0, 0, 0));
                    continue;
                }
                assert_eq!(slot.status, 0, "a status other than present or missing");
                assert!(start <= end && end <= len, "image {i} outside the slice");
                assert_eq!(start as u64, slot.offset);
                let want = slot.stride * (hh.max(1) as u64 - 1) + 3 * w as u64;
                assert_eq!((end - start) as u64, want, "image {i} size");
                assert!(slot.format <= 1);
            }
            assert!(h.pose_valid <= 1, "a pose flag other than 0 or 1");
            // Whatever the pose's numbers (NaN, a scaled rotation), reading it never panics;
            // whether it is rigid is the runtime's question.
            if let Some(p) = h.ego_pose() {
                let _ = p.is_rigid();
            }
            let (s, e) = layout.lidar;
            assert!(s <= e && e <= len, "lidar outside the slice");
            assert!(h.lidar_stride >= 3 && s % 4 == 0);
            assert_eq!((e - s) as u64, h.lidar_count * h.lidar_stride as u64 * 4);
            true
        }
        Err(e) => {
            assert!(!e.to_string().is_empty());
            false
        }
    }
}

/// The bytes `frame_header` reads a header from (field by field, little-endian, no padding
/// in between: the layout of `nexo_frame_header` on x86_64).
pub fn header_bytes(h: &nexo_frame_header) -> Vec<u8> {
    let mut b = Vec::new();
    b.extend(h.magic.to_le_bytes());
    b.extend(h.version.to_le_bytes());
    for v in [
        h.sequence,
        h.capture_us,
        h.publish_us,
        h.calibration_generation,
    ] {
        b.extend(v.to_le_bytes());
    }
    b.extend(h.camera_count.to_le_bytes());
    b.extend(h.lidar_stride.to_le_bytes());
    b.extend(h.lidar_count.to_le_bytes());
    b.extend(h.lidar_offset.to_le_bytes());
    for c in &h.cameras {
        b.extend(c.width.to_le_bytes());
        b.extend(c.height.to_le_bytes());
        b.extend(c.stride.to_le_bytes());
        b.extend(c.offset.to_le_bytes());
        b.extend(c.format.to_le_bytes());
        b.extend(c.status.to_le_bytes());
    }
    b.extend(h.pose_valid.to_le_bytes());
    b.extend(h.reserved.to_le_bytes());
    for v in h.world_to_ego {
        b.extend(v.to_le_bytes());
    }
    assert_eq!(b.len(), std::mem::size_of::<nexo_frame_header>());
    b
}

/// `nexo_frame_header` is plain old data (integers and floats): any bytes are a valid value.
fn bytemuck_free_read(raw: &[u8; std::mem::size_of::<nexo_frame_header>()]) -> nexo_frame_header {
    let mut h = nexo_frame_header::default();
    let mut b = Bytes::new(raw);
    h.magic = b.u32();
    h.version = b.u32();
    h.sequence = b.u64();
    h.capture_us = b.u64();
    h.publish_us = b.u64();
    h.calibration_generation = b.u64();
    h.camera_count = b.u32();
    h.lidar_stride = b.u32();
    h.lidar_count = b.u64();
    h.lidar_offset = b.u64();
    for c in h.cameras.iter_mut() {
        c.width = b.u32();
        c.height = b.u32();
        c.stride = b.u64();
        c.offset = b.u64();
        c.format = b.u32();
        c.status = b.u32();
    }
    h.pose_valid = b.u32();
    h.reserved = b.u32();
    for v in h.world_to_ego.iter_mut() {
        *v = f64::from_bits(b.u64());
    }
    h
}

/// A runtime behind the C ABI on the tiny contract model (`models/tiny/`), made once per
/// process: the shipped `nuscenes` rig at 160×90 (small frames keep the fuzzer fast), given
/// as `nexo_camera` structs, without native-resolution output.
pub struct AbiHarness {
    rt: *mut nexo_runtime,
    info: nexo_runtime_info,
    width: u32,
    height: u32,
}

// SAFETY: the handle is only used from the thread that runs the checks (libFuzzer and the
// corpus test call one input at a time); the runtime itself is Send.
unsafe impl Send for AbiHarness {}
// SAFETY: as above — shared references never call into the handle concurrently.
unsafe impl Sync for AbiHarness {}

fn last_error() -> String {
    let mut buf = [0u8; 512];
    let mut n = 0usize;
    // SAFETY: `buf` has `buf.len()` writable bytes; `n` is a writable usize.
    let st = unsafe { nexo_last_error(buf.as_mut_ptr().cast(), buf.len(), &mut n) };
    assert_eq!(st, nexo_status::Ok);
    String::from_utf8_lossy(&buf[..n]).into_owned()
}

impl AbiHarness {
    /// `model_dir` holds `nexo-tiny.onnx` and `erpe_mlp.onnx`.
    pub fn new(model_dir: &Path) -> AbiHarness {
        let (width, height) = (160, 90);
        let rig = nexo::calib::shipped_rig("nuscenes")
            .unwrap()
            .resized(width, height);
        let cams: Vec<nexo_camera> = rig.cameras.iter().map(nexo_camera::from).collect();
        let net = std::ffi::CString::new(
            model_dir
                .join("nexo-tiny.onnx")
                .to_string_lossy()
                .as_bytes(),
        )
        .unwrap();
        // SAFETY: all-zero is a valid bit pattern for the config (NULL pointers, zeros);
        // config_init overwrites it.
        let mut cfg: nexo_runtime_config = unsafe { std::mem::zeroed() };
        // SAFETY: `cfg` is writable.
        let st = unsafe { nexo_runtime_config_init(&mut cfg) };
        assert_eq!(st, nexo_status::Ok);
        cfg.model_path = net.as_ptr();
        cfg.cameras = cams.as_ptr();
        cfg.camera_count = cams.len();
        cfg.pool_bytes = 64 << 20;
        cfg.native_output = 0;
        cfg.warmup_frames = 1;
        let mut rt = std::ptr::null_mut();
        // SAFETY: `cfg` is initialized and what it points to outlives the call; `rt` is
        // writable.
        let st = unsafe { nexo_runtime_new(&cfg, &mut rt) };
        assert_eq!(st, nexo_status::Ok, "nexo_runtime_new: {}", last_error());
        // SAFETY: all-zero is a valid `nexo_runtime_info`; get_info overwrites it.
        let mut info: nexo_runtime_info = unsafe { std::mem::zeroed() };
        // SAFETY: live handle, writable info.
        let st = unsafe { nexo_runtime_get_info(rt, &mut info) };
        assert_eq!(st, nexo_status::Ok);
        AbiHarness {
            rt,
            info,
            width,
            height,
        }
    }
}

impl Drop for AbiHarness {
    fn drop(&mut self) {
        // SAFETY: a live handle from nexo_runtime_new, freed once.
        unsafe { nexo_runtime_free(self.rt) };
    }
}

/// Largest buffer the harness backs for real; larger described sizes that do not overflow
/// are skipped (the C contract makes the caller back what it describes, and a described size
/// is legitimate however large).
const BACKED: usize = 32 << 20;
const SENTINEL: u32 = 0x7fc0_dead;

/// One described size: exact bytes to back, or an overflow nexo must refuse before reading.
enum Extent {
    Backed(usize),
    Overflow,
    Skip,
}

fn extent(n: Option<usize>) -> Extent {
    match n {
        None => Extent::Overflow,
        Some(n) if n > isize::MAX as usize => Extent::Overflow,
        Some(n) if n > BACKED => Extent::Skip,
        Some(n) => Extent::Backed(n),
    }
}

fn pick_dim(b: &mut Bytes, native: u32) -> u32 {
    match b.u8() % 8 {
        0 => 0,
        1 => u32::MAX,
        2 | 3 => 1 + b.u16() as u32 % 1024,
        _ => native,
    }
}

/// An output capacity: (elements, whether it is one of the huge values).
fn capacity(want: usize, b: &mut Bytes) -> (usize, bool) {
    match b.u8() % 8 {
        0 => (0, false),
        1 => (want.saturating_sub(1 + b.u8() as usize), false),
        2 => (usize::MAX / (1 + b.u8() as usize % 3), true),
        3 => (want + b.u8() as usize, false),
        _ => (want, false),
    }
}

/// One image as the fuzzer describes it.
struct ImageSpec {
    width: u32,
    height: u32,
    stride: usize,
    format: u32,
    null: bool,
}

/// `nexo_runtime_infer` with arbitrary counts, sizes, strides, formats, NULLs and capacities:
/// it returns a status (never panics: `NEXO_STATUS_PANIC` fails the check), refuses every
/// described size that overflows, writes outputs only on success, sets a last-error text on
/// failure, and gives finite positive depth on success.
///
/// Input layout: u32 flags, u8 camera-count mode, per camera (dims, stride, format), LiDAR
/// (stride, count), u64 timestamp, three output capacities; the remaining bytes are the
/// pixel and LiDAR contents (cycled).
pub fn c_abi_infer(h: &AbiHarness, data: &[u8]) -> bool {
    let mut b = Bytes::new(data);
    let flags = b.u32();
    let count = match b.u8() % 4 {
        0 => b.u8() as usize % (NEXO_MAX_CAMERAS + 3),
        _ => h.info.camera_count,
    };
    let mut specs: Vec<ImageSpec> = Vec::new();
    for i in 0..count {
        let width = pick_dim(&mut b, h.width);
        let height = pick_dim(&mut b, h.height);
        let row = 3 * width as usize;
        let stride = match b.u8() % 8 {
            0 => row.saturating_sub(1 + b.u8() as usize % 4),
            1 => usize::MAX / (1 + b.u8() as usize),
            2 => row + b.u8() as usize,
            _ => row,
        };
        let format = (b.u8() % 3) as u32;
        let null = flags & (1 << (i % 16)) != 0;
        specs.push(ImageSpec {
            width,
            height,
            stride,
            format,
            null,
        });
    }
    let lidar_stride = match b.u8() % 8 {
        0 => (b.u8() % 3) as usize,
        1 => usize::MAX / 2,
        2 => 3,
        3 => 5,
        _ => 4,
    };
    let points = match b.u8() % 8 {
        0 => 0,
        1 => 1_000_000,
        2 => usize::MAX / 3,
        _ => b.u16() as usize,
    };
    let timestamp_us = b.u64();
    let (dcap, dhuge) = capacity(h.info.output_len, &mut b);
    let (ccap, chuge) = capacity(h.info.output_len, &mut b);
    let (ncap, nhuge) = capacity(h.info.native_output_len, &mut b);
    let content = b.rest();
    let byte = |j: usize| -> u8 {
        let c = if content.is_empty() {
            0
        } else {
            content[j % content.len()]
        };
        (j as u8).wrapping_mul(31) ^ c
    };

    // Back every described size that can be real; an overflowing one gets a small buffer
    // and must be refused before it is read.
    let mut must_fail = false;
    let mut pixels: Vec<Vec<u8>> = Vec::new();
    for s in &specs {
        let len = s
            .stride
            .checked_mul((s.height as usize).saturating_sub(1))
            .and_then(|x| x.checked_add(3 * s.width as usize));
        match extent(len) {
            Extent::Backed(n) => pixels.push((0..n.max(1)).map(byte).collect()),
            Extent::Overflow => {
                must_fail = true;
                pixels.push(vec![0u8; 64]);
            }
            Extent::Skip => return false,
        }
    }
    let images: Vec<nexo_image> = specs
        .iter()
        .zip(&pixels)
        .map(|(s, px)| nexo_image {
            data: if s.null {
                std::ptr::null()
            } else {
                px.as_ptr()
            },
            width: s.width,
            height: s.height,
            stride: s.stride,
            format: s.format,
        })
        .collect();
    let lidar: Vec<f32> = match extent(
        points
            .checked_mul(lidar_stride)
            .and_then(|n| n.checked_mul(4)),
    ) {
        // Ego-frame points around the car, every 17th float taken from the input (NaN, inf
        // and huge values included).
        Extent::Backed(bytes) => (0..bytes / 4)
            .map(|j| {
                if j % 17 == 0 {
                    f32::from_le_bytes([
                        byte(4 * j),
                        byte(4 * j + 1),
                        byte(4 * j + 2),
                        byte(4 * j + 3),
                    ])
                } else {
                    ((j * 7919 % 4001) as f32 - 2000.0) / 50.0
                }
            })
            .collect(),
        Extent::Overflow => {
            must_fail = true;
            vec![0.0; 16]
        }
        Extent::Skip => return false,
    };
    let frame = nexo_frame {
        images: if flags & (1 << 20) != 0 {
            std::ptr::null()
        } else {
            images.as_ptr()
        },
        image_count: count,
        lidar: if flags & (1 << 21) != 0 {
            std::ptr::null()
        } else {
            lidar.as_ptr()
        },
        lidar_count: points,
        lidar_stride,
        timestamp_us,
    };

    // Outputs, filled with a sentinel to see that a refused frame leaves them alone. A huge
    // capacity is backed by 16 floats: nexo must refuse it (beyond isize::MAX/4 it cannot be
    // real) unless the pointer is NULL.
    let (conf_null, native_null) = (flags & (1 << 22) != 0, flags & (1 << 23) != 0);
    let impossible = |cap: usize| cap > isize::MAX as usize / 4;
    if (dhuge && !impossible(dcap)) || (chuge && !impossible(ccap)) || (nhuge && !impossible(ncap))
    {
        return false; // a lie the C contract forbids, not a case to test
    }
    must_fail |= dhuge || (chuge && !conf_null) || (nhuge && !native_null);
    let alloc =
        |cap: usize, huge: bool| vec![f32::from_bits(SENTINEL); if huge { 16 } else { cap.max(1) }];
    let (mut depth, mut conf, mut native) =
        (alloc(dcap, dhuge), alloc(ccap, chuge), alloc(ncap, nhuge));
    let out = nexo_depth_out {
        depth: depth.as_mut_ptr(),
        depth_capacity: dcap,
        confidence: if conf_null {
            std::ptr::null_mut()
        } else {
            conf.as_mut_ptr()
        },
        confidence_capacity: ccap,
        native_depth: if native_null {
            std::ptr::null_mut()
        } else {
            native.as_mut_ptr()
        },
        native_capacity: ncap,
    };
    // SAFETY: all-zero is a valid `nexo_frame_stats`.
    let mut stats: nexo_frame_stats = unsafe { std::mem::zeroed() };
    // SAFETY: every pointer in `frame` and `out` is NULL or backed by the bytes its sizes
    // describe (Extent::Backed), or describes an overflowing size that nexo must refuse
    // before reading or writing (`must_fail`).
    let st = unsafe { nexo_runtime_infer(h.rt, &frame, &out, &mut stats) };
    assert_ne!(st, nexo_status::Panic, "panic: {}", last_error());
    // SAFETY: nexo_status_name returns a static NUL-terminated string for any value.
    let name = unsafe { CStr::from_ptr(nexo_status_name(st as u32)) };
    if st == nexo_status::Ok {
        assert!(!must_fail, "accepted a frame whose sizes overflow");
        let n = h.info.output_len;
        assert!(depth[..n].iter().all(|d| d.is_finite() && *d > 0.0));
        assert!(stats.total_ns > 0);
        true
    } else {
        let msg = last_error();
        assert!(!msg.is_empty(), "{name:?} without a message");
        for buf in [&depth, &conf, &native] {
            assert!(
                buf.iter().all(|x| x.to_bits() == SENTINEL),
                "{name:?} ({msg}) wrote to an output"
            );
        }
        false
    }
}
