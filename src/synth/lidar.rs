//! A spinning LiDAR simulator: `beams` lasers spread linearly in elevation, fired at
//! `azimuth_steps` angles per revolution from a roof mount, with Gaussian range noise and
//! random dropout. Points come back in the ego frame as (x, y, z, intensity, ring).

use nalgebra::Vector3;

use super::render::{ego_to_world_dir, ego_to_world_point, trace};
use super::rng::Rng;
use super::world::{Pose, Scene};

/// LiDAR model. The default is an HDL-32E on the nuScenes roof mount.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LidarConfig {
    pub beams: u32,
    /// Elevation of the lowest and highest beam, degrees.
    pub elev_min: f32,
    pub elev_max: f32,
    pub azimuth_steps: u32,
    /// Standard deviation of the range noise, metres.
    pub range_noise: f32,
    /// Probability that a return is lost.
    pub dropout: f32,
    pub max_range: f32,
    /// Sensor origin in the ego frame, metres.
    pub mount: [f64; 3],
}

impl Default for LidarConfig {
    fn default() -> Self {
        LidarConfig {
            beams: 32,
            elev_min: -30.67,
            elev_max: 10.67,
            azimuth_steps: 1084,
            range_noise: 0.02,
            dropout: 0.03,
            max_range: 100.0,
            mount: [0.94, 0.0, 1.84],
        }
    }
}

/// Sweeps the scene once; returns the points (stride 5) in the ego frame. Ring 0 is the
/// lowest beam.
pub fn scan(scene: &Scene<'_>, pose: &Pose, cfg: &LidarConfig, rng: &mut Rng) -> Vec<f32> {
    let mount = Vector3::from(cfg.mount);
    let o = ego_to_world_point(pose, &mount);
    let mut out = Vec::with_capacity((cfg.beams * cfg.azimuth_steps) as usize * 5 / 2);
    for b in 0..cfg.beams {
        let t = if cfg.beams > 1 {
            b as f32 / (cfg.beams - 1) as f32
        } else {
            0.5
        };
        let elev = (cfg.elev_min + t * (cfg.elev_max - cfg.elev_min)).to_radians() as f64;
        for a in 0..cfg.azimuth_steps {
            let az = std::f64::consts::TAU * a as f64 / cfg.azimuth_steps as f64;
            let dir = Vector3::new(elev.cos() * az.cos(), elev.cos() * az.sin(), elev.sin());
            let noise = rng.normal() as f32 * cfg.range_noise;
            let lost = rng.chance(cfg.dropout as f64);
            let Some(hit) = trace(scene, o, ego_to_world_dir(pose, &dir)) else {
                continue;
            };
            if lost || hit.t > cfg.max_range {
                continue;
            }
            let r = (hit.t + noise).max(0.05) as f64;
            let p = mount + dir * r;
            let refl = hit.material.map_or(0.2, |m| m.reflectivity());
            out.extend_from_slice(&[p.x as f32, p.y as f32, p.z as f32, refl * 255.0, b as f32]);
        }
    }
    out
}
