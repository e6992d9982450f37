//! Ray-cast camera renderer: RGB u8 and ground-truth metric depth (z along the optical
//! axis, metres; 0 where the ray meets only sky) for any pinhole camera.

use nalgebra::Vector3;

use super::bvh::{add_scaled, dot, V3};
use super::rng::{fbm, hash01};
use super::world::{Material, Pose, Scene};
use crate::calib::Camera;

/// Rays that travel further than this (m) see sky; ground truth is 0 there.
pub const MAX_DEPTH_RANGE: f32 = 300.0;

/// Rotates an ego-frame vector into the world frame for `pose`.
#[inline]
pub fn ego_to_world_dir(pose: &Pose, v: &Vector3<f64>) -> V3 {
    let (s, c) = pose.yaw.sin_cos();
    [
        (c * v.x - s * v.y) as f32,
        (s * v.x + c * v.y) as f32,
        v.z as f32,
    ]
}

/// Ego-frame point → world.
#[inline]
pub fn ego_to_world_point(pose: &Pose, p: &Vector3<f64>) -> V3 {
    let d = ego_to_world_dir(pose, p);
    [d[0] + pose.x as f32, d[1] + pose.y as f32, d[2]]
}

/// What a ray hits: distance, normal, point and material (`None` = ground).
pub struct Hit {
    pub t: f32,
    pub normal: V3,
    pub point: V3,
    pub material: Option<Material>,
}

/// Nearest hit along a world-frame ray, or `None` (sky).
pub fn trace(scene: &Scene<'_>, o: V3, d: V3) -> Option<Hit> {
    let mut tmax = MAX_DEPTH_RANGE;
    let mut ground = false;
    if d[2] < -1e-6 {
        let t = -o[2] / d[2];
        if t > 0.0 && t < tmax {
            tmax = t;
            ground = true;
        }
    }
    if let Some((t, n, i)) = scene.bvh.hit(o, d, tmax) {
        return Some(Hit {
            t,
            normal: n,
            point: add_scaled(o, d, t),
            material: Some(scene.materials[i]),
        });
    }
    ground.then(|| Hit {
        t: tmax,
        normal: [0.0, 0.0, 1.0],
        point: add_scaled(o, d, tmax),
        material: None,
    })
}

fn albedo(scene: &Scene<'_>, hit: &Hit) -> V3 {
    let [x, y, z] = hit.point;
    let n = hit.normal;
    match hit.material {
        None => scene.world.ground_albedo(x, y),
        Some(Material::Pavement { tint }) => {
            if n[2] > 0.5 {
                let tile = 0.5 + 0.2 * tint;
                let line = x.rem_euclid(tile) < 0.03 || y.rem_euclid(tile) < 0.03;
                let g = 0.50 + 0.12 * tint + 0.06 * fbm(x * 2.0, y * 2.0, 9)
                    - if line { 0.15 } else { 0.0 };
                [g, g * 0.98, g * 0.95]
            } else {
                [0.68, 0.67, 0.65] // kerb stone
            }
        }
        Some(Material::Facade {
            base,
            window,
            floor,
            bay,
            seed,
            shop,
        }) => {
            if n[2].abs() > 0.5 {
                return [0.30, 0.29, 0.30];
            }
            let s = if n[0].abs() > 0.5 { y } else { x };
            let level = (z / floor).floor();
            let zf = z - level * floor;
            let cell = (s / bay).floor();
            let sb = s - cell * bay;
            let grain = 0.9 + 0.15 * fbm(s * 1.3, z * 1.3, seed as u64);
            let mut c = [base[0] * grain, base[1] * grain, base[2] * grain];
            if level < 1.0 && shop {
                if zf > 0.4 && zf < floor - 0.4 && sb > 0.15 * bay {
                    c = [window[0] * 1.4, window[1] * 1.4, window[2] * 1.4];
                }
            } else if zf > 0.9 && zf < floor - 0.5 && sb > 0.25 * bay && sb < 0.78 * bay {
                let lit = hash01(cell as i64, level as i64, 1, seed as u64);
                let k = if lit > 0.85 { 2.6 } else { 0.8 + 0.5 * lit };
                c = [window[0] * k, window[1] * k, window[2] * k];
            } else if (zf - 0.8).abs() < 0.08 {
                c = [c[0] * 0.8, c[1] * 0.8, c[2] * 0.8]; // sill line
            }
            c
        }
        Some(Material::Paint { color }) => color,
        Some(Material::Glass) => {
            let sky = 0.08 + 0.12 * n[2].max(0.0);
            [sky, sky + 0.02, sky + 0.05]
        }
        Some(Material::Tyre) => [0.05, 0.05, 0.05],
        Some(Material::Metal { shade }) => [shade, shade, shade * 1.05],
        Some(Material::Trunk) => {
            let g = 0.7 + 0.4 * fbm(z * 3.0, x + y, 5);
            [0.33 * g, 0.24 * g, 0.15 * g]
        }
        Some(Material::Foliage { tint, seed }) => {
            let g = 0.55 + 0.7 * fbm(x * 2.5 + z, y * 2.5 - z, seed as u64);
            [tint[0] * g, tint[1] * g, tint[2] * g]
        }
        Some(Material::Clothes { color }) => color,
    }
}

/// Sky radiance along a world direction.
pub fn sky_color(scene: &Scene<'_>, d: V3) -> V3 {
    let s = &scene.world.sky;
    let e = d[2].max(0.0).sqrt();
    let glow = dot(d, s.sun).max(0.0).powi(48) * 0.6;
    let cloud = if d[2] > 0.02 {
        let k = 1.0 / d[2];
        0.25 * (fbm(d[0] * k * 0.8, d[1] * k * 0.8, scene.world.seed ^ 0xC10D) - 0.45).max(0.0)
    } else {
        0.0
    };
    let mut c = [0.0; 3];
    for i in 0..3 {
        c[i] = s.horizon[i] + (s.zenith[i] - s.horizon[i]) * e + glow + cloud;
    }
    c
}

/// Shaded colour of a hit: ambient + sun with a shadow ray, then haze.
pub fn shade(scene: &Scene<'_>, hit: &Hit, d: V3, shadows: bool) -> V3 {
    let s = &scene.world.sky;
    let a = albedo(scene, hit);
    let ndl = dot(hit.normal, s.sun).max(0.0);
    let lit = if ndl > 0.0 && shadows {
        let o = add_scaled(hit.point, hit.normal, 0.02);
        if scene.bvh.occluded(o, s.sun, 200.0) {
            0.0
        } else {
            ndl
        }
    } else {
        ndl
    };
    let light = 0.42 + 0.68 * lit;
    let fog = 1.0 - (-hit.t / s.haze).exp();
    let mut c = [0.0; 3];
    for i in 0..3 {
        c[i] = (a[i] * light) * (1.0 - fog) + s.horizon[i] * fog;
    }
    let _ = d;
    c
}

#[inline]
fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

/// Renders one camera: `rgb` is W·H·3 bytes (row-major, RGB), `depth` W·H metres.
pub fn render_camera(
    scene: &Scene<'_>,
    pose: &Pose,
    cam: &Camera,
    rgb: &mut [u8],
    depth: &mut [f32],
    shadows: bool,
) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    assert_eq!(rgb.len(), w * h * 3);
    assert_eq!(depth.len(), w * h);
    let o = ego_to_world_point(pose, &cam.translation);
    let exposure = scene.world.sky.exposure;
    for v in 0..h {
        for u in 0..w {
            let rc = cam.ray_cam(u as f64, v as f64);
            let d = ego_to_world_dir(pose, &(cam.rotation * rc));
            let i = v * w + u;
            let c = match trace(scene, o, d) {
                Some(hit) => {
                    depth[i] = hit.t * rc.z as f32;
                    shade(scene, &hit, d, shadows)
                }
                None => {
                    depth[i] = 0.0;
                    sky_color(scene, d)
                }
            };
            // Per-pixel sensor noise, deterministic in the pixel and the scene seed.
            let noise = (hash01(u as i64, v as i64, i as i64, scene.world.seed) - 0.5) * 0.02;
            for k in 0..3 {
                rgb[i * 3 + k] = to_u8(c[k] * exposure + noise);
            }
        }
    }
}
