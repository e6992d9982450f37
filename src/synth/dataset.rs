//! The `nexo synth` dataset on disk.
//!
//! ```text
//! OUT/
//!   manifest.json          format, seed, size, jitter, patch, anchors, scene_length,
//!                          frame_dt_s, and per frame: dir, scene, timestamp_us,
//!                          world_to_ego (row-major 4×4: p_ego = R·p_world + t; frames of
//!                          one scene share a world, so two frames' relative motion is
//!                          world_to_ego[b] · world_to_ego[a]⁻¹), pose ([x, y, yaw] of the
//!                          ego in the world), cameras, lidar_points
//!   rig.toml               the base rig at the render size
//!   contact_sheet.png      first frame: images (top row) and colour-mapped depth (bottom)
//!   frames/NNNNNN/
//!     rig.toml             the rig of this frame (drawn per scene with --jitter), lenses
//!                          included (`distortion_model`, `distortion`)
//!     <CAM>.png            RGB u8 (black outside a fisheye's field of view)
//!     <CAM>.depth.npy      float32 [H, W] metres in the camera's quantity: z-depth along
//!                          the optical axis, range along the ray for a fisheye (range
//!                          for every camera with `--depth-range`, manifest
//!                          `depth_quantity`); 0 = sky or no ray
//!     lidar.npy            float32 [P, 5]: x, y, z (ego frame, m), intensity 0–255, ring
//!     anchors.npy          float32 [V, A, 3]: u/W, v/H, depth (m, the depth's quantity)
//!                          — `anchors` module
//!     anchor_mask.npy      float32 [V, A]: 1 valid, 0 padding
//!     erpe_angles.npy      float32 [V, N, 2]: (θ, φ) radians per patch (only when the
//!                          size is a multiple of the patch)
//! ```

use std::path::{Path, PathBuf};

use serde_json::json;

use super::{Synth, SynthFrame};
use crate::anchors::{AnchorConfig, AnchorProjector, BeamFilter, PointCloud};
use crate::calib::rig_to_toml;
use crate::erpe::PatchGrid;
use crate::{image, npy};

/// What to write besides images and depth.
#[derive(Debug, Clone, Copy)]
pub struct DatasetOptions {
    pub frames: u64,
    pub patch: u32,
    pub anchors: usize,
    /// Worker threads rendering frames in parallel.
    pub threads: usize,
    /// Write depth and anchors as range along the ray for every camera (the quantity of a
    /// network that serves fisheye and perspective cameras alike), instead of each
    /// camera's own quantity.
    pub range: bool,
}

/// `depth` (in `cam`'s own quantity) as range along each pixel's ray, in place; pixels
/// without a ray or without a hit stay 0.
fn depth_to_range(cam: &crate::calib::Camera, depth: &mut [f32]) {
    use crate::model::DepthQuantity;
    // The factors from range to the camera's quantity (1 for a fisheye, cos for z).
    let Some(factors) = crate::runtime::calibration::depth_factors(cam, DepthQuantity::Range)
    else {
        return;
    };
    for (d, f) in depth.iter_mut().zip(&factors) {
        *d = if *d > 0.0 && f.is_finite() && *f > 0.0 {
            *d / f
        } else {
            0.0
        };
    }
}

fn io_err(path: &Path, e: std::io::Error) -> String {
    format!("{}: {e}", path.display())
}

/// Writes one frame's files into `dir`.
pub fn write_frame(
    dir: &Path,
    f: &SynthFrame,
    opts: &DatasetOptions,
) -> Result<serde_json::Value, String> {
    std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
    let p = dir.join("rig.toml");
    std::fs::write(&p, rig_to_toml(&f.rig)).map_err(|e| io_err(&p, e))?;
    for (i, cam) in f.rig.cameras.iter().enumerate() {
        let p = dir.join(format!("{}.png", cam.name));
        image::write_png_rgb(&p, cam.width, cam.height, &f.images[i]).map_err(|e| io_err(&p, e))?;
        let p = dir.join(format!("{}.depth.npy", cam.name));
        let mut range;
        let depth = if opts.range {
            range = f.depths[i].clone();
            depth_to_range(cam, &mut range);
            &range
        } else {
            &f.depths[i]
        };
        npy::save(&p, &[cam.height as usize, cam.width as usize], depth)
            .map_err(|e| io_err(&p, e))?;
    }
    let p = dir.join("lidar.npy");
    npy::save(&p, &[f.lidar.len() / 5, 5], &f.lidar).map_err(|e| io_err(&p, e))?;
    let c0 = &f.rig.cameras[0];
    let uniform = f
        .rig
        .cameras
        .iter()
        .all(|c| c.width == c0.width && c.height == c0.height);
    if uniform {
        // In the quantity of the ground-truth depth: each camera's own (z; range for a
        // fisheye), or range for all.
        let cfg = AnchorConfig {
            count: opts.anchors,
            depth: if opts.range {
                crate::anchors::AnchorDepth::Range
            } else {
                crate::anchors::AnchorDepth::PerCamera
            },
            ..Default::default()
        };
        let mut proj =
            AnchorProjector::new(&f.rig, c0.width, c0.height, cfg).map_err(|e| e.to_string())?;
        let set = proj.project(
            PointCloud::new(&f.lidar, 5).map_err(|e| e.to_string())?,
            BeamFilter::All,
        );
        let v = f.rig.len();
        let mut a = vec![0f32; v * opts.anchors * 3];
        let mut m = vec![0f32; v * opts.anchors];
        set.write_tensors(opts.anchors, &mut a, &mut m);
        let p = dir.join("anchors.npy");
        npy::save(&p, &[v, opts.anchors, 3], &a).map_err(|e| io_err(&p, e))?;
        let p = dir.join("anchor_mask.npy");
        npy::save(&p, &[v, opts.anchors], &m).map_err(|e| io_err(&p, e))?;
        if let Ok(grid) = PatchGrid::new(c0.width, c0.height, opts.patch) {
            let ang = crate::erpe::angles(&f.rig, &grid);
            let p = dir.join("erpe_angles.npy");
            npy::save(&p, &[v, grid.len(), 2], &ang).map_err(|e| io_err(&p, e))?;
        }
    }
    Ok(json!({
        "scene": f.scene,
        "timestamp_us": f.timestamp_us,
        "world_to_ego": f.pose.world_to_ego(),
        "pose": [f.pose.x, f.pose.y, f.pose.yaw],
        "cameras": f.rig.cameras.iter().map(|c| c.name.clone()).collect::<Vec<_>>(),
        "lidar_points": f.lidar.len() / 5,
    }))
}

/// A contact sheet of one frame: images on top, colour-mapped depth below.
pub fn contact_sheet(f: &SynthFrame) -> Option<(u32, u32, Vec<u8>)> {
    let c0 = &f.rig.cameras[0];
    if f.rig
        .cameras
        .iter()
        .any(|c| c.width != c0.width || c.height != c0.height)
    {
        return None;
    }
    let depth_rgb: Vec<Vec<u8>> = f
        .depths
        .iter()
        .map(|d| image::colorize_depth(d, 80.0))
        .collect();
    let mut tiles: Vec<&[u8]> = f.images.iter().map(Vec::as_slice).collect();
    tiles.extend(depth_rgb.iter().map(Vec::as_slice));
    Some(image::tile(&tiles, c0.width, c0.height, f.rig.len()))
}

/// Renders and writes a whole dataset; `progress` is called after each frame.
pub fn write_dataset(
    synth: &Synth,
    out: &Path,
    opts: &DatasetOptions,
    seed: u64,
    progress: &(dyn Fn() + Sync),
) -> Result<PathBuf, String> {
    std::fs::create_dir_all(out.join("frames")).map_err(|e| io_err(out, e))?;
    let p = out.join("rig.toml");
    std::fs::write(&p, rig_to_toml(&synth.render_rig())).map_err(|e| io_err(&p, e))?;
    let threads = opts.threads.max(1);
    let next = std::sync::atomic::AtomicU64::new(0);
    let mut records: Vec<Option<serde_json::Value>> = vec![None; opts.frames as usize];
    let results = std::thread::scope(|s| {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                let next = &next;
                let mut local = Synth::new(synth.base.clone(), synth.seed, synth.cfg.clone());
                s.spawn(move || -> Result<Vec<(u64, serde_json::Value)>, String> {
                    let mut done = Vec::new();
                    loop {
                        let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        if i >= opts.frames {
                            return Ok(done);
                        }
                        let f = local.frame(i);
                        let dir = out.join("frames").join(format!("{i:06}"));
                        let mut rec = write_frame(&dir, &f, opts)?;
                        rec["dir"] = json!(format!("frames/{i:06}"));
                        if i == 0 {
                            if let Some((w, h, rgb)) = contact_sheet(&f) {
                                let p = out.join("contact_sheet.png");
                                image::write_png_rgb(&p, w, h, &rgb).map_err(|e| io_err(&p, e))?;
                            }
                        }
                        done.push((i, rec));
                        progress();
                    }
                })
            })
            .collect();
        workers
            .into_iter()
            .map(|w| w.join().map_err(|_| "render worker panicked".to_string())?)
            .collect::<Vec<_>>()
    });
    for r in results {
        for (i, rec) in r? {
            records[i as usize] = Some(rec);
        }
    }
    let size = synth.cfg.size.map(|(w, h)| format!("{w}x{h}"));
    let manifest = json!({
        "format": "nexo-synth/1",
        "seed": seed,
        "frames": opts.frames,
        "size": size,
        "jitter": synth.cfg.jitter,
        "jitter_per": "scene",
        "ego_pose": "world_to_ego: row-major 4x4, p_ego = R p_world + t (ego: x forward, y left, z up, origin on the ground)",
        "patch": opts.patch,
        "anchors": opts.anchors,
        "scene_length": synth.cfg.scene_length,
        "frame_dt_s": synth.cfg.frame_dt,
        "rig": "rig.toml",
        "depth": if opts.range {
            "float32 [H, W] metres, range along the ray for every camera; 0 = no hit (sky) or no ray"
        } else {
            "float32 [H, W] metres in the camera's quantity: z-depth along the optical axis, range along the ray for a fisheye; 0 = no hit (sky) or no ray"
        },
        "depth_quantity": if opts.range { "range" } else { "camera" },
        "image": "RGB u8 PNG",
        "lidar": "float32 [P, 5]: x, y, z in the ego frame (m), intensity 0-255, ring (0 = lowest beam)",
        "lidar_model": format!("{:?}", synth.cfg.lidar),
        "frame_list": records,
    });
    let p = out.join("manifest.json");
    std::fs::write(
        &p,
        serde_json::to_string_pretty(&manifest).map_err(|e| e.to_string())?,
    )
    .map_err(|e| io_err(&p, e))?;
    Ok(p)
}
