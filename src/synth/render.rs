//! Ray-cast camera renderer: RGB u8 and ground-truth metric depth (z along the optical
//! axis, metres; 0 where the ray meets only sky) for any pinhole camera.

use nalgebra::Vector3;

use super::bvh::{add_scaled, dot, pyramid_planes, RayTile, TILE_RAYS, V3};
use super::noise::{fbm, hash01};
use super::world::{Material, Pose, Scene};
use crate::calib::Camera;

/// Rays that travel further than this (m) see sky; ground truth is 0 there.
pub(crate) const MAX_DEPTH_RANGE: f32 = 300.0;

/// Rotates an ego-frame vector into the world frame for `pose`.
#[inline]
pub fn ego_to_world_dir(pose: &Pose, v: &Vector3<f64>) -> V3 {
    yaw_rotate(pose.yaw.sin_cos(), v)
}

/// Rotates by the yaw whose (sin, cos) is `sc` (hoisted out of per-pixel loops).
#[inline]
fn yaw_rotate((s, c): (f64, f64), v: &Vector3<f64>) -> V3 {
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

/// Where a ray stops if it meets no object: the ground (true) or the sky at
/// [`MAX_DEPTH_RANGE`] (false).
#[inline]
pub(super) fn ground_limit(o: V3, d: V3) -> (f32, bool) {
    if d[2] < -1e-6 {
        let t = -o[2] / d[2];
        if t > 0.0 && t < MAX_DEPTH_RANGE {
            return (t, true);
        }
    }
    (MAX_DEPTH_RANGE, false)
}

/// Nearest hit along a world-frame ray, or `None` (sky).
pub fn trace(scene: &Scene<'_>, o: V3, d: V3) -> Option<Hit> {
    let (tmax, ground) = ground_limit(o, d);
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

/// [`trace`] for a tile of rays from `o` inside the pyramid `planes`, pushed with the
/// limits of [`ground_limit`] (`ground[k]`: ray k stops at the ground): `hits[k]` is what
/// `trace` gives for ray k (the same distance; at an exact tie of two surfaces either).
pub(super) fn trace_tile(
    scene: &Scene<'_>,
    o: V3,
    planes: &[V3; 4],
    tile: &mut RayTile,
    ground: &[bool],
    hits: &mut [Option<Hit>],
) {
    scene.bvh.hit_tile(o, planes, tile);
    for k in 0..tile.len {
        let (d, t) = (tile.dir[k], tile.tmax[k]);
        hits[k] = if tile.shape[k] != u32::MAX {
            Some(Hit {
                t,
                normal: tile.normal[k],
                point: add_scaled(o, d, t),
                material: Some(scene.materials[tile.shape[k] as usize]),
            })
        } else {
            ground[k].then(|| Hit {
                t,
                normal: [0.0, 0.0, 1.0],
                point: add_scaled(o, d, t),
                material: None,
            })
        };
    }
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

/// Shadow rays leave a surface this far along its normal (no self-hit) towards the sun,
/// and look this far.
const SHADOW_OFFSET: f32 = 0.02;
const SHADOW_RANGE: f32 = 200.0;

/// Where the shadow ray of a hit starts, when the surface faces the sun (else it is unlit
/// by the sun anyway).
#[inline]
fn shadow_origin(scene: &Scene<'_>, hit: &Hit) -> Option<V3> {
    (dot(hit.normal, scene.world.sky.sun) > 0.0)
        .then(|| add_scaled(hit.point, hit.normal, SHADOW_OFFSET))
}

/// Shaded colour of a hit: ambient + sun (none when `in_shadow`), then haze.
pub fn shade(scene: &Scene<'_>, hit: &Hit, in_shadow: bool) -> V3 {
    let s = &scene.world.sky;
    let a = albedo(scene, hit);
    let ndl = dot(hit.normal, s.sun).max(0.0);
    let lit = if in_shadow { 0.0 } else { ndl };
    let light = 0.42 + 0.68 * lit;
    let fog = 1.0 - (-hit.t / s.haze).exp();
    let mut c = [0.0; 3];
    for i in 0..3 {
        c[i] = (a[i] * light) * (1.0 - fog) + s.horizon[i] * fog;
    }
    c
}

#[inline]
fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

/// Colour of one pixel from its shaded radiance: exposure and per-pixel sensor noise,
/// deterministic in the pixel and the scene seed.
#[inline]
fn write_pixel(scene: &Scene<'_>, u: usize, v: usize, w: usize, c: V3, rgb: &mut [u8]) {
    let i = v * w + u;
    let exposure = scene.world.sky.exposure;
    let noise = (hash01(u as i64, v as i64, i as i64, scene.world.seed) - 0.5) * 0.02;
    for k in 0..3 {
        rgb[i * 3 + k] = to_u8(c[k] * exposure + noise);
    }
}

/// Tile edge in pixels (tiles of [`TILE_RAYS`] rays).
const TILE: usize = 8;

/// Renders one camera: `rgb` is W·H·3 bytes (row-major, RGB), `depth` W·H metres.
///
/// Rays are cast in 8×8 tiles that walk the BVH together ([`crate::synth::bvh::RayTile`]):
/// the same nearest hits and shadows as [`render_camera_per_ray`], a node tested once per
/// tile instead of once per ray. The tile's bounding pyramid holds its rays only for a
/// pinhole; a camera with a lens model renders one ray at a time.
pub fn render_camera(
    scene: &Scene<'_>,
    pose: &Pose,
    cam: &Camera,
    rgb: &mut [u8],
    depth: &mut [f32],
    shadows: bool,
) {
    if cam.lens.model() != crate::calib::LensModel::Pinhole {
        return render_camera_per_ray(scene, pose, cam, rgb, depth, shadows);
    }
    let (w, h) = (cam.width as usize, cam.height as usize);
    assert_eq!(rgb.len(), w * h * 3);
    assert_eq!(depth.len(), w * h);
    let o = ego_to_world_point(pose, &cam.translation);
    let yaw = pose.yaw.sin_cos();
    // A pinhole (checked above): every pixel has a ray.
    let ray = |u: f64, v: f64| cam.ray_cam_clamped(u, v);
    let dir = |u: f64, v: f64| yaw_rotate(yaw, &(cam.rotation * ray(u, v)));
    let mut tile = RayTile::default();
    let mut z = [0f32; TILE_RAYS];
    let mut ground = [false; TILE_RAYS];
    let mut hits: [Option<Hit>; TILE_RAYS] = std::array::from_fn(|_| None);
    let mut origins = [[0f32; 3]; TILE_RAYS];
    let mut shadowed_of = [usize::MAX; TILE_RAYS];
    let mut occluded = [false; TILE_RAYS];
    for ty in (0..h).step_by(TILE) {
        let v1 = (ty + TILE).min(h);
        for tx in (0..w).step_by(TILE) {
            let u1 = (tx + TILE).min(w);
            tile.clear();
            for v in ty..v1 {
                for u in tx..u1 {
                    let rc = ray(u as f64, v as f64);
                    let d = yaw_rotate(yaw, &(cam.rotation * rc));
                    let (tmax, g) = ground_limit(o, d);
                    z[tile.len] = rc.z as f32;
                    ground[tile.len] = g;
                    tile.push(d, tmax);
                }
            }
            // The pyramid through the tile's outer pixel edges (half a pixel beyond the
            // outermost pixel centres) holds every ray of the tile with room to spare.
            let (a, b) = (tx as f64 - 0.5, u1 as f64 - 0.5);
            let (c, e) = (ty as f64 - 0.5, v1 as f64 - 0.5);
            let planes = pyramid_planes(
                [dir(a, c), dir(b, c), dir(b, e), dir(a, e)],
                dir(0.5 * (a + b), 0.5 * (c + e)),
            );
            trace_tile(scene, o, &planes, &mut tile, &ground, &mut hits);
            let mut n_shadow = 0;
            for k in 0..tile.len {
                shadowed_of[k] = usize::MAX;
                if let Some(p) = hits[k]
                    .as_ref()
                    .filter(|_| shadows)
                    .and_then(|hit| shadow_origin(scene, hit))
                {
                    origins[n_shadow] = p;
                    shadowed_of[k] = n_shadow;
                    n_shadow += 1;
                }
            }
            let sun = scene.world.sky.sun;
            scene
                .bvh
                .occluded_tile(&origins[..n_shadow], sun, SHADOW_RANGE, &mut occluded);
            let mut k = 0;
            for v in ty..v1 {
                for u in tx..u1 {
                    let i = v * w + u;
                    let c = match &hits[k] {
                        Some(hit) => {
                            depth[i] = hit.t * z[k];
                            let j = shadowed_of[k];
                            shade(scene, hit, j != usize::MAX && occluded[j])
                        }
                        None => {
                            depth[i] = 0.0;
                            sky_color(scene, tile.dir[k])
                        }
                    };
                    write_pixel(scene, u, v, w, c, rgb);
                    k += 1;
                }
            }
        }
    }
}

/// [`render_camera`] one ray at a time ([`trace`] and [`Bvh::occluded`] per pixel): the
/// reference the tiled renderer is tested and benchmarked against, and the renderer of
/// cameras with a lens model (each pixel's ray through the lens's unprojection; a pixel
/// outside the lens's domain is black with depth 0). Depth is the camera's quantity:
/// z-depth, or range along the ray for a fisheye.
///
/// [`Bvh::occluded`]: crate::synth::bvh::Bvh::occluded
pub fn render_camera_per_ray(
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
    let range = cam.depth_is_range();
    for v in 0..h {
        for u in 0..w {
            let i = v * w + u;
            let Some(rc) = cam.ray_cam(u as f64, v as f64) else {
                depth[i] = 0.0;
                rgb[i * 3..i * 3 + 3].fill(0);
                continue;
            };
            let d = ego_to_world_dir(pose, &(cam.rotation * rc));
            let c = match trace(scene, o, d) {
                Some(hit) => {
                    depth[i] = if range { hit.t } else { hit.t * rc.z as f32 };
                    let in_shadow = shadows
                        && shadow_origin(scene, &hit).is_some_and(|p| {
                            scene.bvh.occluded(p, scene.world.sky.sun, SHADOW_RANGE)
                        });
                    shade(scene, &hit, in_shadow)
                }
                None => {
                    depth[i] = 0.0;
                    sky_color(scene, d)
                }
            };
            write_pixel(scene, u, v, w, c, rgb);
        }
    }
}
