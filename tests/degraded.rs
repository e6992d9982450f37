//! Degraded rigs on the shipped model: a missing camera is masked (blank image, no
//! anchors), its depth comes back NaN with confidence 0 and the others still get depth; a
//! frozen camera is reported (and masked when asked); contradictory or empty frames are
//! typed errors that change nothing.

use nexo::calib::{shipped_rig, Rig};
use nexo::synth::native::{native_frames, NativeFrame};
use nexo::{
    CameraImage, CameraStatus, DepthOut, Error, FrameStats, FrameView, ModelSource, Runtime,
    RuntimeConfig,
};

/// The nuScenes rig at a quarter of its native size (same geometry, fast frames).
fn rig() -> Rig {
    let rig = shipped_rig("nuscenes").unwrap();
    Rig::new(rig.cameras.iter().map(|c| c.resized(400, 225)).collect()).unwrap()
}

fn runtime(rig: &Rig, config: RuntimeConfig) -> Runtime {
    Runtime::new(
        &ModelSource::Embedded(nexo::Precision::F32),
        rig,
        RuntimeConfig {
            pool_bytes: 512 << 20,
            warmup_frames: 1,
            ..config
        },
    )
    .unwrap()
}

struct Out {
    depth: Vec<f32>,
    conf: Vec<f32>,
    native: Vec<f32>,
}

fn infer(
    rt: &mut Runtime,
    rig: &Rig,
    f: &NativeFrame,
    missing: &[usize],
    out: &mut Out,
) -> nexo::Result<FrameStats> {
    let cams = nexo::runtime::rgb_views(&f.images, rig, missing);
    let view = FrameView {
        cameras: &cams,
        lidar: &f.lidar,
        lidar_stride: 5,
        timestamp_us: f.timestamp_us,
        ego_pose: None,
    };
    rt.infer(
        &view,
        DepthOut {
            depth: &mut out.depth,
            confidence: Some(&mut out.conf),
            native_depth: Some(&mut out.native),
        },
    )
}

fn outputs(rt: &Runtime) -> Out {
    Out {
        depth: vec![7.0; rt.output_len()],
        conf: vec![7.0; rt.output_len()],
        native: vec![7.0; rt.native_output_len()],
    }
}

#[test]
fn a_missing_camera_is_masked_and_the_others_keep_their_depth() {
    let rig = rig();
    let frames = native_frames(&rig, 21, 2, (576, 320));
    let mut rt = runtime(&rig, RuntimeConfig::default());
    let plane = rt.output_len() / rig.len();
    let mut full = outputs(&rt);
    infer(&mut rt, &rig, &frames[0], &[], &mut full).unwrap();
    let mut part = outputs(&rt);
    let st = infer(&mut rt, &rig, &frames[0], &[2], &mut part).unwrap();
    assert_eq!(st.camera_status[2], CameraStatus::Missing);
    assert_eq!(st.cameras_masked, 1);
    assert_eq!(rt.last_camera_status()[2], CameraStatus::Missing);
    for c in 0..rig.len() {
        let d = &part.depth[c * plane..(c + 1) * plane];
        let k = &part.conf[c * plane..(c + 1) * plane];
        if c == 2 {
            assert!(
                d.iter().all(|v| v.is_nan()),
                "missing camera's depth is NaN"
            );
            assert!(
                k.iter().all(|v| *v == 0.0),
                "missing camera's confidence is 0"
            );
        } else {
            assert_eq!(st.camera_status[c], CameraStatus::Ok);
            assert!(d.iter().all(|v| v.is_finite() && *v > 0.0), "camera {c}");
        }
    }
    // Native depth: NaN over the missing camera's whole native image.
    let native_len = |c: &nexo::calib::Camera| (c.width * c.height) as usize;
    let off: usize = rig.cameras[..2].iter().map(native_len).sum();
    let n2 = native_len(&rig.cameras[2]);
    assert!(part.native[off..off + n2].iter().all(|v| v.is_nan()));
    assert!(part.native[..off].iter().all(|v| v.is_finite()));
    // What the mask costs the other cameras (the model was not trained with dropout):
    // their depth changes through cross-view attention, but stays depth.
    let mut rel = 0f64;
    let mut n = 0usize;
    for c in (0..rig.len()).filter(|&c| c != 2) {
        for i in c * plane..(c + 1) * plane {
            rel += ((part.depth[i] - full.depth[i]).abs() / full.depth[i]) as f64;
            n += 1;
        }
    }
    eprintln!(
        "mean relative change of the other cameras' depth: {:.4}",
        rel / n as f64
    );
    // The camera comes back: the frame is whole again, bitwise the full-rig answer.
    let mut again = outputs(&rt);
    let st = infer(&mut rt, &rig, &frames[0], &[], &mut again).unwrap();
    assert_eq!(st.cameras_masked, 0);
    assert_eq!(
        again.depth.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        full.depth.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
}

#[test]
fn contradictory_and_empty_frames_are_typed_errors_that_write_nothing() {
    let rig = rig();
    let frames = native_frames(&rig, 22, 1, (576, 320));
    let mut rt = runtime(&rig, RuntimeConfig::default());
    // Every camera missing: a status of its own, nothing written.
    let all: Vec<usize> = (0..rig.len()).collect();
    let mut out = outputs(&rt);
    let e = infer(&mut rt, &rig, &frames[0], &all, &mut out).unwrap_err();
    assert!(matches!(e, Error::NoCameras), "{e}");
    assert!(out.depth.iter().chain(&out.conf).all(|v| *v == 7.0));
    // Marked missing but carrying bytes or a size.
    let f = &frames[0];
    let mut cams: Vec<CameraImage<'_>> = f
        .images
        .iter()
        .zip(&rig.cameras)
        .map(|(img, c)| CameraImage::rgb(img, c.width, c.height))
        .collect();
    for bad in [
        CameraImage {
            data: &f.images[0][..],
            ..CameraImage::missing()
        },
        CameraImage {
            width: 400,
            height: 225,
            ..CameraImage::missing()
        },
    ] {
        cams[0] = bad;
        let view = FrameView {
            cameras: &cams,
            lidar: &f.lidar,
            lidar_stride: 5,
            timestamp_us: 0,
            ego_pose: None,
        };
        let e = rt
            .infer(
                &view,
                DepthOut {
                    depth: &mut out.depth,
                    confidence: None,
                    native_depth: None,
                },
            )
            .unwrap_err();
        assert!(
            matches!(e, Error::Shape(ref m) if m.contains("missing")),
            "{e}"
        );
        assert!(out.depth.iter().all(|v| *v == 7.0));
    }
    // The runtime still works.
    infer(&mut rt, &rig, &frames[0], &[1], &mut out).unwrap();
}

#[test]
fn a_frozen_camera_is_reported_and_masked_when_asked() {
    let rig = rig();
    let frames = native_frames(&rig, 23, 6, (576, 320));
    for mask in [false, true] {
        let mut rt = runtime(
            &rig,
            RuntimeConfig {
                frozen_after: 3,
                mask_frozen: mask,
                ..Default::default()
            },
        );
        let plane = rt.output_len() / rig.len();
        let mut statuses = Vec::new();
        for (i, f) in frames.iter().enumerate() {
            // Camera 4 hangs from frame 1 on: it repeats frame 1's image; the others live.
            let mut frozen = f.clone();
            frozen.images[4] = frames[1].images[4].clone();
            let f = if i >= 1 { &frozen } else { f };
            let mut out = outputs(&rt);
            let st = infer(&mut rt, &rig, f, &[], &mut out).unwrap();
            statuses.push(st.camera_status[4]);
            assert!(st.camera_status[..rig.len()]
                .iter()
                .enumerate()
                .all(|(c, s)| c == 4 || *s == CameraStatus::Ok));
            let d4 = &out.depth[4 * plane..5 * plane];
            if st.camera_status[4] == CameraStatus::FrozenMasked {
                assert!(d4.iter().all(|v| v.is_nan()));
            } else {
                assert!(d4.iter().all(|v| v.is_finite()));
            }
        }
        // Repeats: frame 1 is new, 2, 3, 4, 5 repeat it 1, 2, 3, 4 times.
        let f = if mask {
            CameraStatus::FrozenMasked
        } else {
            CameraStatus::Frozen
        };
        use CameraStatus::Ok as K;
        assert_eq!(statuses, vec![K, K, K, K, f, f], "mask_frozen {mask}");
    }
}

/// A missing camera costs no allocation in the frame loop.
#[test]
fn missing_cameras_allocate_nothing_per_frame() {
    let rig = rig();
    let frames = native_frames(&rig, 24, 2, (576, 320));
    let mut rt = runtime(&rig, RuntimeConfig::default());
    let mut out = outputs(&rt);
    for i in 0..6 {
        let missing: &[usize] = if i % 2 == 0 { &[0, 3] } else { &[] };
        let st = infer(&mut rt, &rig, &frames[i % 2], missing, &mut out).unwrap();
        if i >= 2 {
            assert_eq!(st.allocations.own, 0, "frame {i}");
            assert_eq!(st.allocations.system, 0, "frame {i}");
        }
    }
}
