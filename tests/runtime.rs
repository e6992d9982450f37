//! The runtime on the shipped model: depth, determinism, calibration swaps, bad input.

use nexo::calib::{shipped_rig, Rig};
use nexo::synth::native::{native_frames, NativeFrame};
use nexo::{CameraImage, DepthOut, Error, FrameView, ModelSource, Runtime, RuntimeConfig};

fn front_pair() -> Rig {
    let rig = shipped_rig("nuscenes").unwrap();
    Rig::new(vec![rig.cameras[0].clone(), rig.cameras[5].clone()]).unwrap()
}

fn small_native_rig() -> Rig {
    // Two nuScenes cameras at a quarter of their native size: same geometry, fast frames.
    let rig = front_pair();
    Rig::new(rig.cameras.iter().map(|c| c.resized(400, 225)).collect()).unwrap()
}

fn config() -> RuntimeConfig {
    RuntimeConfig {
        pool_bytes: 512 << 20,
        warmup_frames: 1,
        ..Default::default()
    }
}

fn views<'a>(f: &'a NativeFrame, rig: &Rig, cams: &'a mut Vec<CameraImage<'a>>) -> FrameView<'a> {
    cams.clear();
    for (img, c) in f.images.iter().zip(&rig.cameras) {
        cams.push(CameraImage::rgb(img, c.width, c.height));
    }
    FrameView {
        cameras: cams,
        lidar: &f.lidar,
        lidar_stride: 5,
        timestamp_us: f.timestamp_us,
        ego_pose: None,
    }
}

fn run(
    rt: &mut Runtime,
    f: &NativeFrame,
    rig: &Rig,
) -> nexo::Result<(Vec<f32>, Vec<f32>, nexo::FrameStats)> {
    let mut cams = Vec::new();
    let view = views(f, rig, &mut cams);
    let mut depth = vec![0f32; rt.output_len()];
    let mut conf = vec![0f32; rt.output_len()];
    let st = rt.infer(
        &view,
        DepthOut {
            depth: &mut depth,
            confidence: Some(&mut conf),
            native_depth: None,
        },
    )?;
    Ok((depth, conf, st))
}

#[test]
fn infers_positive_finite_depth_within_the_contract_range() {
    let rig = small_native_rig();
    let frames = native_frames(&rig, 3, 1, (288, 160));
    let mut rt =
        Runtime::new(&ModelSource::Embedded(nexo::Precision::F32), &rig, config()).unwrap();
    let c = rt.contract().clone();
    assert_eq!((c.width, c.height, c.patch, c.anchors), (288, 160, 16, 256));
    let mut native = vec![0f32; rt.native_output_len()];
    assert_eq!(native.len(), 2 * 400 * 225);
    let mut depth = vec![0f32; rt.output_len()];
    let mut cams = Vec::new();
    let view = views(&frames[0], &rig, &mut cams);
    let st = rt
        .infer(
            &view,
            DepthOut {
                depth: &mut depth,
                confidence: None,
                native_depth: Some(&mut native),
            },
        )
        .unwrap();
    assert!(depth
        .iter()
        .all(|d| d.is_finite() && *d >= c.depth_min * 0.999 && *d <= c.depth_max * 1.001));
    assert!(native.iter().all(|d| d.is_finite() && *d > 0.0));
    assert!(st.anchors.selected > 50, "{:?}", st.anchors);
    assert_eq!(st.sequence, 1);
    assert_eq!(st.calibration_generation, 1);
}

#[test]
fn same_input_gives_bitwise_identical_depth_across_runs_and_instances() {
    let rig = small_native_rig();
    let frames = native_frames(&rig, 4, 2, (288, 160));
    let src = ModelSource::Embedded(nexo::Precision::F32);
    let mut a = Runtime::new(&src, &rig, config()).unwrap();
    let (d1, c1, _) = run(&mut a, &frames[0], &rig).unwrap();
    let (d_other, _, _) = run(&mut a, &frames[1], &rig).unwrap();
    let (d2, c2, _) = run(&mut a, &frames[0], &rig).unwrap();
    assert_eq!(d1, d2);
    assert_eq!(c1, c2);
    assert_ne!(d1, d_other);
    let mut b = Runtime::new(&src, &rig, config()).unwrap();
    let (d3, c3, _) = run(&mut b, &frames[0], &rig).unwrap();
    assert_eq!(d1, d3);
    assert_eq!(c1, c3);
}

/// Depth and confidence bitwise the same on one frame thread and on two (and three: an
/// uneven split), on the six-camera rig: every op's partition gives each output element
/// the arithmetic of one thread.
#[test]
fn depth_is_bitwise_identical_whatever_the_thread_count() {
    let rig = shipped_rig("nuscenes").unwrap();
    let rig = Rig::new(rig.cameras.iter().map(|c| c.resized(400, 225)).collect()).unwrap();
    let frames = native_frames(&rig, 5, 2, (288, 160));
    let src = ModelSource::Embedded(nexo::Precision::F32);
    let cores = nexo::kernels::cpu::allowed_cores().len();
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let mut reference = None;
    for threads in [1, 2, 3].into_iter().filter(|&t| t <= cores) {
        let cfg = RuntimeConfig {
            threads,
            ..config()
        };
        let mut rt = Runtime::new(&src, &rig, cfg).unwrap();
        assert_eq!(rt.info().threads, threads);
        let out: Vec<(Vec<u32>, Vec<u32>)> = frames
            .iter()
            .map(|f| {
                let (d, c, st) = run(&mut rt, f, &rig).unwrap();
                assert!(st.cpu.total_ns > 0, "CPU time is measured");
                (bits(&d), bits(&c))
            })
            .collect();
        match &reference {
            None => reference = Some(out),
            Some(r) => assert!(*r == out, "{threads} threads changed the output"),
        }
    }
}

#[test]
fn thread_counts_and_pin_lists_the_host_cannot_honour_are_refused_by_value() {
    let rig = small_native_rig();
    let src = ModelSource::Embedded(nexo::Precision::F32);
    let cores = nexo::kernels::cpu::allowed_cores();
    let not_online = (0..4096).find(|c| !cores.contains(c)).unwrap();
    let cases: [(usize, Vec<usize>, String); 4] = [
        (0, vec![], "threads = 0".to_string()),
        (
            cores.len() + 1,
            vec![],
            format!("threads = {}", cores.len() + 1),
        ),
        (1, vec![not_online], format!("core {not_online}")),
        (
            1,
            vec![cores[0], cores[0]],
            "names 2 cores for 1 threads".to_string(),
        ),
    ];
    for (threads, pin, named) in cases {
        let cfg = RuntimeConfig {
            threads,
            pin: pin.clone(),
            ..config()
        };
        match Runtime::new(&src, &rig, cfg) {
            Err(Error::InvalidArgument(m)) => {
                assert!(m.contains(&named), "{m:?} should name {named:?}")
            }
            Err(e) => panic!("threads {threads}, pin {pin:?}: {e:?}"),
            Ok(_) => panic!("threads {threads}, pin {pin:?} was accepted"),
        }
    }
    if cores.len() >= 2 {
        let cfg = RuntimeConfig {
            threads: 2,
            pin: vec![cores[0], cores[0]],
            ..config()
        };
        match Runtime::new(&src, &rig, cfg) {
            Err(Error::InvalidArgument(m)) => assert!(m.contains("listed twice"), "{m}"),
            other => panic!("a core pinned twice: {:?}", other.err()),
        }
    }
}

#[test]
fn bad_frames_are_typed_errors_and_lose_nothing() {
    let rig = small_native_rig();
    let frames = native_frames(&rig, 5, 1, (288, 160));
    let f = &frames[0];
    let mut rt =
        Runtime::new(&ModelSource::Embedded(nexo::Precision::F32), &rig, config()).unwrap();
    let (good, _, _) = run(&mut rt, f, &rig).unwrap();
    let n = rt.output_len();
    let mut depth = vec![0f32; n];
    let img = |i: usize| CameraImage::rgb(&f.images[i], 400, 225);
    let check =
        |rt: &mut Runtime, cams: &[CameraImage<'_>], lidar: &[f32], stride: usize, len: usize| {
            let mut d = vec![0f32; len];
            let view = FrameView {
                cameras: cams,
                lidar,
                lidar_stride: stride,
                timestamp_us: 0,
                ego_pose: None,
            };
            rt.infer(
                &view,
                DepthOut {
                    depth: &mut d,
                    confidence: None,
                    native_depth: None,
                },
            )
        };
    // Wrong camera count.
    assert!(matches!(
        check(&mut rt, &[img(0)], &f.lidar, 5, n),
        Err(Error::Shape(_))
    ));
    // Wrong image size.
    let small = CameraImage::rgb(&f.images[1], 399, 225);
    assert!(matches!(
        check(&mut rt, &[img(0), small], &f.lidar, 5, n),
        Err(Error::Shape(_))
    ));
    // Stride below a row, and a buffer too short for its stride.
    let bad_stride = CameraImage {
        stride: 100,
        ..img(1)
    };
    assert!(matches!(
        check(&mut rt, &[img(0), bad_stride], &f.lidar, 5, n),
        Err(Error::Shape(_))
    ));
    let long_stride = CameraImage {
        stride: 1300,
        ..img(1)
    };
    assert!(matches!(
        check(&mut rt, &[img(0), long_stride], &f.lidar, 5, n),
        Err(Error::Capacity { .. })
    ));
    // LiDAR stride and ragged buffers.
    assert!(matches!(
        check(&mut rt, &[img(0), img(1)], &f.lidar, 2, n),
        Err(Error::Shape(_))
    ));
    assert!(matches!(
        check(
            &mut rt,
            &[img(0), img(1)],
            &f.lidar[..f.lidar.len() - 1],
            5,
            n
        ),
        Err(Error::Shape(_))
    ));
    // Undersized output.
    assert!(matches!(
        check(&mut rt, &[img(0), img(1)], &f.lidar, 5, n - 1),
        Err(Error::Capacity { .. })
    ));
    // Empty and all-NaN LiDAR are frames, not errors: depth without anchors.
    let nan = vec![f32::NAN; 5000];
    for lidar in [&[][..], &nan[..]] {
        let view = FrameView {
            cameras: &[img(0), img(1)],
            lidar,
            lidar_stride: 5,
            timestamp_us: 0,
            ego_pose: None,
        };
        let st = rt
            .infer(
                &view,
                DepthOut {
                    depth: &mut depth,
                    confidence: None,
                    native_depth: None,
                },
            )
            .unwrap();
        assert_eq!(st.anchors.selected, 0);
        assert!(depth.iter().all(|d| d.is_finite() && *d > 0.0));
    }
    // The next good frame gives the same depth as before all of this.
    let (again, _, _) = run(&mut rt, f, &rig).unwrap();
    assert_eq!(good, again);
}

#[test]
fn bad_model_files_are_typed_errors() {
    let dir = std::env::temp_dir().join(format!("nexo-models-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let rig = small_native_rig();
    let mlp = dir.join("erpe_mlp.onnx");
    std::fs::write(&mlp, nexo::model::EMBEDDED_ERPE_MLP).unwrap();
    let files = |name: &str, bytes: &[u8]| {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        ModelSource::Files {
            network: p,
            erpe_mlp: mlp.clone(),
        }
    };
    let missing = ModelSource::Files {
        network: dir.join("nope.onnx"),
        erpe_mlp: mlp.clone(),
    };
    let e = Runtime::new(&missing, &rig, config()).err().unwrap();
    assert!(matches!(e, Error::Model { .. }), "{e}");
    let full = nexo::model::embedded_network(nexo::model::Precision::F32).unwrap();
    let e = Runtime::new(
        &files("truncated.onnx", &full[..full.len() / 3]),
        &rig,
        config(),
    )
    .err()
    .unwrap();
    assert!(matches!(e, Error::Model { .. }), "{e}");
    let e = Runtime::new(&files("empty.onnx", &[]), &rig, config())
        .err()
        .unwrap();
    assert!(matches!(e, Error::Model { .. }), "{e}");
    let e = Runtime::new(
        &files("garbage.onnx", &[0xde, 0xad, 0xbe, 0xef, 7, 7, 7]),
        &rig,
        config(),
    )
    .err()
    .unwrap();
    assert!(matches!(e, Error::Model { .. }), "{e}");
    // A foreign but valid ONNX model: the ERPE MLP given as the network.
    let e = Runtime::new(
        &files("foreign.onnx", nexo::model::EMBEDDED_ERPE_MLP),
        &rig,
        config(),
    )
    .err()
    .unwrap();
    assert!(matches!(e, Error::Contract { .. }), "{e}");
    assert!(e.to_string().contains("nexo.format"), "{e}");
    // And the network given as the ERPE MLP.
    let p = dir.join("net.onnx");
    std::fs::write(&p, full).unwrap();
    let swapped = ModelSource::Files {
        network: p.clone(),
        erpe_mlp: p,
    };
    let e = Runtime::new(&swapped, &rig, config()).err().unwrap();
    assert!(matches!(e, Error::Contract { .. }), "{e}");
}

#[test]
fn calibration_swaps_between_frames_and_refuses_other_layouts() {
    let rig = small_native_rig();
    let frames = native_frames(&rig, 6, 1, (288, 160));
    let mut rt =
        Runtime::new(&ModelSource::Embedded(nexo::Precision::F32), &rig, config()).unwrap();
    let (before, _, st) = run(&mut rt, &frames[0], &rig).unwrap();
    assert_eq!(st.calibration_generation, 1);
    // Another layout: refused, the runtime keeps working with its calibration.
    let three = Rig::new(
        shipped_rig("nuscenes").unwrap().cameras[..3]
            .iter()
            .map(|c| c.resized(400, 225))
            .collect(),
    )
    .unwrap();
    assert!(matches!(rt.set_calibration(&three), Err(Error::Shape(_))));
    let other_size = Rig::new(rig.cameras.iter().map(|c| c.resized(401, 225)).collect()).unwrap();
    assert!(matches!(
        rt.set_calibration(&other_size),
        Err(Error::Shape(_))
    ));
    let (same, _, st) = run(&mut rt, &frames[0], &rig).unwrap();
    assert_eq!((same == before, st.calibration_generation), (true, 1));
    // A new extrinsic, from another thread: applied at the next frame.
    let mut moved = rig.clone();
    moved.cameras[0].rotation =
        nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), 0.2)
            * moved.cameras[0].rotation;
    let updater = rt.calibration_updater();
    let g = std::thread::spawn(move || updater.submit(&moved))
        .join()
        .unwrap()
        .unwrap();
    assert_eq!(g, 2);
    let (after, _, st) = run(&mut rt, &frames[0], &rig).unwrap();
    assert_eq!(st.calibration_generation, 2);
    assert_ne!(
        after, before,
        "a different calibration changes ERPE and anchors"
    );
}
