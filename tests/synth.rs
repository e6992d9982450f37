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
