//! A spinning LiDAR simulator: `beams` lasers spread linearly in elevation, fired at
//! `azimuth_steps` angles per revolution from a roof mount, with Gaussian range noise and
//! random dropout. Points come back in the ego frame as (x, y, z, intensity, ring).

use nalgebra::Vector3;

use super::bvh::{pyramid_planes, RayTile, TILE_RAYS};
use super::render::{ego_to_world_dir, ego_to_world_point, ground_limit, trace, trace_tile, Hit};
use super::world::{Pose, Scene};
use crate::rng::Rng;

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

/// Beams × azimuth steps cast together as one tile of rays (8 × 8 = `TILE_RAYS`).
const TILE: usize = 8;

/// Sweeps the scene once; returns the points (stride 5) in the ego frame. Ring 0 is the
/// lowest beam.
///
/// The rays are cast in tiles of 8 beams × 8 azimuth steps from the sensor's origin
/// ([`trace_tile`]) when a tile's pyramid holds its rays (fine angular steps: every real
/// spinning LiDAR), one at a time otherwise; the random draws (range noise, dropout) are
/// made in beam-major order either way, so the point cloud is the same.
pub fn scan(scene: &Scene<'_>, pose: &Pose, cfg: &LidarConfig, rng: &mut Rng) -> Vec<f32> {
    sweep(scene, pose, cfg, rng, true)
}

/// [`scan`] one ray at a time: the reference the tiled sweep is tested against.
pub fn scan_per_ray(scene: &Scene<'_>, pose: &Pose, cfg: &LidarConfig, rng: &mut Rng) -> Vec<f32> {
    sweep(scene, pose, cfg, rng, false)
}

fn sweep(
    scene: &Scene<'_>,
    pose: &Pose,
    cfg: &LidarConfig,
    rng: &mut Rng,
    allow_tiles: bool,
) -> Vec<f32> {
    let mount = Vector3::from(cfg.mount);
    let o = ego_to_world_point(pose, &mount);
    let (beams, steps) = (cfg.beams as usize, cfg.azimuth_steps as usize);
    // Per beam, the elevation exactly as the points use it (f32 arithmetic, as before tiles).
    let elev: Vec<f64> = (0..beams)
        .map(|b| {
            let t = if beams > 1 {
                b as f32 / (beams - 1) as f32
            } else {
                0.5
            };
            (cfg.elev_min + t * (cfg.elev_max - cfg.elev_min)).to_radians() as f64
        })
        .collect();
    let azimuth = |a: f64| std::f64::consts::TAU * a / steps as f64;
    let ray = |e: f64, az: f64| Vector3::new(e.cos() * az.cos(), e.cos() * az.sin(), e.sin());
    let draws: Vec<(f32, bool)> = (0..beams * steps)
        .map(|_| {
            let noise = rng.normal() as f32 * cfg.range_noise;
            (noise, rng.chance(cfg.dropout as f64))
        })
        .collect();
    // Tiles are used when a tile's constant-elevation edges (small circles, while the
    // pyramid's edges are great circles) bow away by less than a quarter of the half-beam
    // margin around them: the bow is ≤ δ²/4 rad for a tile of half-width δ.
    let half_az = azimuth((TILE as f64 + 1.0) / 2.0);
    let margin = if beams > 1 {
        (elev[1] - elev[0]).abs() / 2.0
    } else {
        0.0
    };
    let tiled = allow_tiles && beams > 1 && half_az < 0.2 && half_az * half_az < margin;
    let mut hits: Vec<Option<(f32, Option<super::world::Material>)>> = vec![None; beams * steps];
    let mut tile = RayTile::default();
    let mut ground = [false; TILE_RAYS];
    let mut tile_hits: [Option<Hit>; TILE_RAYS] = std::array::from_fn(|_| None);
    if tiled {
        for b0 in (0..beams).step_by(TILE) {
            let b1 = (b0 + TILE).min(beams);
            for a0 in (0..steps).step_by(TILE) {
                let a1 = (a0 + TILE).min(steps);
                tile.clear();
                for b in b0..b1 {
                    for a in a0..a1 {
                        let d = ego_to_world_dir(pose, &ray(elev[b], azimuth(a as f64)));
                        let (tmax, g) = ground_limit(o, d);
                        ground[tile.len] = g;
                        tile.push(d, tmax);
                    }
                }
                // Half a step beyond the outermost rays in both angles.
                let (e0, e1) = (
                    elev[b0].min(elev[b1 - 1]) - margin,
                    elev[b0].max(elev[b1 - 1]) + margin,
                );
                let (z0, z1) = (azimuth(a0 as f64 - 0.5), azimuth(a1 as f64 - 0.5));
                let corner = |e: f64, az: f64| ego_to_world_dir(pose, &ray(e, az));
                let planes = pyramid_planes(
                    [
                        corner(e0, z0),
                        corner(e0, z1),
                        corner(e1, z1),
                        corner(e1, z0),
                    ],
                    corner(0.5 * (e0 + e1), 0.5 * (z0 + z1)),
                );
                trace_tile(scene, o, &planes, &mut tile, &ground, &mut tile_hits);
                let mut k = 0;
                for b in b0..b1 {
                    for a in a0..a1 {
                        hits[b * steps + a] = tile_hits[k].as_ref().map(|h| (h.t, h.material));
                        k += 1;
                    }
                }
            }
        }
    } else {
        for b in 0..beams {
            for a in 0..steps {
                let d = ego_to_world_dir(pose, &ray(elev[b], azimuth(a as f64)));
                hits[b * steps + a] = trace(scene, o, d).map(|h| (h.t, h.material));
            }
        }
    }
    let mut out = Vec::with_capacity(beams * steps * 5 / 2);
    for b in 0..beams {
        for a in 0..steps {
            let (noise, lost) = draws[b * steps + a];
            let Some((t, material)) = hits[b * steps + a] else {
                continue;
            };
            if lost || t > cfg.max_range {
                continue;
            }
            let dir = ray(elev[b], azimuth(a as f64));
            let r = (t + noise).max(0.05) as f64;
            let p = mount + dir * r;
            let refl = material.map_or(0.2, |m| m.reflectivity());
            out.extend_from_slice(&[p.x as f32, p.y as f32, p.z as f32, refl * 255.0, b as f32]);
        }
    }
    out
}
