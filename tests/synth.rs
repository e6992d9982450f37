//! Synthetic world: determinism, ground truth consistent with the LiDAR, variety.

use nalgebra::Vector3;
use nexo::calib::shipped_rig;
use nexo::synth::{Synth, SynthConfig};

fn cfg() -> SynthConfig {
    SynthConfig {
        size: Some((144, 80)),
        ..Default::default()
    }
}

#[test]
fn frames_are_deterministic_in_seed_and_index() {
    let rig = shipped_rig("nuscenes").unwrap();
    let a = Synth::new(rig.clone(), 5, cfg()).frame(3);
    let mut s = Synth::new(rig.clone(), 5, cfg());
    let _ = s.frame(0); // a different history must not matter
    let b = s.frame(3);
    assert_eq!(a.images, b.images);
    assert_eq!(a.depths, b.depths);
    assert_eq!(a.lidar, b.lidar);
    let c = Synth::new(rig, 6, cfg()).frame(3);
    assert_ne!(a.images, c.images);
}

#[test]
fn lidar_agrees_with_rendered_depth() {
    let rig = shipped_rig("nuscenes").unwrap();
    let f = Synth::new(rig, 2, cfg()).frame(1);
    assert!(f.lidar.len() / 5 > 15_000, "{} points", f.lidar.len() / 5);
    let (mut n, mut good) = (0, 0);
    for (ci, cam) in f.rig.cameras.iter().enumerate() {
        for p in f.lidar.chunks_exact(5) {
            let pc = cam.ego_to_cam(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
            if pc.z < 1.0 {
                continue;
            }
            let Some((u, v)) = cam.project_cam(&pc) else {
                continue;
            };
            if !cam.contains(u, v) {
                continue;
            }
            let (iu, iv) = (u.round() as usize, v.round() as usize);
            let gt = f.depths[ci][iv * cam.width as usize + iu] as f64;
            if gt <= 0.0 {
                continue;
            }
            n += 1;
            if ((gt - pc.z) / pc.z).abs() < 0.05 {
                good += 1;
            }
        }
    }
    // Parallax between the roof LiDAR and the cameras and depth edges explain the rest.
    assert!(n > 2_000, "{n}");
    assert!(good as f64 / n as f64 > 0.8, "{good}/{n}");
}

#[test]
fn depth_varies_from_near_to_far_and_sky_is_zero() {
    let rig = shipped_rig("nuscenes").unwrap();
    let mut s = Synth::new(
        rig,
        8,
        SynthConfig {
            scene_length: 1,
            ..cfg()
        },
    );
    let mut d: Vec<f32> = Vec::new();
    let mut sky = 0usize;
    let mut total = 0usize;
    for i in 0..4 {
        for depth in s.frame(i).depths {
            total += depth.len();
            sky += depth.iter().filter(|x| **x == 0.0).count();
            d.extend(depth.iter().copied().filter(|x| *x > 0.0));
        }
    }
    d.sort_by(f32::total_cmp);
    let q = |p: f64| d[((d.len() - 1) as f64 * p) as usize];
    assert!(q(0.05) < 6.0, "5th percentile {}", q(0.05));
    assert!(q(0.95) > 35.0, "95th percentile {}", q(0.95));
    assert!(d.iter().all(|x| x.is_finite() && *x < 300.0));
    assert!(sky > 0 && sky < total / 2, "sky {sky} of {total}");
}

#[test]
fn jitter_draws_valid_rigs_of_four_to_seven_cameras_once_per_scene() {
    let rig = shipped_rig("nuscenes").unwrap();
    let c = SynthConfig {
        jitter: true,
        scene_length: 3,
        ..cfg()
    };
    let mut s = Synth::new(rig, 4, c);
    let mut counts = std::collections::BTreeSet::new();
    for scene in 0..16u64 {
        let first = s.frame(scene * 3);
        first.rig.validate().unwrap();
        counts.insert(first.rig.len());
        assert_eq!(first.images.len(), first.rig.len());
        for (img, cam) in first.images.iter().zip(&first.rig.cameras) {
            assert_eq!((cam.width, cam.height), (144, 80));
            assert_eq!(img.len(), 144 * 80 * 3);
        }
        // The other frames of the scene: the same rig, the ego moved on at 10 Hz.
        let next = s.frame(scene * 3 + 2);
        assert_eq!(next.scene, first.scene);
        assert_eq!(
            next.rig, first.rig,
            "scene {scene}: the rig changed within a scene"
        );
        assert_eq!(next.timestamp_us - first.timestamp_us, 200_000);
    }
    assert!(counts.iter().all(|n| (4..=7).contains(n)), "{counts:?}");
    assert!(counts.len() >= 3, "{counts:?}");
}

#[test]
fn world_to_ego_inverts_the_renderers_ego_to_world() {
    use nalgebra::Vector3;
    use nexo::synth::render::ego_to_world_point;
    use nexo::synth::world::Pose;
    let pose = Pose {
        x: 12.5,
        y: -3.25,
        yaw: 0.3,
    };
    let m = pose.world_to_ego();
    let p = Vector3::new(4.0, -1.5, 1.2);
    let w = ego_to_world_point(&pose, &p);
    for (r, want) in m.iter().take(3).zip([p.x, p.y, p.z]) {
        let got = r[0] * w[0] as f64 + r[1] * w[1] as f64 + r[2] * w[2] as f64 + r[3];
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }
}

/// The tiled renderer (rays walking the BVH 64 at a time) against the one-ray-at-a-time
/// reference on whole frames of two worlds, with shadows: depth must be identical (the same
/// nearest distance per ray); colour may differ only where two surfaces lie at exactly the
/// same distance (which one wins is traversal order), so nearly every pixel is identical.
#[test]
fn tiled_renderer_matches_the_per_ray_reference() {
    use nexo::synth::render::{render_camera, render_camera_per_ray};
    use nexo::synth::world::World;
    let rig = shipped_rig("nuscenes").unwrap().resized(150, 86); // tiles cut at the edges
    let (mut same, mut total) = (0usize, 0usize);
    for (seed, t) in [(3u64, 0.0), (11, 2.5)] {
        let world = World::generate(seed);
        let scene = world.scene(t);
        let pose = world.ego_pose(t);
        for cam in &rig.cameras {
            let n = (cam.width * cam.height) as usize;
            let (mut rgb_a, mut depth_a) = (vec![0u8; 3 * n], vec![0f32; n]);
            let (mut rgb_b, mut depth_b) = (vec![1u8; 3 * n], vec![1f32; n]);
            render_camera(&scene, &pose, cam, &mut rgb_a, &mut depth_a, true);
            render_camera_per_ray(&scene, &pose, cam, &mut rgb_b, &mut depth_b, true);
            assert_eq!(depth_a, depth_b, "{}: depth differs", cam.name);
            same += rgb_a
                .chunks(3)
                .zip(rgb_b.chunks(3))
                .filter(|(a, b)| a == b)
                .count();
            total += n;
        }
    }
    assert!(
        same as f64 >= 0.999 * total as f64,
        "{same} of {total} pixels equal"
    );
}

/// The tiled LiDAR sweep against the one-ray-at-a-time reference: the same points.
#[test]
fn tiled_lidar_matches_the_per_ray_reference() {
    use nexo::rng::Rng;
    use nexo::synth::lidar::{scan, scan_per_ray, LidarConfig};
    use nexo::synth::world::World;
    for (seed, t) in [(3u64, 0.0), (11, 2.5)] {
        let world = World::generate(seed);
        let scene = world.scene(t);
        let pose = world.ego_pose(t);
        let cfg = LidarConfig::default();
        let a = scan(&scene, &pose, &cfg, &mut Rng::new(5));
        let b = scan_per_ray(&scene, &pose, &cfg, &mut Rng::new(5));
        assert_eq!(a.len(), b.len());
        // Positions and rings identical; the intensity may differ only at exact ties.
        let same = a.chunks(5).zip(b.chunks(5)).filter(|(p, q)| p == q).count();
        for (p, q) in a.chunks(5).zip(b.chunks(5)) {
            assert_eq!((p[0], p[1], p[2], p[4]), (q[0], q[1], q[2], q[4]));
        }
        assert!(
            same as f64 >= 0.999 * (a.len() / 5) as f64,
            "{same} of {}",
            a.len() / 5
        );
    }
}

/// `--depth-range` datasets: every camera's depth and anchors are range along the ray, the
/// same frame's z-depth divided by the cosine of each pixel's ray (independently taken here
/// through `ray_cam`), a fisheye's unchanged; pixels without a hit stay 0.
#[test]
fn range_datasets_hold_range_along_the_ray_for_every_lens() {
    use nexo::npy;
    use nexo::synth::dataset::{write_dataset, DatasetOptions};
    let rig = shipped_rig("nuscenes").unwrap();
    // Scene 0 of seed 4 draws plumb_bob lenses (share 0), scene 0 of seed 5 a fisheye rig.
    for (seed, fisheye_share) in [(4u64, 0.0), (5, 1.0)] {
        let cfg = SynthConfig {
            size: Some((144, 80)),
            jitter: true,
            lenses: true,
            fisheye_share,
            ..Default::default()
        };
        let synth = Synth::new(rig.clone(), seed, cfg.clone());
        let root = std::env::temp_dir().join(format!("nexo_range_{}_{seed}", std::process::id()));
        let mut dirs = Vec::new();
        for range in [false, true] {
            let out = root.join(if range { "range" } else { "camera" });
            let opts = DatasetOptions {
                frames: 1,
                patch: 16,
                anchors: 256,
                threads: 1,
                range,
            };
            write_dataset(&synth, &out, &opts, seed, &|| {}).unwrap();
            let manifest = std::fs::read_to_string(out.join("manifest.json")).unwrap();
            let want = if range { "\"range\"" } else { "\"camera\"" };
            assert!(manifest.contains(&format!("\"depth_quantity\": {want}")));
            dirs.push(out.join("frames/000000"));
        }
        let f = Synth::new(rig.clone(), seed, cfg).frame(0);
        let mut lensed = 0;
        for cam in &f.rig.cameras {
            let load = |d: &std::path::Path| {
                npy::load::<f32>(&d.join(format!("{}.depth.npy", cam.name)))
                    .unwrap()
                    .1
            };
            let (own, range) = (load(&dirs[0]), load(&dirs[1]));
            lensed += usize::from(cam.lens.model() != nexo::calib::LensModel::Pinhole);
            let w = cam.width as usize;
            let mut hits = 0;
            for (i, (&d, &r)) in own.iter().zip(&range).enumerate() {
                if d == 0.0 {
                    assert_eq!(r, 0.0, "{}: pixel {i} has no hit", cam.name);
                    continue;
                }
                hits += 1;
                let ray = cam.ray_cam((i % w) as f64, (i / w) as f64).unwrap();
                let want = if cam.depth_is_range() {
                    d as f64
                } else {
                    d as f64 / (ray.z / ray.norm())
                };
                assert!(
                    (r as f64 - want).abs() <= 1e-5 * want,
                    "{}: pixel {i}: range {r}, expected {want}",
                    cam.name
                );
            }
            assert!(hits > 1000, "{}: {hits} hits", cam.name);
        }
        assert!(lensed > 0, "seed {seed} drew no lens");
        // The anchors ((pixel + ½) / size, the pixel-edge convention of the network's
        // sampling): where both datasets hold an anchor at the
        // same pixel, its range is its z over the cosine of that pixel's ray.
        let a = |d: &std::path::Path| npy::load::<f32>(&d.join("anchors.npy")).unwrap().1;
        let (own, range) = (a(&dirs[0]), a(&dirs[1]));
        let per_cam = own.len() / f.rig.len();
        let mut matched = 0;
        for (c, cam) in f.rig.cameras.iter().enumerate() {
            let slot = |t: &[f32]| t[c * per_cam..(c + 1) * per_cam].to_vec();
            let (own, range) = (slot(&own), slot(&range));
            for q in range.chunks(3).filter(|q| q[2] > 0.0) {
                let Some(p) = own
                    .chunks(3)
                    .find(|p| p[2] > 0.0 && (p[0], p[1]) == (q[0], q[1]))
                else {
                    continue;
                };
                matched += 1;
                let u = q[0] as f64 * cam.width as f64 - 0.5;
                let v = q[1] as f64 * cam.height as f64 - 0.5;
                let ray = cam.ray_cam(u, v).unwrap();
                let cos = if cam.depth_is_range() {
                    1.0
                } else {
                    ray.z / ray.norm()
                };
                let want = p[2] as f64 / cos;
                assert!(
                    (q[2] as f64 - want).abs() <= 1e-5 * want,
                    "{}: anchor at ({u}, {v}): range {}, expected {want}",
                    cam.name,
                    q[2]
                );
            }
        }
        assert!(matched > 100, "seed {seed}: {matched} anchors matched");
        std::fs::remove_dir_all(&root).ok();
    }
}
