//! LiDAR anchors against a brute-force f64 reference.

use nalgebra::Vector3;
use nexo::anchors::{AnchorConfig, AnchorProjector, BeamFilter, PointCloud, MAX_ANCHORS};
use nexo::calib::shipped_rig;
use nexo::rng::Rng;

const W: u32 = 288;
const H: u32 = 160;

fn random_cloud(n: usize, seed: u64) -> Vec<f32> {
    let mut r = Rng::new(seed);
    let mut v = Vec::with_capacity(n * 5);
    for i in 0..n {
        let (az, dist) = (r.range(-3.2, 3.2), r.range(0.2, 90.0));
        v.extend_from_slice(&[
            (dist * az.cos()) as f32,
            (dist * az.sin()) as f32,
            r.range(-1.0, 6.0) as f32,
            (r.f64() * 255.0) as f32,
            (i % 32) as f32,
        ]);
    }
    v
}

/// Brute force: every point projected with the f64 camera model, per camera.
fn reference(cloud: &[f32], cfg: &AnchorConfig) -> Vec<Vec<(f64, f64, f64)>> {
    let rig = shipped_rig("nuscenes").unwrap();
    rig.cameras
        .iter()
        .map(|c| {
            let c = c.resized(W, H);
            cloud
                .chunks_exact(5)
                .filter(|p| p[..3].iter().all(|x| x.is_finite()))
                .filter_map(|p| {
                    let pc = c.ego_to_cam(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
                    if pc.z <= cfg.min_depth as f64 || pc.z > cfg.max_depth as f64 {
                        return None;
                    }
                    let (u, v) = c.project_cam(&pc).unwrap();
                    let (un, vn) = ((u + 0.5) / W as f64, (v + 0.5) / H as f64);
                    ((0.0..1.0).contains(&un) && (0.0..1.0).contains(&vn)).then_some((un, vn, pc.z))
                })
                .collect()
        })
        .collect()
}

fn check_against_reference(cloud: &[f32], count: usize) {
    let rig = shipped_rig("nuscenes").unwrap();
    let cfg = AnchorConfig {
        count,
        ..Default::default()
    };
    let mut proj = AnchorProjector::new(&rig, W, H, cfg).unwrap();
    let (gx, gy) = proj.cell_grid();
    let set = proj.project(PointCloud::new(cloud, 5).unwrap(), BeamFilter::All);
    let refs = reference(cloud, &cfg);
    let cell = |u: f64, v: f64| {
        (
            ((u * gx as f64) as usize).min(gx - 1),
            ((v * gy as f64) as usize).min(gy - 1),
        )
    };
    let mut total_in_view = 0;
    for (cam, (anchors, pts)) in set.cameras.iter().zip(&refs).enumerate() {
        total_in_view += pts.len();
        let mut occupied: Vec<(usize, usize)> = pts.iter().map(|p| cell(p.0, p.1)).collect();
        occupied.sort();
        occupied.dedup();
        assert_eq!(
            anchors.len(),
            occupied.len().min(count),
            "camera {cam}: count"
        );
        let mut seen_cells = Vec::new();
        for a in anchors {
            // Each anchor is a real point (f32 vs f64 projection within 1e-4 relative).
            let m = pts
                .iter()
                .find(|p| {
                    (p.0 - a.u as f64).abs() < 1e-4
                        && (p.1 - a.v as f64).abs() < 1e-4
                        && (p.2 - a.depth as f64).abs() < 1e-3 * p.2
                })
                .unwrap_or_else(|| panic!("camera {cam}: anchor {a:?} is not a projected point"));
            // ... and the nearest point of its cell.
            let c = cell(m.0, m.1);
            let nearest = pts
                .iter()
                .filter(|p| cell(p.0, p.1) == c)
                .map(|p| p.2)
                .fold(f64::INFINITY, f64::min);
            assert!(
                (a.depth as f64 - nearest).abs() < 1e-3 * nearest,
                "camera {cam}: not the nearest in its cell"
            );
            seen_cells.push(c);
        }
        let n = seen_cells.len();
        seen_cells.dedup();
        assert_eq!(
            seen_cells.len(),
            n,
            "one anchor per cell, in row-major order"
        );
    }
    assert_eq!(set.stats.in_view as usize, total_in_view);
}

#[test]
fn anchors_match_brute_force_on_random_clouds() {
    for (n, seed, count) in [
        (0, 1, 256),
        (50, 2, 256),
        (2_000, 3, 256),
        (34_000, 4, 256),
        (34_000, 5, 64),
        (5_000, 6, MAX_ANCHORS),
    ] {
        check_against_reference(&random_cloud(n, seed), count);
    }
}

#[test]
fn selection_covers_the_image_evenly_and_ignores_point_order() {
    let rig = shipped_rig("nuscenes").unwrap();
    let cloud = random_cloud(120_000, 9);
    let mut proj = AnchorProjector::new(&rig, W, H, AnchorConfig::default()).unwrap();
    let a: Vec<_> = proj
        .project(PointCloud::new(&cloud, 5).unwrap(), BeamFilter::All)
        .cameras[0]
        .to_vec();
    assert_eq!(a.len(), 256);
    // Every quarter of the image height band that has points gets anchors (not the first
    // 256 points in array order, which would cluster nowhere in particular).
    let rows_hit = (0..4)
        .filter(|q| a.iter().any(|x| (x.v * 4.0) as usize == *q))
        .count();
    let cols_hit = (0..4)
        .filter(|q| a.iter().any(|x| (x.u * 4.0) as usize == *q))
        .count();
    assert!(
        rows_hit >= 3 && cols_hit == 4,
        "rows {rows_hit} cols {cols_hit}"
    );
    // Reversing the order of points gives the same anchors (no ties in random data).
    let mut rev = Vec::with_capacity(cloud.len());
    for p in cloud.chunks_exact(5).rev() {
        rev.extend_from_slice(p);
    }
    let b: Vec<_> = proj
        .project(PointCloud::new(&rev, 5).unwrap(), BeamFilter::All)
        .cameras[0]
        .to_vec();
    assert_eq!(a, b);
}

#[test]
fn nonfinite_points_are_skipped_and_counted() {
    let rig = shipped_rig("nuscenes").unwrap();
    let mut cloud = random_cloud(3_000, 11);
    let clean = cloud.clone();
    let mut proj = AnchorProjector::new(&rig, W, H, AnchorConfig::default()).unwrap();
    let expect: Vec<Vec<_>> = proj
        .project(PointCloud::new(&clean, 5).unwrap(), BeamFilter::All)
        .cameras
        .iter()
        .map(|c| c.to_vec())
        .collect();
    let mut poisoned = Vec::new();
    for (k, bad) in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY]
        .iter()
        .enumerate()
    {
        let mut p = vec![1.0, 2.0, 3.0, 0.0, 0.0];
        p[k] = *bad;
        poisoned.extend_from_slice(&p);
    }
    cloud.extend_from_slice(&poisoned);
    let set = proj.project(PointCloud::new(&cloud, 5).unwrap(), BeamFilter::All);
    assert_eq!(set.stats.nonfinite, 3);
    for (a, b) in set.cameras.iter().zip(&expect) {
        assert_eq!(a.as_slice(), b.as_slice());
        assert!(a
            .iter()
            .all(|x| x.u.is_finite() && x.v.is_finite() && x.depth.is_finite()));
    }
    // All-NaN cloud: no anchors, no panic.
    let nan = vec![f32::NAN; 5 * 100];
    let set = proj.project(PointCloud::new(&nan, 5).unwrap(), BeamFilter::All);
    assert_eq!((set.stats.nonfinite, set.stats.selected), (100, 0));
}

#[test]
fn tensors_and_mask_layout() {
    let rig = shipped_rig("nuscenes").unwrap();
    let cloud = random_cloud(500, 12);
    let mut proj = AnchorProjector::new(
        &rig,
        W,
        H,
        AnchorConfig {
            count: 32,
            ..Default::default()
        },
    )
    .unwrap();
    let set = proj.project(PointCloud::new(&cloud, 5).unwrap(), BeamFilter::All);
    let mut a = vec![9.0f32; 6 * 32 * 3];
    let mut m = vec![9.0f32; 6 * 32];
    set.write_tensors(32, &mut a, &mut m);
    for c in 0..6 {
        let n = set.cameras[c].len();
        for i in 0..32 {
            let valid = m[c * 32 + i];
            assert_eq!(valid, if i < n { 1.0 } else { 0.0 });
            if i >= n {
                assert_eq!(&a[(c * 32 + i) * 3..(c * 32 + i) * 3 + 3], &[0.0, 0.0, 0.0]);
            } else {
                assert!(a[(c * 32 + i) * 3 + 2] > 0.5);
            }
        }
    }
}

#[test]
fn beam_subsets_keep_every_kth_ring() {
    let rig = shipped_rig("nuscenes").unwrap();
    let cloud = random_cloud(32_000, 13);
    let mut proj = AnchorProjector::new(&rig, W, H, AnchorConfig::default()).unwrap();
    for keep in [32u32, 8, 4] {
        let s = proj
            .project(PointCloud::new(&cloud, 5).unwrap(), BeamFilter::hdl32(keep))
            .stats;
        assert_eq!(s.points - s.filtered, 32_000 / 32 * keep, "keep {keep}");
    }
}

#[test]
fn bad_configuration_and_clouds_are_typed_errors() {
    let rig = shipped_rig("nuscenes").unwrap();
    assert!(AnchorProjector::new(
        &rig,
        W,
        H,
        AnchorConfig {
            count: 0,
            ..Default::default()
        }
    )
    .is_err());
    assert!(AnchorProjector::new(
        &rig,
        W,
        H,
        AnchorConfig {
            count: MAX_ANCHORS + 1,
            ..Default::default()
        }
    )
    .is_err());
    assert!(AnchorProjector::new(
        &rig,
        W,
        H,
        AnchorConfig {
            min_depth: 5.0,
            max_depth: 1.0,
            ..Default::default()
        }
    )
    .is_err());
    assert!(PointCloud::new(&[0.0; 10], 2).is_err());
    assert!(PointCloud::new(&[0.0; 10], 3).is_err());
    assert!(PointCloud::new(&[0.0; 12], 3).is_ok());
}

#[test]
fn random_pixel_prompts() {
    let rig = shipped_rig("nuscenes").unwrap();
    let mut proj = AnchorProjector::new(
        &rig,
        W,
        H,
        AnchorConfig {
            count: 16,
            ..Default::default()
        },
    )
    .unwrap();
    let samples: Vec<[f32; 3]> = (0..400)
        .map(|i| {
            [
                ((i * 37) % 288) as f32,
                ((i * 53) % 160) as f32,
                5.0 + i as f32 * 0.1,
            ]
        })
        .collect();
    let empty: Vec<[f32; 3]> = Vec::new();
    let set = proj.from_pixels(|c| if c == 0 { &samples } else { &empty });
    assert_eq!(set.cameras[0].len(), 16);
    assert!(set.cameras[1..].iter().all(|c| c.is_empty()));
}
