//! A synthetic drive as a ROS 2 logger would record it (`nexo synth --format mcap`):
//!
//! | topic | type | frame |
//! |---|---|---|
//! | `/tf_static` | tf2_msgs/TFMessage | `base_link` → `<cam>_optical_frame`, `base_link` → `lidar_top` |
//! | `/<cam>/camera_info` | sensor_msgs/CameraInfo | one per image |
//! | `/<cam>/image_raw` | sensor_msgs/Image rgb8 | or `/<cam>/image_raw/compressed` (jpeg, png) |
//! | `/lidar_top/points` | sensor_msgs/PointCloud2 | x, y, z, intensity, ring (float32), sensor frame |
//! | `/<cam>/depth/ground_truth` | sensor_msgs/Image 32FC1 | rendered depth, NaN = none (REP 118) |
//!
//! Cameras fire `stagger` apart after the sweep, as a real rig's do; stamps start at a
//! fixed epoch so that recordings are reproducible byte for byte.

use std::path::Path;

use super::{Synth, SynthConfig};
use crate::recording::msgs::{
    encode_image_f32, encode_image_u8, encode_tf, CameraInfo, CompressedImage, Header, PointCloud2,
    TransformStamped,
};
use crate::recording::RecordingWriter;

/// How images are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    Raw,
    Jpeg(u8),
    Png,
}

#[derive(Debug, Clone, Copy)]
pub struct RecordingOptions {
    pub frames: u64,
    pub images: ImageFormat,
    pub ground_truth: bool,
    /// Between one camera's exposure and the next's.
    pub stagger_ns: u64,
    /// Render this many frames and cycle through them (0 = every frame rendered): long
    /// drives for soak and memory measurements, at the cost of repeating content.
    pub distinct: u64,
}

/// 2026-01-01T00:00:00Z: the first sweep's stamp.
pub const EPOCH_NS: u64 = 1_767_225_600_000_000_000;
/// Where the synthetic LiDAR sits on the vehicle (base_link → lidar_top).
pub const LIDAR_MOUNT: [f64; 3] = [0.0, 0.0, 1.84];

/// The ROS name of a rig camera: lower case, as topic names are.
pub fn ros_name(camera: &str) -> String {
    camera.to_ascii_lowercase()
}

/// The CameraInfo of a rig camera (raw images: K and its lens's D).
pub fn camera_info(cam: &crate::calib::Camera, header: Header) -> CameraInfo {
    let (fx, fy, cx, cy) = (cam.fx, cam.fy, cam.cx, cam.cy);
    let model = cam.lens.model();
    let name = match model {
        crate::calib::LensModel::Pinhole => "plumb_bob",
        m => m.name(),
    };
    let mut d = cam.lens.coefficients().to_vec();
    if model == crate::calib::LensModel::Pinhole {
        d = vec![0.0; 5];
    }
    CameraInfo {
        header,
        height: cam.height,
        width: cam.width,
        distortion_model: name.into(),
        d,
        k: [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        binning_x: 0,
        binning_y: 0,
        roi: (0, 0, 0, 0, false),
    }
}

/// Writes `opts.frames` frames of `synth` to `path`; `progress` after each.
pub fn write_recording(
    synth: &mut Synth,
    path: &Path,
    opts: &RecordingOptions,
    progress: &dyn Fn(),
) -> Result<(), String> {
    let cfg: SynthConfig = synth.config().clone();
    if cfg.jitter {
        return Err("a recording has one rig: --format mcap does not take --jitter".into());
    }
    let rig = synth.render_rig();
    let mut w = RecordingWriter::create(path, crate::recording::ChunkCompression::Zstd)
        .map_err(|e| e.to_string())?;
    let e = |e: crate::recording::RecordingError| e.to_string();
    let tf_static = w
        .channel("/tf_static", "tf2_msgs/msg/TFMessage")
        .map_err(e)?;
    let lidar = w
        .channel("/lidar_top/points", "sensor_msgs/msg/PointCloud2")
        .map_err(e)?;
    let mut cams = Vec::new();
    for cam in &rig.cameras {
        let ns = format!("/{}", ros_name(&cam.name));
        let image = match opts.images {
            ImageFormat::Raw => w.channel(&format!("{ns}/image_raw"), "sensor_msgs/msg/Image"),
            _ => w.channel(
                &format!("{ns}/image_raw/compressed"),
                "sensor_msgs/msg/CompressedImage",
            ),
        }
        .map_err(e)?;
        let info = w
            .channel(&format!("{ns}/camera_info"), "sensor_msgs/msg/CameraInfo")
            .map_err(e)?;
        let gt = if opts.ground_truth {
            Some(
                w.channel(&format!("{ns}/depth/ground_truth"), "sensor_msgs/msg/Image")
                    .map_err(e)?,
            )
        } else {
            None
        };
        cams.push((
            image,
            info,
            gt,
            format!("{}_optical_frame", ros_name(&cam.name)),
        ));
    }
    let mounts: Vec<TransformStamped> = rig
        .cameras
        .iter()
        .zip(&cams)
        .map(|(c, (_, _, _, frame))| {
            let q = c.quaternion();
            TransformStamped {
                header: Header::from_ns(EPOCH_NS, "base_link"),
                child_frame_id: frame.clone(),
                translation: [c.translation.x, c.translation.y, c.translation.z],
                rotation: [q.i, q.j, q.k, q.w],
            }
        })
        .chain(std::iter::once(TransformStamped {
            header: Header::from_ns(EPOCH_NS, "base_link"),
            child_frame_id: "lidar_top".into(),
            translation: LIDAR_MOUNT,
            rotation: [0.0, 0.0, 0.0, 1.0],
        }))
        .collect();
    w.write(tf_static, EPOCH_NS, EPOCH_NS, &encode_tf(&mounts))
        .map_err(e)?;
    let mut rendered: Vec<super::SynthFrame> = Vec::new();
    for i in 0..opts.frames {
        let fresh;
        let f = if opts.distinct == 0 {
            fresh = synth.frame(i);
            &fresh
        } else {
            let k = (i % opts.distinct) as usize;
            if k == rendered.len() {
                rendered.push(synth.frame(i));
            }
            &rendered[k]
        };
        let t = EPOCH_NS + (i as f64 * cfg.frame_dt * 1e9).round() as u64;
        // The sweep in the sensor frame.
        let mut pts = f.lidar.clone();
        for p in pts.chunks_exact_mut(5) {
            for k in 0..3 {
                p[k] -= LIDAR_MOUNT[k] as f32;
            }
        }
        let msg = PointCloud2::encode_f32(
            &Header::from_ns(t, "lidar_top"),
            &["x", "y", "z", "intensity", "ring"],
            &pts,
        );
        w.write(lidar, t + 1_000_000, t, &msg).map_err(e)?;
        for (c, cam) in rig.cameras.iter().enumerate() {
            let (image, info, gt, frame) = &cams[c];
            let stamp = t + c as u64 * opts.stagger_ns;
            let header = Header::from_ns(stamp, frame);
            let log = stamp + 2_000_000;
            let (iw, ih) = (cam.width, cam.height);
            let msg = match opts.images {
                ImageFormat::Raw => encode_image_u8(&header, iw, ih, "rgb8", 3, &f.images[c]),
                ImageFormat::Jpeg(q) => CompressedImage::encode(
                    &header,
                    "jpeg",
                    &crate::image::encode_jpeg_rgb(iw, ih, &f.images[c], q)?,
                ),
                ImageFormat::Png => CompressedImage::encode(
                    &header,
                    "png",
                    &crate::image::encode_png_rgb(iw, ih, &f.images[c])?,
                ),
            };
            w.write(
                *info,
                log,
                stamp,
                &camera_info(cam, header.clone()).encode(),
            )
            .map_err(e)?;
            w.write(*image, log, stamp, &msg).map_err(e)?;
            if let Some(gt) = gt {
                let d: Vec<f32> = f.depths[c]
                    .iter()
                    .map(|&v| if v > 0.0 { v } else { f32::NAN })
                    .collect();
                w.write(*gt, log, stamp, &encode_image_f32(&header, iw, ih, &d))
                    .map_err(e)?;
            }
        }
        progress();
    }
    w.finish().map_err(e)?;
    Ok(())
}
