//! Synthetic frames at a rig's native camera sizes, as a real camera would deliver them:
//! rendered at a working size (ray casting 1600×900 × 6 cameras per frame would take
//! seconds) and enlarged to each camera's native size with bilinear filtering. The runtime
//! then sees native-size images and resizes them itself, as it would in a vehicle.

use super::{Synth, SynthConfig};
use crate::calib::Rig;

/// One frame at native sizes.
#[derive(Clone)]
pub struct NativeFrame {
    /// RGB u8, tightly packed, one per camera at its native size.
    pub images: Vec<Vec<u8>>,
    /// LiDAR in the ego frame, stride 5.
    pub lidar: Vec<f32>,
    /// Ground-truth depth at the working size (`work_size`), one per camera.
    pub depths: Vec<Vec<f32>>,
    pub work_size: (u32, u32),
    pub timestamp_us: u64,
    /// The ego pose (world → ego) and the scene (frames of one scene share a world).
    pub ego_pose: crate::runtime::EgoPose,
    pub scene: u64,
}

/// Bilinear enlargement (pixel-centre convention) of an RGB image.
pub fn upscale_rgb(src: &[u8], sw: usize, sh: usize, dw: usize, dh: usize) -> Vec<u8> {
    let mut out = vec![0u8; dw * dh * 3];
    let (fx, fy) = (sw as f32 / dw as f32, sh as f32 / dh as f32);
    for y in 0..dh {
        let sy = ((y as f32 + 0.5) * fy - 0.5).clamp(0.0, (sh - 1) as f32);
        let (y0, ty) = (sy.floor() as usize, sy - sy.floor());
        let y1 = (y0 + 1).min(sh - 1);
        for x in 0..dw {
            let sx = ((x as f32 + 0.5) * fx - 0.5).clamp(0.0, (sw - 1) as f32);
            let (x0, tx) = (sx.floor() as usize, sx - sx.floor());
            let x1 = (x0 + 1).min(sw - 1);
            for c in 0..3 {
                let p = |xx: usize, yy: usize| src[(yy * sw + xx) * 3 + c] as f32;
                let v = (p(x0, y0) * (1.0 - tx) + p(x1, y0) * tx) * (1.0 - ty)
                    + (p(x0, y1) * (1.0 - tx) + p(x1, y1) * tx) * ty;
                out[(y * dw + x) * 3 + c] = (v + 0.5) as u8;
            }
        }
    }
    out
}

/// Renders `count` frames of `rig` (seeded) at `work` size and enlarges them to native.
pub fn native_frames(rig: &Rig, seed: u64, count: usize, work: (u32, u32)) -> Vec<NativeFrame> {
    let mut synth = Synth::new(
        rig.clone(),
        seed,
        SynthConfig {
            size: Some(work),
            ..Default::default()
        },
    );
    (0..count as u64)
        .map(|i| {
            let f = synth.frame(i);
            let images = f
                .images
                .iter()
                .zip(&rig.cameras)
                .map(|(img, cam)| {
                    upscale_rgb(
                        img,
                        work.0 as usize,
                        work.1 as usize,
                        cam.width as usize,
                        cam.height as usize,
                    )
                })
                .collect();
            NativeFrame {
                images,
                lidar: f.lidar,
                depths: f.depths,
                work_size: work,
                timestamp_us: f.timestamp_us,
                ego_pose: crate::runtime::EgoPose::from_matrix(&f.pose.world_to_ego()),
                scene: f.scene,
            }
        })
        .collect()
}
