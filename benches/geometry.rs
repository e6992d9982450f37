//! Throughput micro-benches of the geometry layer: ERPE precompute (per calibration),
//! anchor projection of a 34k-point HDL-32E sweep (per frame) — pinhole, radial–tangential
//! and fisheye rigs —, the depth head's anchor prior on that sweep's anchors, and rendering one synthetic
//! 6-camera frame at 288×160 (data generation; the tiled renderer and the per-ray reference
//! side by side).

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use nexo::anchors::{AnchorConfig, AnchorProjector, BeamFilter, PointCloud};
use nexo::calib::{shipped_rig, Lens, LensModel};
use nexo::erpe::{write_features, PatchGrid, FOURIER_DIM};
use nexo::kernels::cpu::thread_cpu_ns;
use nexo::synth::{Synth, SynthConfig};

fn benches(c: &mut Criterion) {
    let rig = shipped_rig("nuscenes").unwrap();
    let grid = PatchGrid::new(288, 160, 16).unwrap();
    let mut table = vec![0f32; rig.len() * grid.len() * FOURIER_DIM];
    c.bench_function("erpe_precompute_6cam_288x160_p16", |b| {
        b.iter(|| write_features(&rig, &grid, &mut table))
    });

    let mut synth = Synth::new(
        rig.clone(),
        3,
        SynthConfig {
            size: Some((288, 160)),
            ..Default::default()
        },
    );
    let frame = synth.frame(0);
    let mut proj = AnchorProjector::new(&rig, 288, 160, AnchorConfig::default()).unwrap();
    let cloud = PointCloud::new(&frame.lidar, 5).unwrap();
    let n = cloud.len();
    c.bench_function(&format!("anchors_project_{n}_points_6cam"), |b| {
        b.iter(|| proj.project(cloud, BeamFilter::All).stats.selected)
    });

    // The depth head's anchor prior on this sweep's anchors (6 cameras, 1 thread): the
    // kernel of `NexoAnchorPrior`, one camera after the other.
    {
        use nexo::kernels::anchor_prior::{anchor_prior, PriorScratch};
        use nexo::model::anchor_prior::NexoAnchorPrior;
        const A: usize = 256;
        let set = proj.project(cloud, BeamFilter::All);
        let (mut anchors, mut mask) = (vec![0f32; 6 * A * 3], vec![0f32; 6 * A]);
        set.write_tensors(A, &mut anchors, &mut mask);
        let op = NexoAnchorPrior::for_network(6, A, 288, 160, 16, 0.1);
        let q = op.geometry.cells();
        let mut scratch = PriorScratch::new(A);
        let (mut prior, mut near) = (vec![0f32; q], vec![0f32; q]);
        let valid = mask.iter().filter(|&&m| m > 0.0).count();
        c.bench_function(&format!("anchor_prior_6cam_{valid}_anchors"), |b| {
            b.iter(|| {
                for cam in 0..6 {
                    anchor_prior(
                        &op.geometry,
                        &anchors[cam * A * 3..(cam + 1) * A * 3],
                        &mask[cam * A..(cam + 1) * A],
                        &mut scratch,
                        &mut prior,
                        &mut near,
                    )
                    .unwrap();
                }
                black_box(prior[0])
            })
        });
    }

    // The same with lens models: the nuScenes rig with radial–tangential distortion on
    // every camera, and the four fisheyes of `fisheye4` (each ray through Newton's
    // unprojection, each LiDAR point through the forward model).
    let mut distorted = rig.clone();
    for cam in distorted.cameras.iter_mut() {
        cam.lens = Lens::new(LensModel::PlumbBob, &[-0.12, 0.03, 0.0004, -0.0003, -0.002]).unwrap();
    }
    let fish = shipped_rig("fisheye4").unwrap();
    // The fisheye rig's cameras (poses, K) as pinholes: the cost to compare the
    // fisheyes' with.
    let mut fish_pinhole = fish.clone();
    for cam in fish_pinhole.cameras.iter_mut() {
        cam.lens = Lens::PINHOLE;
    }
    for (name, r) in [
        ("plumb_bob_6cam", &distorted),
        ("fisheye_4cam", &fish),
        ("fisheye_4cam_as_pinholes", &fish_pinhole),
    ] {
        let mut t = vec![0f32; r.len() * grid.len() * FOURIER_DIM];
        c.bench_function(&format!("erpe_precompute_{name}_288x160_p16"), |b| {
            b.iter(|| write_features(r, &grid, &mut t))
        });
        let mut p = AnchorProjector::new(r, 288, 160, AnchorConfig::default()).unwrap();
        c.bench_function(&format!("anchors_project_{n}_points_{name}"), |b| {
            b.iter(|| p.project(cloud, BeamFilter::All).stats.selected)
        });
    }

    // Side by side: a lens rig and the same cameras as pinholes projected alternately, call
    // by call, so that the host's load changes both alike; the ratio of the two sums is
    // printed (what the anchor stage costs through the lens against its pinhole cost).
    for (name, lens_rig, pinhole_rig) in [
        ("plumb_bob_6cam", &distorted, &rig),
        ("fisheye_4cam", &fish, &fish_pinhole),
    ] {
        let mut pl = AnchorProjector::new(lens_rig, 288, 160, AnchorConfig::default()).unwrap();
        let mut pp = AnchorProjector::new(pinhole_rig, 288, 160, AnchorConfig::default()).unwrap();
        let (mut lens_t, mut pin_t) = (Duration::ZERO, Duration::ZERO);
        // The thread's CPU time too: on a shared host a call the scheduler preempts counts
        // its wait in wall time, not in CPU time.
        let (mut lens_cpu, mut pin_cpu) = (0u64, 0u64);
        let seen = (
            pl.project(cloud, BeamFilter::All).stats.in_view,
            pp.project(cloud, BeamFilter::All).stats.in_view,
        );
        c.bench_function(&format!("anchors_{name}_alternating_with_pinholes"), |b| {
            b.iter_custom(|iters| {
                let mut t = Duration::ZERO;
                for _ in 0..iters {
                    let (t0, c0) = (Instant::now(), thread_cpu_ns());
                    black_box(pl.project(cloud, BeamFilter::All).stats.selected);
                    let (t1, c1) = (Instant::now(), thread_cpu_ns());
                    black_box(pp.project(cloud, BeamFilter::All).stats.selected);
                    t += t1 - t0;
                    pin_t += t1.elapsed();
                    lens_cpu += c1 - c0;
                    pin_cpu += thread_cpu_ns() - c1;
                }
                lens_t += t;
                t
            })
        });
        if pin_t > Duration::ZERO {
            eprintln!(
                "anchors {name}: {:.2}x its pinhole cost, {:.2}x in thread CPU time \
                 (alternating calls, {} and {} in all; {} and {} point-camera pairs in view)",
                lens_t.as_secs_f64() / pin_t.as_secs_f64(),
                lens_cpu as f64 / pin_cpu.max(1) as f64,
                fmt_ms(lens_t),
                fmt_ms(pin_t),
                seen.0,
                seen.1
            );
        }
    }

    let mut g = c.benchmark_group("synth");
    g.sample_size(10);
    let mut i = 0u64;
    g.bench_function("render_frame_6cam_288x160_with_lidar", |b| {
        b.iter(|| {
            i += 1;
            synth.frame(i % 8).images.len()
        })
    });
    let mut nolidar = Synth::new(
        rig.clone(),
        3,
        SynthConfig {
            size: Some((288, 160)),
            lidar: nexo::synth::lidar::LidarConfig {
                azimuth_steps: 1,
                beams: 1,
                ..Default::default()
            },
            ..Default::default()
        },
    );
    g.bench_function("render_frame_6cam_288x160_cameras_only", |b| {
        b.iter(|| {
            i += 1;
            nolidar.frame(i % 8).images.len()
        })
    });
    // The renderer alone (no LiDAR, no world rebuild): tiles of 64 rays walking the BVH
    // together against one ray at a time, on the same scene.
    let world = nexo::synth::world::World::generate(3);
    let scene = world.scene(0.0);
    let pose = world.ego_pose(0.0);
    let cams = rig.resized(288, 160).cameras;
    let mut rgb = vec![0u8; 288 * 160 * 3];
    let mut depth = vec![0f32; 288 * 160];
    use nexo::synth::render::{render_camera, render_camera_per_ray};
    use nexo::synth::world::{Pose, Scene};
    type Render = fn(&Scene<'_>, &Pose, &nexo::calib::Camera, &mut [u8], &mut [f32], bool);
    let renderers: [(&str, Render); 2] = [
        ("render_6cam_288x160_tiled", render_camera),
        ("render_6cam_288x160_per_ray", render_camera_per_ray),
    ];
    for (name, render) in renderers {
        g.bench_function(name, |b| {
            b.iter(|| {
                for cam in &cams {
                    render(&scene, &pose, cam, &mut rgb, &mut depth, true);
                }
                depth[1000]
            })
        });
    }
    g.finish();
}

fn fmt_ms(d: Duration) -> String {
    format!("{:.0} ms", d.as_secs_f64() * 1e3)
}

criterion_group!(geometry, benches);
criterion_main!(geometry);
