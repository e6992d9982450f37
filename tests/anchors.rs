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

/// The rigs of the lens cases: pinholes, radial–tangential, rational and fisheyes.
fn lens_rigs() -> Vec<(&'static str, nexo::calib::Rig)> {
    use nexo::calib::{Lens, LensModel};
    let pinhole = shipped_rig("nuscenes").unwrap();
    let mut plumb = pinhole.clone();
    for c in plumb.cameras.iter_mut() {
        c.lens = Lens::new(LensModel::PlumbBob, &[-0.12, 0.03, 0.0004, -0.0003, -0.002]).unwrap();
    }
    let mut rational = pinhole.clone();
    for c in rational.cameras.iter_mut() {
        c.lens = Lens::new(
            LensModel::RationalPolynomial,
            &[0.3, -0.05, 0.0002, 0.0001, 0.001, 0.35, -0.03, 0.002],
        )
        .unwrap();
    }
    vec![
        ("pinhole", pinhole),
        ("plumb_bob", plumb),
        ("rational_polynomial", rational),
        ("fisheye4", shipped_rig("fisheye4").unwrap()),
    ]
}

/// The anchor candidates of one camera, point by point in cloud order: the f32 formulas
/// with early exits (what the block kernel computes branch-free, and without its view
/// cone).
fn candidates(
    c: &nexo::calib::Camera,
    cloud: &[f32],
    cfg: &AnchorConfig,
    range: bool,
) -> Vec<(f32, f32, f32)> {
    let c = c.resized(W, H);
    let m = c.rotation.matrix();
    let r = [
        [m[(0, 0)] as f32, m[(1, 0)] as f32, m[(2, 0)] as f32],
        [m[(0, 1)] as f32, m[(1, 1)] as f32, m[(2, 1)] as f32],
        [m[(0, 2)] as f32, m[(1, 2)] as f32, m[(2, 2)] as f32],
    ];
    let t = [
        c.translation.x as f32,
        c.translation.y as f32,
        c.translation.z as f32,
    ];
    let (fx, fy, cx, cy) = (c.fx as f32, c.fy as f32, c.cx as f32, c.cy as f32);
    let (w, h) = (W as f32, H as f32);
    let lens = (c.lens.model() != nexo::calib::LensModel::Pinhole).then(|| c.lens.to_f32());
    let mut out = Vec::new();
    for p in cloud.chunks_exact(5) {
        let (x, y, z) = (p[0], p[1], p[2]);
        if !(x.is_finite() && y.is_finite() && z.is_finite()) {
            continue;
        }
        let (dx, dy, dz) = (x - t[0], y - t[1], z - t[2]);
        let pz = r[2][0] * dx + r[2][1] * dy + r[2][2] * dz;
        let px = r[0][0] * dx + r[0][1] * dy + r[0][2] * dz;
        let py = r[1][0] * dx + r[1][1] * dy + r[1][2] * dz;
        let d = if range {
            (px * px + py * py + pz * pz).sqrt()
        } else {
            pz
        };
        if d <= cfg.min_depth || d > cfg.max_depth {
            continue;
        }
        let (un, vn) = match &lens {
            None if pz > 1e-6 => ((fx * px / pz + cx + 0.5) / w, (fy * py / pz + cy + 0.5) / h),
            None => continue,
            Some(l) => match l.project(px, py, pz) {
                Some((xd, yd)) => ((fx * xd + cx + 0.5) / w, (fy * yd + cy + 0.5) / h),
                None => continue,
            },
        };
        if (0.0..1.0).contains(&un) && (0.0..1.0).contains(&vn) {
            out.push((un, vn, d));
        }
    }
    out
}

/// Every kernel path selects bit for bit the anchors the point-by-point formulas give, on
/// every lens model and depth quantity: each anchor is a candidate, the nearest of its cell
/// (the first such in cloud order), one per occupied cell up to the count; the number of
/// in-view points is the candidates' (so the view cone drops no point that lands in the
/// image).
#[test]
fn every_kernel_path_gives_the_point_by_point_anchors_bit_for_bit() {
    use nexo::anchors::AnchorDepth;
    use nexo::kernels::cpu::KernelPath;
    // Points all around and above/below (fisheyes see behind their axis), and an odd count
    // so that the last block is partial.
    let mut cloud = random_cloud(20_001, 11);
    cloud.extend(
        random_cloud(3_001, 12)
            .chunks_exact(5)
            .flat_map(|p| [p[0] * 0.05, p[1] * 0.05, p[2] * 2.0 - 4.0, p[3], p[4]]),
    );
    // And points in azimuth order, as a LiDAR gives them: whole runs of a block fall outside
    // a lens's domain, which the kernel skips.
    let mut sorted: Vec<[f32; 5]> = random_cloud(8_003, 13)
        .chunks_exact(5)
        .map(|p| [p[0], p[1], p[2], p[3], p[4]])
        .collect();
    sorted.sort_by(|a, b| a[1].atan2(a[0]).total_cmp(&b[1].atan2(b[0])));
    cloud.extend(sorted.iter().flatten());
    let paths: Vec<KernelPath> = KernelPath::all()
        .into_iter()
        .filter(|p| p.supported())
        .collect();
    for (name, rig) in lens_rigs() {
        for depth in [AnchorDepth::Z, AnchorDepth::Range, AnchorDepth::PerCamera] {
            let cfg = AnchorConfig {
                depth,
                ..Default::default()
            };
            let mut first: Option<Vec<Vec<[u32; 3]>>> = None;
            for &path in &paths {
                let mut proj = AnchorProjector::new(&rig, W, H, cfg).unwrap();
                proj.set_kernel_path(path);
                let (gx, gy) = proj.cell_grid();
                let set = proj.project(PointCloud::new(&cloud, 5).unwrap(), BeamFilter::All);
                let mut in_view = 0;
                let mut bits = Vec::new();
                for (ci, (cam, anchors)) in rig.cameras.iter().zip(&set.cameras).enumerate() {
                    let range = match depth {
                        AnchorDepth::Z => false,
                        AnchorDepth::Range => true,
                        AnchorDepth::PerCamera => cam.depth_is_range(),
                    };
                    let cands = candidates(cam, &cloud, &cfg, range);
                    in_view += cands.len();
                    let cell = |u: f32, v: f32| {
                        (
                            ((u * gx as f32) as usize).min(gx - 1),
                            ((v * gy as f32) as usize).min(gy - 1),
                        )
                    };
                    let mut nearest = std::collections::BTreeMap::new();
                    for &(u, v, d) in &cands {
                        let e = nearest.entry(cell(u, v)).or_insert((u, v, d));
                        if d < e.2 {
                            *e = (u, v, d);
                        }
                    }
                    let what = format!("{name}, {depth:?}, {path:?}, camera {ci}");
                    assert_eq!(
                        anchors.len(),
                        nearest.len().min(cfg.count),
                        "{what}: anchor count"
                    );
                    for a in anchors {
                        let want = nearest
                            .get(&cell(a.u, a.v))
                            .unwrap_or_else(|| panic!("{what}: {a:?} in an empty cell"));
                        assert_eq!(
                            [a.u.to_bits(), a.v.to_bits(), a.depth.to_bits()],
                            [want.0.to_bits(), want.1.to_bits(), want.2.to_bits()],
                            "{what}: not the cell's nearest candidate"
                        );
                    }
                    bits.push(
                        anchors
                            .iter()
                            .map(|a| [a.u.to_bits(), a.v.to_bits(), a.depth.to_bits()])
                            .collect(),
                    );
                }
                assert_eq!(
                    set.stats.in_view as usize, in_view,
                    "{name}, {depth:?}, {path:?}: in view"
                );
                match &first {
                    None => first = Some(bits),
                    Some(f) => assert_eq!(
                        f, &bits,
                        "{name}, {depth:?}: {path:?} differs from {:?}",
                        paths[0]
                    ),
                }
            }
        }
    }
}

/// The anchors of every camera as (u, v, depth) bit patterns, for exact comparison.
fn anchor_bits(set: &nexo::anchors::AnchorSet) -> Vec<Vec<[u32; 3]>> {
    set.cameras
        .iter()
        .map(|l| {
            l.iter()
                .map(|a| [a.u.to_bits(), a.v.to_bits(), a.depth.to_bits()])
                .collect()
        })
        .collect()
}

#[test]
fn past_sweeps_only_fill_cells_a_sparse_sweep_leaves_empty() {
    let rig = shipped_rig("nuscenes").unwrap();
    let count = 64;
    let cfg = AnchorConfig {
        count,
        ..Default::default()
    };
    let mut proj = AnchorProjector::new(&rig, W, H, cfg).unwrap();
    let all = [true; nexo::calib::MAX_CAMERAS];
    // A sparse current sweep, a dense past one.
    let sparse = random_cloud(150, 41);
    let past_a = random_cloud(20_000, 42);
    let past_b = random_cloud(20_000, 43);
    let alone = anchor_bits(proj.project(PointCloud::new(&sparse, 5).unwrap(), BeamFilter::All));
    let mut short = [false; nexo::calib::MAX_CAMERAS];
    assert!(proj.short_cameras(&all[..rig.len()], &mut short));
    proj.offer_past(
        PointCloud::new(&past_a, 5).unwrap(),
        1,
        0.1,
        &short[..rig.len()],
    );
    proj.offer_past(
        PointCloud::new(&past_b, 5).unwrap(),
        2,
        0.2,
        &short[..rig.len()],
    );
    let set = proj.finish_with_past();
    let with = anchor_bits(set);
    let stats = set.stats;
    assert!(stats.past_selected > 0, "{stats:?}");
    // Each anchor carries the age of its sweep: 0 for the current one's, the seconds
    // offered with a past one's; `anchor_age` holds them per slot, 0 where no anchor is.
    let mut by_age = [0usize; 3];
    for (a, list) in alone.iter().zip(&set.cameras) {
        for x in list.iter() {
            let from_current = a.contains(&[x.u.to_bits(), x.v.to_bits(), x.depth.to_bits()]);
            let k = match x.age {
                0.0 => 0,
                0.1 => 1,
                0.2 => 2,
                other => panic!("age {other}"),
            };
            assert_eq!(from_current, k == 0, "{x:?}");
            by_age[k] += 1;
        }
    }
    assert!(by_age[1] > 0 && by_age[2] > 0, "{by_age:?}");
    assert_eq!(by_age[1] + by_age[2], stats.past_selected as usize);
    let mut ages = vec![f32::NAN; rig.len() * count];
    set.write_ages(count, &mut ages);
    for (c, list) in set.cameras.iter().enumerate() {
        for i in 0..count {
            let want = list.get(i).map_or(0.0, |a| a.age);
            assert_eq!(ages[c * count + i].to_bits(), want.to_bits());
        }
    }
    assert_eq!(stats.past_points, 40_000);
    let mut added = 0;
    for (cam, (a, w)) in alone.iter().zip(&with).enumerate() {
        // Every anchor of the sweep is kept, and the past adds up to A in all.
        assert!(
            a.iter().all(|x| w.contains(x)),
            "camera {cam} lost an anchor"
        );
        assert!(w.len() <= count && w.len() >= a.len());
        if a.len() < count {
            assert_eq!(w.len(), count, "camera {cam}: a dense past fills it");
        }
        added += w.len() - a.len();
    }
    assert_eq!(added as u32, stats.past_selected);
    assert_eq!(
        stats.selected as usize,
        with.iter().map(Vec::len).sum::<usize>()
    );
    // The past anchors are the past sweeps' points, the newer sweep's first: offering only
    // the older one gives other anchors in the cells the newer one holds.
    proj.project(PointCloud::new(&sparse, 5).unwrap(), BeamFilter::All);
    proj.offer_past(
        PointCloud::new(&past_b, 5).unwrap(),
        2,
        0.2,
        &short[..rig.len()],
    );
    let older_only = anchor_bits(proj.finish_with_past());
    assert!(older_only != with);
    assert!(proj
        .anchors()
        .cameras
        .iter()
        .flat_map(|l| l.iter())
        .all(|a| a.age == 0.0 || a.age == 0.2));
    // A fresh projection forgets the past candidates.
    let again = anchor_bits(proj.project(PointCloud::new(&sparse, 5).unwrap(), BeamFilter::All));
    assert_eq!(again, alone);
    assert_eq!(proj.anchors().stats.past_selected, 0);
}

#[test]
fn a_camera_its_sweep_fills_is_unchanged_by_the_past() {
    let rig = shipped_rig("nuscenes").unwrap();
    let mut proj = AnchorProjector::new(&rig, W, H, AnchorConfig::default()).unwrap();
    let dense = random_cloud(60_000, 51);
    let past = random_cloud(60_000, 52);
    let alone = anchor_bits(proj.project(PointCloud::new(&dense, 5).unwrap(), BeamFilter::All));
    let all = [true; nexo::calib::MAX_CAMERAS];
    let mut short = [false; nexo::calib::MAX_CAMERAS];
    assert!(!proj.short_cameras(&all[..rig.len()], &mut short));
    // Offered to every camera anyway: a full camera keeps exactly its own anchors.
    proj.offer_past(
        PointCloud::new(&past, 5).unwrap(),
        1,
        0.1,
        &all[..rig.len()],
    );
    let set = proj.finish_with_past();
    assert_eq!(anchor_bits(set), alone);
    assert_eq!(set.stats.past_selected, 0);
}

#[test]
fn the_two_selection_phases_take_evenly_spaced_disjoint_cells() {
    let rig = shipped_rig("nuscenes").unwrap();
    let count = 64;
    let cfg = AnchorConfig {
        count,
        ..Default::default()
    };
    let mut proj = AnchorProjector::new(&rig, W, H, cfg).unwrap();
    assert_eq!(proj.phase(), 0);
    let (gx, gy) = proj.cell_grid();
    let cell = |a: &[u32; 3]| {
        let (u, v) = (f32::from_bits(a[0]), f32::from_bits(a[1]));
        (
            ((v * gy as f32) as usize).min(gy - 1),
            ((u * gx as f32) as usize).min(gx - 1),
        )
    };
    // Dense: more occupied cells than twice the count.
    let dense = random_cloud(60_000, 61);
    let cloud = PointCloud::new(&dense, 5).unwrap();
    let p0 = anchor_bits(proj.project(cloud, BeamFilter::All));
    proj.set_phase(1);
    assert_eq!(proj.phase(), 1);
    let p1 = anchor_bits(proj.project(cloud, BeamFilter::All));
    proj.set_phase(7);
    assert_eq!(proj.phase(), 1, "a phase above 1 reads as 1");
    for (cam, (a, b)) in p0.iter().zip(&p1).enumerate() {
        assert_eq!((a.len(), b.len()), (count, count), "camera {cam}");
        let (ca, cb): (Vec<_>, Vec<_>) =
            (a.iter().map(cell).collect(), b.iter().map(cell).collect());
        // Row-major order, one anchor per cell, at either phase.
        assert!(
            ca.windows(2).all(|w| w[0] < w[1]),
            "camera {cam}: phase 0 order"
        );
        assert!(
            cb.windows(2).all(|w| w[0] < w[1]),
            "camera {cam}: phase 1 order"
        );
        // This cloud fills more than twice the count's cells: the phases share none, and
        // each phase-1 cell lies between two consecutive phase-0 cells.
        assert!(
            ca.iter().all(|c| !cb.contains(c)),
            "camera {cam}: a shared cell"
        );
        for k in 0..count {
            assert!(ca[k] < cb[k], "camera {cam}: rank {k}");
            if k + 1 < count {
                assert!(cb[k] < ca[k + 1], "camera {cam}: rank {k}");
            }
        }
    }
    // The ranks themselves, against every occupied cell in row-major order, counted from
    // the f64 reference projection.
    let refs = reference(&dense, &cfg);
    for (cam, (pts, (a, b))) in refs.iter().zip(p0.iter().zip(&p1)).enumerate() {
        let mut occupied: Vec<(usize, usize)> = pts
            .iter()
            .map(|p| {
                (
                    ((p.1 * gy as f64) as usize).min(gy - 1),
                    ((p.0 * gx as f64) as usize).min(gx - 1),
                )
            })
            .collect();
        occupied.sort();
        occupied.dedup();
        let n = occupied.len();
        assert!(n > 2 * count, "camera {cam}: {n} cells");
        for k in 0..count {
            assert_eq!(
                cell(&a[k]),
                occupied[k * n / count],
                "camera {cam}: phase 0 rank {k}"
            );
            assert_eq!(
                cell(&b[k]),
                occupied[(2 * k + 1) * n / (2 * count)],
                "camera {cam}: phase 1 rank {k}"
            );
        }
    }
    // Sparse: fewer occupied cells than the count, so both phases take every one of them.
    let sparse = random_cloud(150, 62);
    let cloud = PointCloud::new(&sparse, 5).unwrap();
    proj.set_phase(0);
    let s0 = anchor_bits(proj.project(cloud, BeamFilter::All));
    proj.set_phase(1);
    let s1 = anchor_bits(proj.project(cloud, BeamFilter::All));
    assert!(s0.iter().all(|a| a.len() < count));
    assert_eq!(s0, s1);
}
