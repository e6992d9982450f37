//! `nexo eval`: metrics against hand-computed values, the geometry (k-d tree, ICP,
//! cross-view warp) against known answers, the IDW baseline, the dataset readers (nexo synth
//! and a nuScenes-format folder written here), bad input, and the command end to end.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use nalgebra::{Rotation3, Vector3};
use nexo::anchors::Anchor;
use nexo::eval::baseline::{idw_densify, IdwConfig};
use nexo::eval::consistency::cross_view;
use nexo::eval::kdtree::KdTree;
use nexo::eval::metrics::{image_metrics, Caps, MeanMetrics};
use nexo::eval::prompt::{beam_subset, random_pixels, Prompt};
use nexo::eval::recon::{icp, kabsch, reconstruct, IcpConfig, Rigid};
use nexo::eval::{evaluate, Dataset, EvalError, EvalOptions};
use nexo::rng::Rng;
use nexo::{ModelSource, Precision};

fn nexo() -> Command {
    Command::new(env!("CARGO_BIN_EXE_nexo"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("nexo-eval-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A 2-frame nuScenes-rig synth dataset at the network size, rendered once per test run.
fn synth_data() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = tmp("synth");
        let out = nexo()
            .args(["synth", "--rig", "nuscenes", "--frames", "2", "--seed", "5"])
            .args(["--size", "288x160", "--out"])
            .arg(&d)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        d
    })
}

/// Runs `nexo` with these arguments and `dir` last; fails the test with its stderr.
fn run_ok(args: &[&str], dir: &Path) {
    let out = nexo().args(args).arg(dir).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), &to).unwrap();
        }
    }
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

// ---- metrics ---------------------------------------------------------------------------

#[test]
fn metrics_of_a_uniform_10_percent_overestimate() {
    let gt: Vec<f32> = (1..=50).map(|i| i as f32).collect();
    let pred: Vec<f32> = gt.iter().map(|g| g * 1.1).collect();
    let m = image_metrics(&pred, &gt, &Caps::default()).unwrap();
    assert!(close(m.abs_rel, 0.1, 1e-6), "{m:?}");
    // SqRel = mean(0.01 g), RMSE = 0.1·sqrt(mean g²), RMSElog = ln 1.1.
    let mean_g = gt.iter().map(|&g| g as f64).sum::<f64>() / 50.0;
    let mean_g2 = gt.iter().map(|&g| (g as f64).powi(2)).sum::<f64>() / 50.0;
    assert!(close(m.sq_rel, 0.01 * mean_g, 1e-5), "{m:?}");
    assert!(close(m.rmse, 0.1 * mean_g2.sqrt(), 1e-5), "{m:?}");
    assert!(close(m.rmse_log, 1.1f64.ln(), 1e-6), "{m:?}");
    assert_eq!((m.delta1, m.delta2, m.delta3), (1.0, 1.0, 1.0));
}

#[test]
fn metrics_of_hand_computed_pixels_with_caps() {
    // GT 0 (none) and 100 (beyond the 80 m cap) do not count; prediction 0 is clamped to
    // the 0.1 m minimum.
    let gt = [1.0f32, 2.0, 4.0, 0.0, 100.0, 10.0];
    let pred = [2.0f32, 2.0, 1.0, 5.0, 5.0, 0.0];
    let m = image_metrics(&pred, &gt, &Caps::default()).unwrap();
    // Pixels: (2,1) (2,2) (1,4) (0.1,10).
    let pairs = [(2.0f64, 1.0f64), (2.0, 2.0), (1.0, 4.0), (0.1, 10.0)];
    let n = pairs.len() as f64;
    let abs_rel = pairs.iter().map(|(p, g)| (p - g).abs() / g).sum::<f64>() / n;
    let sq_rel = pairs.iter().map(|(p, g)| (p - g).powi(2) / g).sum::<f64>() / n;
    let rmse = (pairs.iter().map(|(p, g)| (p - g).powi(2)).sum::<f64>() / n).sqrt();
    let rmse_log = (pairs
        .iter()
        .map(|(p, g)| (p.ln() - g.ln()).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    assert!(
        close(m.abs_rel, abs_rel, 1e-6),
        "{} vs {abs_rel}",
        m.abs_rel
    );
    assert!(close(abs_rel, (1.0 + 0.0 + 0.75 + 0.99) / 4.0, 1e-12));
    assert!(close(m.sq_rel, sq_rel, 1e-6));
    assert!(close(m.rmse, rmse, 1e-6));
    assert!(close(m.rmse_log, rmse_log, 1e-6));
    // Ratios 2, 1, 4, 100: only one below 1.25 and below 1.5625; 2 < 1.953 is false.
    assert_eq!(m.delta1, 0.25);
    assert_eq!(m.delta2, 0.25);
    assert_eq!(m.delta3, 0.25);
    // No pixel with ground truth: no metrics.
    assert!(image_metrics(&pred, &[0.0; 6], &Caps::default()).is_none());
    // Custom caps: a 5 m maximum drops the 10 m pixel.
    let m5 = image_metrics(&pred, &gt, &Caps { min: 0.1, max: 5.0 }).unwrap();
    assert!(close(m5.abs_rel, (1.0 + 0.0 + 0.75) / 3.0, 1e-6));
}

#[test]
fn metrics_average_per_image() {
    let mut mean = MeanMetrics::default();
    let a = image_metrics(&[1.1], &[1.0], &Caps::default()).unwrap();
    let b = image_metrics(&[1.3, 2.0, 3.0], &[1.0, 2.0, 3.0], &Caps::default()).unwrap();
    mean.add(&a);
    mean.add(&b);
    let m = mean.mean().unwrap();
    assert!(close(m.abs_rel, (0.1 + 0.1) / 2.0, 1e-6), "{m:?}");
    assert_eq!(mean.count(), 2);
}

// ---- k-d tree, ICP ---------------------------------------------------------------------

fn random_cloud(n: usize, seed: u64) -> Vec<[f32; 3]> {
    let mut r = Rng::new(seed);
    (0..n)
        .map(|_| {
            [
                r.range(-20.0, 20.0) as f32,
                r.range(-10.0, 10.0) as f32,
                r.range(0.0, 3.0) as f32,
            ]
        })
        .collect()
}

#[test]
fn kdtree_nearest_equals_brute_force() {
    let mut pts = random_cloud(2_000, 1);
    // Duplicates and a non-finite point must not confuse it.
    pts.push(pts[10]);
    pts.push([f32::NAN, 0.0, 0.0]);
    let tree = KdTree::new(&pts);
    assert_eq!(tree.len(), pts.len() - 1);
    for q in random_cloud(500, 2).into_iter().chain([pts[10], pts[7]]) {
        let (bi, bd) = pts
            .iter()
            .enumerate()
            .filter(|(_, p)| p[0].is_finite())
            .map(|(i, p)| {
                (
                    i,
                    (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2),
                )
            })
            .fold(
                (usize::MAX, f32::INFINITY),
                |b, c| if c.1 < b.1 { c } else { b },
            );
        let (ti, td) = tree.nearest(q).unwrap();
        assert_eq!((ti, td), (bi, bd), "query {q:?}");
    }
    assert!(KdTree::new(&[]).nearest([0.0; 3]).is_none());
    assert!(tree.nearest([f32::NAN, 0.0, 0.0]).is_none());
}

fn small_motion() -> Rigid {
    Rigid {
        rotation: Rotation3::from_euler_angles(0.02, -0.015, 0.05),
        translation: Vector3::new(0.15, -0.1, 0.05),
    }
}

/// Frobenius distance of two rotation matrices (≈ √2·angle for small angles; unlike
/// `angle()`, whose acos amplifies rounding near the identity, it is well conditioned).
fn rotation_error(a: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
    (a.matrix() - b.matrix()).norm()
}

#[test]
fn kabsch_recovers_an_exact_transform() {
    let src = random_cloud(100, 3);
    let t = small_motion();
    let dst: Vec<[f32; 3]> = src.iter().map(|p| t.apply(*p)).collect();
    let fit = kabsch(&src, &dst).unwrap();
    assert!(rotation_error(&fit.rotation, &t.rotation) < 1e-5);
    assert!((fit.translation - t.translation).norm() < 1e-4);
    assert!(kabsch(&src[..2], &dst[..2]).is_none());
}

#[test]
fn icp_recovers_a_small_rigid_motion() {
    // A street-like structure (ground plane, two walls, poles) so that every degree of
    // freedom is constrained.
    let mut r = Rng::new(4);
    let mut gt = Vec::new();
    for _ in 0..6_000 {
        let (x, y) = (r.range(-20.0, 20.0) as f32, r.range(-8.0, 8.0) as f32);
        gt.push([x, y, 0.0]);
        gt.push([x, 8.0, r.range(0.0, 6.0) as f32]);
        gt.push([x, -8.0 + 0.1 * x.sin(), r.range(0.0, 6.0) as f32]);
    }
    for k in 0..12 {
        for _ in 0..100 {
            let a = r.range(0.0, std::f64::consts::TAU);
            gt.push([
                -18.0 + 3.0 * k as f32 + 0.2 * a.cos() as f32,
                (k % 3) as f32 * 3.0 - 3.0 + 0.2 * a.sin() as f32,
                r.range(0.0, 4.0) as f32,
            ]);
        }
    }
    let t = small_motion();
    let inv = Rigid {
        rotation: t.rotation.inverse(),
        translation: -(t.rotation.inverse() * t.translation),
    };
    // pred = motion⁻¹(gt): ICP must find the motion.
    let pred: Vec<[f32; 3]> = gt.iter().map(|p| inv.apply(*p)).collect();
    let cfg = IcpConfig {
        max_iterations: 60,
        ..Default::default()
    };
    let fit = icp(&pred, &KdTree::new(&gt), &cfg);
    assert!(
        rotation_error(&fit.transform.rotation, &t.rotation) < 2e-3,
        "{fit:?}"
    );
    assert!(
        (fit.transform.translation - t.translation).norm() < 0.02,
        "{fit:?}"
    );
    let rec = reconstruct(&pred, &gt, &KdTree::new(&gt), &cfg).unwrap();
    assert!(rec.acc < 0.02 && rec.comp < 0.02, "{rec:?}");
    // Unaligned, the distances are what the motion makes them.
    let unaligned = nexo::eval::recon::mean_nn_distance(&pred, &KdTree::new(&gt)).unwrap();
    assert!(unaligned > 0.05, "{unaligned}");
}

// ---- IDW baseline ----------------------------------------------------------------------

fn anchor_at(x: f32, y: f32, w: u32, h: u32, depth: f32) -> Anchor {
    Anchor {
        u: (x + 0.5) / w as f32,
        v: (y + 0.5) / h as f32,
        depth,
        age: 0.0,
    }
}

#[test]
fn idw_baseline_interpolates_its_anchors() {
    let (w, h) = (40u32, 20u32);
    let cfg = IdwConfig::default();
    // No anchors: the fill depth.
    assert!(idw_densify(&[], w, h, &cfg).iter().all(|&d| d == 10.0));
    // One anchor: constant.
    let one = idw_densify(&[anchor_at(3.0, 4.0, w, h, 7.0)], w, h, &cfg);
    assert!(one.iter().all(|&d| (d - 7.0).abs() < 1e-5));
    // Two anchors: their own depth at their pixels, the mean half-way, monotone between.
    let a = [
        anchor_at(10.0, 10.0, w, h, 5.0),
        anchor_at(30.0, 10.0, w, h, 15.0),
    ];
    let m = idw_densify(&a, w, h, &cfg);
    let at = |x: usize, y: usize| m[y * w as usize + x];
    assert!((at(10, 10) - 5.0).abs() < 1e-3, "{}", at(10, 10));
    assert!((at(30, 10) - 15.0).abs() < 1e-3);
    assert!((at(20, 10) - 10.0).abs() < 1e-4, "{}", at(20, 10));
    assert!((11..30).all(|x| at(x, 10) > at(x - 1, 10)));
    assert!(m.iter().all(|&d| (5.0..=15.0).contains(&d)));
    // k nearest only: with k = 1 the map is a Voronoi split.
    let k1 = idw_densify(&a, w, h, &IdwConfig { k: 1, ..cfg });
    assert_eq!(k1[10 * 40 + 19], 5.0);
    assert_eq!(k1[10 * 40 + 21], 15.0);
    // Deterministic.
    assert_eq!(m, idw_densify(&a, w, h, &cfg));
}

// ---- prompts ---------------------------------------------------------------------------

#[test]
fn prompts_subsample_beams_and_pixels() {
    assert_eq!(Prompt::parse("lidar8").unwrap(), Prompt::Lidar(8));
    assert_eq!(Prompt::parse("random0.1").unwrap(), Prompt::Random(0.1));
    assert_eq!(Prompt::parse("lidar16").unwrap(), Prompt::Lidar(16));
    assert!(Prompt::parse("lidar12").unwrap_err().contains("sector90"));
    // 32 rings, 10 points each.
    let sweep: Vec<f32> = (0..320)
        .flat_map(|i| [10.0, 0.0, 0.0, 1.0, (i % 32) as f32])
        .collect();
    assert_eq!(beam_subset(&sweep, 5, 32).len(), sweep.len());
    let l8 = beam_subset(&sweep, 5, 8);
    assert_eq!(l8.len() / 5, 80);
    assert!(l8.chunks_exact(5).all(|p| p[4] as i64 % 4 == 0));
    assert_eq!(beam_subset(&sweep, 5, 4).len() / 5, 40);

    let ds = Dataset::open(synth_data()).unwrap();
    let f = ds.load(0).unwrap();
    let caps = Caps::default();
    let pts = random_pixels(&f, 1.0, &caps, 9);
    // 1 % of 288×160 = 461 per camera (every synthetic camera has that much ground truth).
    assert_eq!(pts.len() / 5, 461 * f.rig.len());
    assert_eq!(pts, random_pixels(&f, 1.0, &caps, 9));
    assert_ne!(pts, random_pixels(&f, 1.0, &caps, 10));
    // Each point lies on the ground truth of the camera it was drawn from.
    let cam = &f.rig.cameras[0];
    for p in pts.chunks_exact(5).take(461) {
        let q = cam.ego_to_cam(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
        let (u, v) = cam.project_cam(&q).unwrap();
        let g = f.gt[0][(v.round() as usize) * 288 + u.round() as usize];
        assert!(((q.z as f32 - g) / g).abs() < 1e-3, "{} vs {g}", q.z);
    }
}

/// Reads an npy file of f32.
fn npy_f32(p: &Path) -> (Vec<usize>, Vec<f32>) {
    nexo::npy::load::<f32>(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn prompt_anchors_are_the_runtimes_and_lie_on_range_ground_truth() {
    // A range-quantity training set with lens cameras (fisheye and plumb_bob).
    let d = tmp("prompts");
    #[rustfmt::skip]
    run_ok(&["synth", "--rig", "nuscenes", "--frames", "2", "--seed", "6", "--size", "288x160",
        "--jitter", "--lenses", "--fisheye-share", "0.5", "--depth-range", "--out"], &d);
    #[rustfmt::skip]
    run_ok(&["prompts", "--prompt", "lidar32", "--prompt", "lidar4", "--prompt", "random1",
        "--data"], &d);
    let ds = Dataset::open(&d).unwrap();
    assert!(ds.gt_range());
    for i in 0..ds.len() {
        let f = ds.load(i).unwrap();
        let dir = d.join(ds.frame_name(i));
        // The whole sweep through the prompt path gives the dataset's own anchors, bit for bit.
        for (own, prompt) in [
            ("anchors.npy", "anchors.lidar32.npy"),
            ("anchor_mask.npy", "anchor_mask.lidar32.npy"),
        ] {
            assert_eq!(
                std::fs::read(dir.join(own)).unwrap(),
                std::fs::read(dir.join(prompt)).unwrap(),
                "{prompt}"
            );
        }
        let (shape, full) = npy_f32(&dir.join("anchor_mask.npy"));
        let (shape4, four) = npy_f32(&dir.join("anchor_mask.lidar4.npy"));
        assert_eq!(shape, shape4);
        let a = shape[1];
        for c in 0..shape[0] {
            let n32: f32 = full[c * a..(c + 1) * a].iter().sum();
            let n4: f32 = four[c * a..(c + 1) * a].iter().sum();
            assert!(n4 < n32, "camera {c}: lidar4 {n4} anchors, the sweep {n32}");
        }
        // Random pixels: an anchor at a pixel centre was drawn from this camera's own
        // ground truth, and its depth is that pixel's range (a pinhole's z would be shorter
        // by the ray's slant off the axis).
        let (_, anchors) = npy_f32(&dir.join("anchors.random1.npy"));
        let (_, mask) = npy_f32(&dir.join("anchor_mask.random1.npy"));
        let (mut own, mut pinhole_off_axis) = (0, 0);
        for (c, cam) in f.rig.cameras.iter().enumerate() {
            let (w, h) = (cam.width as f32, cam.height as f32);
            for k in 0..a {
                if mask[c * a + k] < 0.5 {
                    continue;
                }
                let q = &anchors[(c * a + k) * 3..(c * a + k) * 3 + 3];
                let (u, v) = (q[0] * w - 0.5, q[1] * h - 0.5);
                if (u - u.round()).abs() > 1e-3 || (v - v.round()).abs() > 1e-3 {
                    continue; // a neighbour's pixel seen by this camera
                }
                let g = f.gt[c][v.round() as usize * cam.width as usize + u.round() as usize];
                assert!(
                    ((q[2] - g) / g).abs() < 1e-4,
                    "camera {c} ({u}, {v}): {} vs {g}",
                    q[2]
                );
                own += 1;
                let r = cam.ray_cam(u as f64, v as f64).unwrap();
                pinhole_off_axis += usize::from(!cam.depth_is_range() && r.z < 0.95);
            }
        }
        assert!(own > 200 * f.rig.len() / 2, "{own} anchors at own pixels");
        assert!(pinhole_off_axis > 50, "{pinhole_off_axis}");
    }
    // A prompt that changes from frame to frame cannot be one frame's anchors.
    let out = nexo()
        .args(["prompts", "--data"])
        .arg(&d)
        .args(["--prompt", "alternate"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("alternate"));
    // A rig whose cameras differ in size has no one anchor grid: refused, naming both.
    let uneven = tmp("prompts-uneven");
    let cam = |name: &str, w: u32, yaw_back: bool| {
        let r = if yaw_back {
            "0.0, 0.0, -1.0, 1.0, 0.0, 0.0"
        } else {
            "0.0, 0.0, 1.0, -1.0, 0.0, 0.0"
        };
        format!(
            "[[camera]]\nname = \"{name}\"\nwidth = {w}\nheight = 64\nfx = 60.0\nfy = 60.0\n\
             cx = {}\ncy = 31.5\nrotation_matrix = [{r}, 0.0, -1.0, 0.0]\n\
             translation = [0.0, 0.0, 1.5]\n\n",
            w as f32 / 2.0 - 0.5
        )
    };
    let rig = uneven.join("rig.toml");
    std::fs::write(&rig, cam("A", 96, false) + &cam("B", 128, true)).unwrap();
    let set = uneven.join("set");
    run_ok(
        &[
            "synth",
            "--frames",
            "1",
            "--seed",
            "1",
            "--rig",
            rig.to_str().unwrap(),
            "--out",
        ],
        &set,
    );
    let out = nexo()
        .args(["prompts", "--prompt", "lidar4", "--data"])
        .arg(&set)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("128x64") && err.contains("96x64"),
        "{err}"
    );
    // nexo eval compares each camera's own quantity: a range set is refused, by name.
    let e = evaluate(
        &d,
        &ModelSource::Embedded(Precision::F32),
        None,
        &EvalOptions::default(),
        &mut |_, _| {},
    )
    .unwrap_err();
    assert!(
        matches!(e, EvalError::Dataset { .. }) && e.to_string().contains("range"),
        "{e}"
    );
}

// ---- cross-view consistency ------------------------------------------------------------

#[test]
fn temporal_consistency_of_ground_truth_is_zero_and_sees_a_wrong_motion() {
    use nexo::eval::consistency::temporal;
    let ds = Dataset::open(synth_data()).unwrap();
    let caps = Caps::default();
    let (f0, f1) = (ds.load(0).unwrap(), ds.load(1).unwrap());
    let (p0, p1) = (f0.ego_pose.unwrap(), f1.ego_pose.unwrap());
    assert!(f1.timestamp_us - f0.timestamp_us == 100_000, "10 Hz frames");
    let (g0, g1) = (f0.gt.concat(), f1.gt.concat());
    let (r, t) = p0.relative_to(&p1); // frame 1's ego frame into frame 0's
    let motion = (Rotation3::from_matrix_unchecked(r), t);
    let tc = temporal(&f1.rig, &f0.rig, motion, &g1, &g0, Some((&g1, &g0)), &caps).unwrap();
    // Every camera, both directions (the ego moves ~1 m: most of each image overlaps).
    assert_eq!(tc.pairs, 2 * f1.rig.len(), "{tc:?}");
    assert!(tc.metrics.abs_rel < 0.005 && tc.pixels > 10_000, "{tc:?}");
    // Without the ground-truth test, a motion 3 m off shows up.
    let still = (motion.0, motion.1 + Vector3::new(3.0, 0.0, 0.0));
    let moved = temporal(&f1.rig, &f0.rig, motion, &g1, &g0, None, &caps).unwrap();
    let wrong = temporal(&f1.rig, &f0.rig, still, &g1, &g0, None, &caps).unwrap();
    assert!(
        wrong.metrics.abs_rel > 2.0 * moved.metrics.abs_rel,
        "{moved:?} vs {wrong:?}"
    );
}

#[test]
fn cross_view_consistency_of_ground_truth_is_zero() {
    let ds = Dataset::open(synth_data()).unwrap();
    let caps = Caps::default();
    for i in 0..ds.len() {
        let f = ds.load(i).unwrap();
        let gt = f.gt.concat();
        // GT visibility + z-buffer (what synthetic data gets) and z-buffer alone.
        let with = cross_view(&f.rig, &gt, Some(&gt), &caps).unwrap();
        let without = cross_view(&f.rig, &gt, None, &caps).unwrap();
        // 6 adjacent pairs, both directions; in frame 1 an object close to a camera leaves
        // one pair (both directions) without enough valid pixels.
        assert_eq!(with.pairs, if i == 0 { 12 } else { 10 }, "{with:?}");
        assert!(with.metrics.abs_rel < 0.005, "{with:?}");
        assert!(with.metrics.delta1 > 0.995, "{with:?}");
        assert!(without.metrics.abs_rel < 0.05, "{without:?}");
        assert!(with.pixels > 1_000, "{with:?}");
        // One camera 20 % too far is inconsistent with both of its neighbours.
        let mut bad = gt.clone();
        for d in &mut bad[..288 * 160] {
            *d *= 1.2;
        }
        let b = cross_view(&f.rig, &bad, Some(&gt), &caps).unwrap();
        assert!(b.metrics.abs_rel > 0.03, "{b:?}");
        assert!(b.metrics.abs_rel > 10.0 * with.metrics.abs_rel);
    }
}

// ---- datasets and bad input ------------------------------------------------------------

#[test]
fn synth_reader_and_bad_input() {
    let ds = Dataset::open(synth_data()).unwrap();
    assert_eq!((ds.len(), ds.format()), (2, "nexo-synth"));
    let f = ds.load(1).unwrap();
    assert_eq!(f.rig.len(), 6);
    assert!(f.dense_gt);
    assert_eq!(f.images[0].len(), 288 * 160 * 3);
    assert_eq!(f.gt[0].len(), 288 * 160);
    assert!(f.lidar.len() / 5 > 10_000);

    let missing = std::env::temp_dir().join("nexo-eval-no-such-folder");
    assert!(matches!(
        Dataset::open(&missing),
        Err(EvalError::Dataset { .. })
    ));
    let empty = tmp("empty");
    let e = Dataset::open(&empty).err().unwrap().to_string();
    assert!(e.contains("manifest.json"), "{e}");

    let d = tmp("bad");
    copy_dir(synth_data(), &d);
    std::fs::remove_file(d.join("frames/000000/CAM_BACK.png")).unwrap();
    std::fs::write(
        d.join("frames/000001/CAM_FRONT.depth.npy"),
        b"\x93NUMPY garbage",
    )
    .unwrap();
    let ds = Dataset::open(&d).unwrap();
    let e0 = ds.load(0).unwrap_err().to_string();
    assert!(
        e0.contains("frames/000000") && e0.contains("CAM_BACK.png"),
        "{e0}"
    );
    let e1 = ds.load(1).unwrap_err().to_string();
    assert!(e1.contains("CAM_FRONT.depth.npy"), "{e1}");
    // A depth map of the wrong size.
    copy_dir(synth_data(), &d);
    nexo::npy::save(
        &d.join("frames/000001/CAM_BACK.depth.npy"),
        &[80, 144],
        &vec![1f32; 80 * 144],
    )
    .unwrap();
    let e = Dataset::open(&d).unwrap().load(1).unwrap_err().to_string();
    assert!(e.contains("[80, 144]") && e.contains("CAM_BACK"), "{e}");
    // A rig that does not match the manifest's cameras.
    let rig = std::fs::read_to_string(d.join("frames/000001/rig.toml")).unwrap();
    std::fs::write(
        d.join("frames/000001/rig.toml"),
        rig.replace("CAM_BACK_LEFT", "CAM_X"),
    )
    .unwrap();
    let e = Dataset::open(&d).unwrap().load(1).unwrap_err().to_string();
    assert!(e.contains("rig.toml") && e.contains("CAM_X"), "{e}");
}

/// Writes a nuScenes-format folder from frame 0 of the synth dataset: JPEG images, the
/// sweep in a LiDAR frame rotated and shifted against the ego frame, and the tables.
fn write_nuscenes(dir: &Path) -> nexo::eval::Frame {
    let f = Dataset::open(synth_data()).unwrap().load(0).unwrap();
    let tables = dir.join("v1.0-mini");
    std::fs::create_dir_all(&tables).unwrap();
    let mut sensors = Vec::new();
    let mut calibs = Vec::new();
    let mut data = Vec::new();
    for (i, cam) in f.rig.cameras.iter().enumerate() {
        let folder = dir.join("samples").join(&cam.name);
        std::fs::create_dir_all(&folder).unwrap();
        let file = format!("samples/{}/frame0.jpg", cam.name);
        let enc = jpeg_encoder::Encoder::new_file(dir.join(&file), 95).unwrap();
        enc.encode(
            &f.images[i],
            cam.width as u16,
            cam.height as u16,
            jpeg_encoder::ColorType::Rgb,
        )
        .unwrap();
        let q = cam.quaternion();
        let q = q.quaternion();
        sensors.push(serde_json::json!({"token": format!("s{i}"), "channel": cam.name, "modality": "camera"}));
        calibs.push(serde_json::json!({
            "token": format!("c{i}"), "sensor_token": format!("s{i}"),
            "translation": [cam.translation.x, cam.translation.y, cam.translation.z],
            "rotation": [q.w, q.i, q.j, q.k],
            "camera_intrinsic": [[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]],
        }));
        data.push(serde_json::json!({
            "token": format!("d{i}"), "sample_token": "sample0", "calibrated_sensor_token": format!("c{i}"),
            "filename": file, "width": cam.width, "height": cam.height, "timestamp": 1000 + i,
            "is_key_frame": true, "fileformat": "jpg",
        }));
    }
    // LiDAR sensor → ego: yaw −90° (nuScenes' LIDAR_TOP points its x to the right) and a
    // roof mounting.
    let r = Rotation3::from_euler_angles(0.0, 0.0, -std::f64::consts::FRAC_PI_2);
    let t = Vector3::new(0.94, 0.0, 1.84);
    let mut bin = Vec::new();
    for p in f.lidar.chunks_exact(5) {
        let s = r.inverse() * (Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) - t);
        for v in [s.x as f32, s.y as f32, s.z as f32, p[3], p[4]] {
            bin.extend_from_slice(&v.to_le_bytes());
        }
    }
    std::fs::create_dir_all(dir.join("samples/LIDAR_TOP")).unwrap();
    std::fs::write(dir.join("samples/LIDAR_TOP/frame0.pcd.bin"), bin).unwrap();
    let q = nalgebra::UnitQuaternion::from_rotation_matrix(&r);
    sensors.push(serde_json::json!({"token": "sl", "channel": "LIDAR_TOP", "modality": "lidar"}));
    calibs.push(serde_json::json!({
        "token": "cl", "sensor_token": "sl", "translation": [t.x, t.y, t.z],
        "rotation": [q.w, q.i, q.j, q.k], "camera_intrinsic": [],
    }));
    data.push(serde_json::json!({
        "token": "dl", "sample_token": "sample0", "calibrated_sensor_token": "cl",
        "filename": "samples/LIDAR_TOP/frame0.pcd.bin", "width": 0, "height": 0,
        "timestamp": 1000, "is_key_frame": true, "fileformat": "pcd",
    }));
    // A sweep (not a key frame) is ignored.
    data.push(serde_json::json!({
        "token": "dx", "sample_token": "sample0", "calibrated_sensor_token": "c0",
        "filename": "sweeps/CAM_FRONT/x.jpg", "width": 288, "height": 160,
        "timestamp": 1100, "is_key_frame": false,
    }));
    for (name, v) in [
        ("sensor", sensors),
        ("calibrated_sensor", calibs),
        ("sample_data", data),
    ] {
        std::fs::write(
            tables.join(format!("{name}.json")),
            serde_json::Value::from(v).to_string(),
        )
        .unwrap();
    }
    f
}

#[test]
fn nuscenes_reader_reads_a_written_folder() {
    let d = tmp("nuscenes");
    let src = write_nuscenes(&d);
    let ds = Dataset::open(&d).unwrap();
    assert_eq!((ds.len(), ds.format()), (1, "nuscenes"));
    let f = ds.load(0).unwrap();
    assert!(!f.dense_gt);
    let names: Vec<&str> = f.rig.cameras.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "CAM_FRONT",
            "CAM_FRONT_RIGHT",
            "CAM_BACK_RIGHT",
            "CAM_BACK",
            "CAM_BACK_LEFT",
            "CAM_FRONT_LEFT"
        ]
    );
    for (a, b) in f.rig.cameras.iter().zip(&src.rig.cameras) {
        assert!((a.fx - b.fx).abs() < 1e-9 && (a.cy - b.cy).abs() < 1e-9);
        assert!(rotation_error(&a.rotation, &b.rotation) < 1e-9);
        assert!((a.translation - b.translation).norm() < 1e-9);
    }
    // JPEG at quality 95: close to the PNG.
    for (a, b) in f.images.iter().zip(&src.images) {
        let mad = a
            .iter()
            .zip(b)
            .map(|(x, y)| (*x as i32 - *y as i32).abs())
            .sum::<i32>() as f64
            / a.len() as f64;
        assert!(mad < 6.0, "mean abs difference {mad}");
    }
    // The sweep is back in the ego frame.
    assert_eq!(f.lidar.len(), src.lidar.len());
    let worst = f
        .lidar
        .iter()
        .zip(&src.lidar)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(worst < 1e-4, "{worst}");
    // Ground truth = projected LiDAR, which agrees with the rendered depth where both exist.
    let (mut n, mut good) = (0, 0);
    for (g, r) in f.gt.iter().zip(&src.gt) {
        for (&a, &b) in g.iter().zip(r) {
            if a > 1.0 && b > 0.0 {
                n += 1;
                good += usize::from(((a - b) / b).abs() < 0.05);
            }
        }
    }
    assert!(n > 3_000, "{n} projected pixels");
    assert!(good as f64 > 0.8 * n as f64, "{good}/{n}");

    // Bad input is named: a corrupt JPEG, a missing sweep.
    std::fs::write(d.join("samples/CAM_BACK/frame0.jpg"), b"not a jpeg").unwrap();
    let e = Dataset::open(&d).unwrap().load(0).unwrap_err().to_string();
    assert!(
        e.contains("sample sample0") && e.contains("CAM_BACK/frame0.jpg"),
        "{e}"
    );
    let d2 = tmp("nuscenes-nolidar");
    write_nuscenes(&d2);
    std::fs::remove_file(d2.join("samples/LIDAR_TOP/frame0.pcd.bin")).unwrap();
    let e = Dataset::open(&d2).unwrap().load(0).unwrap_err().to_string();
    assert!(e.contains("frame0.pcd.bin"), "{e}");
    std::fs::remove_dir_all(d2.join("v1.0-mini")).unwrap();
    let e = Dataset::open(&d2).err().unwrap().to_string();
    assert!(e.contains("v1.0-"), "{e}");
}

// ---- end to end ------------------------------------------------------------------------

#[test]
fn eval_json_end_to_end_is_finite_deterministic_and_beats_idw() {
    let d = tmp("e2e");
    copy_dir(synth_data(), &d);
    let vis = tmp("e2e-vis");
    let ply = tmp("e2e-ply");
    let run = |extra: &[&str]| {
        let out = nexo()
            .args(["eval", "--json", "--data"])
            .arg(&d)
            .args(extra)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        out.stdout
    };
    let a = run(&[
        "--vis",
        vis.to_str().unwrap(),
        "--ply",
        ply.to_str().unwrap(),
    ]);
    let j: serde_json::Value = serde_json::from_slice(&a).unwrap();
    assert_eq!(j["frames"], 2);
    assert_eq!(j["prompt"], "lidar32");
    // Images with ground truth (a synthetic object can cover a whole camera at < 0.1 m).
    let ds = Dataset::open(&d).unwrap();
    let with_gt: usize = (0..2)
        .map(|i| {
            let f = ds.load(i).unwrap();
            f.gt.iter()
                .filter(|g| g.iter().any(|&z| Caps::default().valid(z)))
                .count()
        })
        .sum();
    assert!(with_gt >= 10);
    assert_eq!(j["images"], with_gt);
    let keys = [
        "abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3",
    ];
    for obj in [
        &j,
        &j["cross_view"],
        &j["baseline"],
        &j["baseline"]["cross_view"],
    ] {
        for k in keys {
            let v = obj[k]
                .as_f64()
                .unwrap_or_else(|| panic!("{k} missing in {obj}"));
            assert!(v.is_finite() && v >= 0.0, "{k} = {v}");
        }
    }
    for k in ["acc", "comp"] {
        assert!(j["recon"][k].as_f64().unwrap().is_finite());
    }
    assert_eq!(j["per_camera"].as_array().unwrap().len(), 6);
    assert_eq!(j["per_camera"][0]["camera"], "CAM_FRONT");
    let (m, b) = (
        j["abs_rel"].as_f64().unwrap(),
        j["baseline"]["abs_rel"].as_f64().unwrap(),
    );
    assert!(m < b, "model AbsRel {m} vs IDW {b}");
    assert!(j["delta1"].as_f64().unwrap() > 0.8);
    // Outputs a person can look at.
    for s in ["depth", "gt", "error"] {
        assert!(vis.join(format!("000001_CAM_BACK_{s}.png")).is_file());
    }
    let head = std::fs::read(ply.join("000000.ply")).unwrap();
    assert!(head.starts_with(b"ply\nformat binary_little_endian 1.0\n"));

    // The same data gives the same report, byte for byte.
    assert_eq!(run(&[]), a);
}

#[test]
fn eval_skips_a_frame_with_a_missing_file_by_name() {
    let d = tmp("skip");
    copy_dir(synth_data(), &d);
    std::fs::remove_file(d.join("frames/000001/lidar.npy")).unwrap();
    let out = nexo().args(["eval", "--data"]).arg(&d).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let md = String::from_utf8_lossy(&out.stdout);
    assert!(
        md.contains("1 frames") && md.contains("Skipped 1 frame"),
        "{md}"
    );
    assert!(
        md.contains("frames/000001") && md.contains("lidar.npy"),
        "{md}"
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("lidar.npy"));
    assert!(md.contains("| idw |"));
}

#[test]
fn eval_library_on_nuscenes_format_with_a_prompt_and_a_bad_model() {
    let d = tmp("nuscenes-eval");
    write_nuscenes(&d);
    let opts = EvalOptions {
        prompt: Prompt::Lidar(4),
        ..Default::default()
    };
    // The same model as --compare: a second runtime instance gives bit-identical depth.
    let f32 = ModelSource::Embedded(Precision::F32);
    let r = evaluate(&d, &f32, Some(&f32), &opts, &mut |_, _| {}).unwrap();
    assert_eq!(
        (r.frames, r.format, r.visibility),
        (1, "nuscenes", "zbuffer")
    );
    assert_eq!(r.prompt, "lidar4");
    let m = r.model.metrics.unwrap();
    assert!(m.abs_rel.is_finite() && m.abs_rel < 1.0, "{m:?}");
    assert!(r.model.cross_view.is_some() && r.model.recon.is_some());
    let c = r.compare.as_ref().unwrap();
    assert_eq!(c.name, "f32 (compare)");
    assert_eq!(c.metrics, r.model.metrics);
    assert_eq!(c.cross_view, r.model.cross_view);
    assert_ne!(r.baseline.metrics, r.model.metrics);

    // A model that does not exist and a dataset that does not exist are errors naming
    // them, not panics.
    let e = evaluate(
        &d,
        &ModelSource::file("/no/such/model.onnx"),
        None,
        &opts,
        &mut |_, _| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("/no/such/model.onnx"), "{e}");
    let e = evaluate(
        Path::new("/no/such/data"),
        &ModelSource::Embedded(Precision::F32),
        None,
        &opts,
        &mut |_, _| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("/no/such/data"), "{e}");
}

#[test]
fn prompt_anchors_with_a_past_sweep_keep_the_prompts_own_and_add_the_last_ones() {
    let d = tmp("prompts-past");
    #[rustfmt::skip]
    run_ok(&["synth", "--rig", "nuscenes", "--frames", "3", "--seed", "8", "--size", "288x160",
        "--out"], &d);
    run_ok(&["prompts", "--prompt", "lidar4", "--data"], &d);
    #[rustfmt::skip]
    run_ok(&["prompts", "--prompt", "lidar4", "--past-sweeps", "1", "--data"], &d);
    let ds = Dataset::open(&d).unwrap();
    let mut added = 0;
    for i in 0..ds.len() {
        let dir = d.join(ds.frame_name(i));
        let (shape, own) = npy_f32(&dir.join("anchors.lidar4.npy"));
        let (_, own_mask) = npy_f32(&dir.join("anchor_mask.lidar4.npy"));
        let (_, with) = npy_f32(&dir.join("anchors.lidar4+past1.npy"));
        let (_, with_mask) = npy_f32(&dir.join("anchor_mask.lidar4+past1.npy"));
        let a = shape[1];
        for c in 0..shape[0] {
            let list = |x: &[f32], m: &[f32]| -> Vec<[u32; 3]> {
                (0..a)
                    .filter(|k| m[c * a + k] > 0.5)
                    .map(|k| [0, 1, 2].map(|j| x[(c * a + k) * 3 + j].to_bits()))
                    .collect()
            };
            let (o, w) = (list(&own, &own_mask), list(&with, &with_mask));
            if i == 0 {
                // The first frame of a scene has no past.
                assert_eq!(o, w, "frame 0 camera {c}");
            }
            assert!(
                o.iter().all(|x| w.contains(x)),
                "frame {i} camera {c} lost one"
            );
            assert!(w.len() <= a);
            added += w.len() - o.len();
        }
    }
    assert!(added > 0, "the past sweep added no anchor");
    let out = nexo()
        .args([
            "prompts",
            "--prompt",
            "lidar4",
            "--past-sweeps",
            "9",
            "--data",
        ])
        .arg(&d)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("past sweeps 9"));
}
