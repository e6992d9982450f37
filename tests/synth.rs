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
            let (u, v) = cam.project_cam(&pc);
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
fn jitter_draws_valid_rigs_of_four_to_seven_cameras() {
    let rig = shipped_rig("nuscenes").unwrap();
    let mut s = Synth::new(
        rig,
        4,
        SynthConfig {
            jitter: true,
            ..cfg()
        },
    );
    let mut counts = std::collections::BTreeSet::new();
    for i in 0..24 {
        let f = s.frame(i);
        f.rig.validate().unwrap();
        counts.insert(f.rig.len());
        assert_eq!(f.images.len(), f.rig.len());
        for (img, cam) in f.images.iter().zip(&f.rig.cameras) {
            assert_eq!((cam.width, cam.height), (144, 80));
            assert_eq!(img.len(), 144 * 80 * 3);
        }
    }
    assert!(counts.iter().all(|n| (4..=7).contains(n)), "{counts:?}");
    assert!(counts.len() >= 3, "{counts:?}");
}
