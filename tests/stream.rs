//! The streaming runtime on the tiny streaming contract model (`models/tiny/`, untrained,
//! its cross-frame update drawn large so that a used past shows in the depth): which frames
//! use the previous frame's tokens, every reset rule with its counter, a reset that is
//! exactly a fresh runtime, bitwise identity across thread counts, zero allocations.

use nexo::calib::{shipped_rig, Rig};
use nexo::synth::native::{native_frames, NativeFrame};
use nexo::{
    DepthOut, EgoPose, FrameStats, FrameView, ModelSource, Runtime, RuntimeConfig, StreamStatus,
};

const TINY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/models/tiny");

fn rig() -> Rig {
    let rig = shipped_rig("nuscenes").unwrap();
    Rig::new(rig.cameras.iter().map(|c| c.resized(128, 72)).collect()).unwrap()
}

fn runtime(rig: &Rig, config: RuntimeConfig) -> Runtime {
    Runtime::new(
        &ModelSource::Files {
            network: format!("{TINY}/nexo-tiny-stream.onnx").into(),
            erpe_mlp: format!("{TINY}/erpe_mlp.onnx").into(),
        },
        rig,
        RuntimeConfig {
            pool_bytes: 64 << 20,
            warmup_frames: 1,
            ..config
        },
    )
    .unwrap()
}

/// One frame at `ts` with `pose`; returns its stats and depth.
fn run(
    rt: &mut Runtime,
    rig: &Rig,
    f: &NativeFrame,
    ts: u64,
    pose: Option<EgoPose>,
) -> (FrameStats, Vec<f32>) {
    run_missing(rt, rig, f, ts, pose, &[])
}

/// [`run`] with the cameras `missing` marked missing.
fn run_missing(
    rt: &mut Runtime,
    rig: &Rig,
    f: &NativeFrame,
    ts: u64,
    pose: Option<EgoPose>,
    missing: &[usize],
) -> (FrameStats, Vec<f32>) {
    let cams = nexo::runtime::rgb_views(&f.images, rig, missing);
    let view = FrameView {
        cameras: &cams,
        lidar: &f.lidar,
        lidar_stride: 5,
        timestamp_us: ts,
        ego_pose: pose,
    };
    let mut depth = vec![0f32; rt.output_len()];
    let mut native = vec![0f32; rt.native_output_len()];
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
    (st, depth)
}

fn frames(rig: &Rig) -> Vec<NativeFrame> {
    native_frames(rig, 5, 4, (128, 72))
}

/// The pose of `f` moved `dx` metres further along the ego's x axis.
fn moved(f: &NativeFrame, dx: f64) -> EgoPose {
    let mut p = f.ego_pose;
    p.translation[0] -= dx;
    p
}

#[test]
fn consecutive_frames_use_the_past_and_it_changes_depth() {
    let rig = rig();
    let fs = frames(&rig);
    let mut rt = runtime(&rig, RuntimeConfig::default());
    assert!(rt.info().streaming);
    // 6 cameras x 8 tokens: tokens twice (held + zeros) x 16 channels + 24 Fourier, f32.
    assert_eq!(
        rt.info().past_bytes,
        4 * (2 * 6 * 8 * 16 + 6 * 8 * 24 + 4 + 6)
    );
    let (s0, _) = run(
        &mut rt,
        &rig,
        &fs[0],
        fs[0].timestamp_us,
        Some(fs[0].ego_pose),
    );
    assert_eq!(s0.stream, StreamStatus::First);
    let (s1, with_past) = run(
        &mut rt,
        &rig,
        &fs[1],
        fs[1].timestamp_us,
        Some(fs[1].ego_pose),
    );
    assert_eq!(s1.stream, StreamStatus::Past);
    assert_eq!(rt.last_stream_status(), StreamStatus::Past);
    // The same frame on a fresh runtime (no past) gives other depth: the past is used.
    let mut fresh = runtime(&rig, RuntimeConfig::default());
    let (f1, alone) = run(
        &mut fresh,
        &rig,
        &fs[1],
        fs[1].timestamp_us,
        Some(fs[1].ego_pose),
    );
    assert_eq!(f1.stream, StreamStatus::First);
    let diff = with_past
        .iter()
        .zip(&alone)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(diff > 1e-3, "the past changed depth by at most {diff}");
    // And the past depends on the ego motion: the same tokens seen from elsewhere differ.
    let mut other = runtime(&rig, RuntimeConfig::default());
    run(
        &mut other,
        &rig,
        &fs[0],
        fs[0].timestamp_us,
        Some(fs[0].ego_pose),
    );
    let (_, moved_past) = run(
        &mut other,
        &rig,
        &fs[1],
        fs[1].timestamp_us,
        Some(moved(&fs[1], 3.0)),
    );
    assert_ne!(moved_past, with_past);
    let c = rt.stream_counters();
    assert_eq!(
        (c.get(StreamStatus::First), c.get(StreamStatus::Past)),
        (1, 1)
    );
}

#[test]
fn a_reset_frame_is_exactly_a_fresh_runtime() {
    let rig = rig();
    let fs = frames(&rig);
    let mut rt = runtime(&rig, RuntimeConfig::default());
    for f in &fs[..3] {
        run(&mut rt, &rig, f, f.timestamp_us, Some(f.ego_pose));
    }
    // A frame that goes back in time (another stream interleaved): no stale tokens.
    let (st, after) = run(
        &mut rt,
        &rig,
        &fs[3],
        fs[0].timestamp_us,
        Some(fs[3].ego_pose),
    );
    assert_eq!(st.stream, StreamStatus::Backwards);
    let mut fresh = runtime(&rig, RuntimeConfig::default());
    let (_, want) = run(
        &mut fresh,
        &rig,
        &fs[3],
        fs[0].timestamp_us,
        Some(fs[3].ego_pose),
    );
    assert!(
        after == want,
        "a reset frame differs from a fresh runtime's first frame"
    );
}

#[test]
fn every_reset_rule_gives_its_status_and_counter() {
    let rig = rig();
    let fs = frames(&rig);
    let mut rt = runtime(&rig, RuntimeConfig::default());
    let (a, b) = (&fs[0], &fs[1]);
    let mut ts = 1_000_000u64;
    let mut step = |rt: &mut Runtime, f: &NativeFrame, dt: i64, pose: Option<EgoPose>| {
        ts = (ts as i64 + dt) as u64;
        run(rt, &rig, f, ts, pose).0.stream
    };
    assert_eq!(step(&mut rt, a, 0, Some(a.ego_pose)), StreamStatus::First);
    assert_eq!(
        step(&mut rt, b, 100_000, Some(b.ego_pose)),
        StreamStatus::Past
    );
    // No pose: reset; and the next frame has no past pose to move from.
    assert_eq!(step(&mut rt, a, 100_000, None), StreamStatus::NoPose);
    assert_eq!(
        step(&mut rt, a, 100_000, Some(a.ego_pose)),
        StreamStatus::First
    );
    // Not a rigid transform: NaN, a scaled rotation, a reflection.
    let mut nan = a.ego_pose;
    nan.translation[1] = f64::NAN;
    assert_eq!(step(&mut rt, a, 100_000, Some(nan)), StreamStatus::BadPose);
    let mut scaled = a.ego_pose;
    scaled.rotation[0] = scaled.rotation[0].map(|x| x * 1.01);
    assert_eq!(
        step(&mut rt, a, 100_000, Some(scaled)),
        StreamStatus::BadPose
    );
    let mut mirror = a.ego_pose;
    mirror.rotation[2] = mirror.rotation[2].map(|x| -x);
    assert_eq!(
        step(&mut rt, a, 100_000, Some(mirror)),
        StreamStatus::BadPose
    );
    assert_eq!(
        step(&mut rt, a, 100_000, Some(a.ego_pose)),
        StreamStatus::First
    );
    // Too long a gap, time going backwards, the same timestamp twice.
    assert_eq!(
        step(&mut rt, a, 300_000, Some(a.ego_pose)),
        StreamStatus::Gap
    );
    assert_eq!(
        step(&mut rt, a, -50_000, Some(a.ego_pose)),
        StreamStatus::Backwards
    );
    assert_eq!(
        step(&mut rt, a, 0, Some(a.ego_pose)),
        StreamStatus::Backwards
    );
    // 20 m in 0.1 s (200 m/s): not physical.
    assert_eq!(
        step(&mut rt, a, 100_000, Some(moved(a, 20.0))),
        StreamStatus::Motion
    );
    assert_eq!(
        step(&mut rt, a, 100_000, Some(moved(a, 21.0))),
        StreamStatus::Past
    );
    // An explicit request, then a calibration change.
    rt.reset_stream();
    assert_eq!(
        step(&mut rt, a, 100_000, Some(a.ego_pose)),
        StreamStatus::Requested
    );
    rt.set_calibration(&rig).unwrap();
    assert_eq!(
        step(&mut rt, a, 100_000, Some(a.ego_pose)),
        StreamStatus::Calibration
    );
    assert_eq!(
        step(&mut rt, a, 100_000, Some(a.ego_pose)),
        StreamStatus::Past
    );
    let c = rt.stream_counters();
    let want = [
        (StreamStatus::First, 3),
        (StreamStatus::Past, 3),
        (StreamStatus::NoPose, 1),
        (StreamStatus::BadPose, 3),
        (StreamStatus::Gap, 1),
        (StreamStatus::Backwards, 2),
        (StreamStatus::Motion, 1),
        (StreamStatus::Requested, 1),
        (StreamStatus::Calibration, 1),
    ];
    for (s, n) in want {
        assert_eq!(c.get(s), n, "{}", s.name());
    }
    // Temporal fusion off: every frame is a reset frame.
    let mut off = runtime(
        &rig,
        RuntimeConfig {
            temporal: false,
            ..Default::default()
        },
    );
    for f in &fs[..2] {
        let (st, _) = run(&mut off, &rig, f, f.timestamp_us, Some(f.ego_pose));
        assert_eq!(st.stream, StreamStatus::Disabled);
    }
}

#[test]
fn streaming_depth_is_bitwise_identical_across_thread_counts() {
    let rig = rig();
    let fs = frames(&rig);
    let mut outs = Vec::new();
    for threads in [1, 2] {
        let mut rt = runtime(
            &rig,
            RuntimeConfig {
                threads,
                ..Default::default()
            },
        );
        let mut seq = Vec::new();
        for f in &fs {
            let (st, d) = run(&mut rt, &rig, f, f.timestamp_us, Some(f.ego_pose));
            seq.push((st.stream, d));
        }
        outs.push(seq);
    }
    assert!(outs[0] == outs[1], "depth differs between 1 and 2 threads");
}

#[test]
fn frames_with_a_past_make_no_allocation_of_nexos_own() {
    let rig = rig();
    let fs = frames(&rig);
    let mut rt = runtime(&rig, RuntimeConfig::default());
    for (i, f) in fs.iter().enumerate() {
        let (st, _) = run(&mut rt, &rig, f, f.timestamp_us, Some(f.ego_pose));
        if i > 0 {
            assert_eq!(st.stream, StreamStatus::Past);
            assert_eq!(st.allocations.own, 0, "frame {i}: {:?}", st.allocations);
            assert_eq!(st.allocations.system, 0, "frame {i}: {:?}", st.allocations);
        }
    }
}

/// (H, W, N, C, A, F) of a network's contract.
fn dims(net: &nexo::model::Network) -> (usize, usize, usize, usize, usize, usize) {
    let c = &net.contract;
    (
        c.height as usize,
        c.width as usize,
        c.tokens(),
        c.channels,
        c.anchors,
        c.fourier_dim,
    )
}

/// The tiny streaming network's inputs for `v` cameras, drawn from `seed`: images, erpe,
/// anchors, anchor_mask, the four past inputs (a used past) and `camera_valid`.
fn tiny_inputs(net: &nexo::model::Network, v: usize, seed: u64) -> Vec<Vec<f32>> {
    let (h, w, n, ch, a, f) = dims(net);
    let mut rng = nexo::rng::Rng::new(seed);
    let mut draw = |len: usize, lo: f64, hi: f64| -> Vec<f32> {
        (0..len).map(|_| rng.range(lo, hi) as f32).collect()
    };
    let mut anchors = draw(v * a * 3, 0.0, 1.0);
    anchors
        .iter_mut()
        .skip(2)
        .step_by(3)
        .for_each(|d| *d *= 40.0);
    vec![
        draw(v * 3 * h * w, -2.0, 2.0),
        draw(v * n * ch, -1.0, 1.0),
        anchors,
        vec![1.0; v * a],
        draw(v * n * ch, -1.0, 1.0),
        draw(v * n * f, -1.0, 1.0),
        vec![0.5, 0.0, 0.0, 0.1],
        vec![1.0; v],
        vec![1.0; v],
    ]
}

fn run_tiny(
    plan: &mut nexo::model::NetworkPlan,
    net: &nexo::model::Network,
    x: &[Vec<f32>],
) -> Vec<f32> {
    use tract_onnx::prelude::*;
    let v = x[8].len();
    let (h, w, n, ch, a, f) = dims(net);
    let mut shapes: Vec<Vec<usize>> = vec![
        vec![v, 3, h, w],
        vec![v, n, ch],
        vec![v, a, 3],
        vec![v, a],
        vec![v, n, ch],
        vec![v, n, f],
        vec![1, 4],
        vec![v],
        vec![v],
    ];
    if x.len() == 10 {
        shapes.push(vec![v, a]); // anchor_age
    }
    let inputs: TVec<TValue> = x
        .iter()
        .zip(&shapes)
        .map(|(d, s)| Tensor::from_shape(s, d).unwrap().into())
        .collect();
    let out = plan.state.run(inputs).unwrap();
    out[0]
        .try_as_plain_ram()
        .unwrap()
        .as_slice::<f32>()
        .unwrap()
        .to_vec()
}

#[test]
fn a_masked_camera_never_reaches_the_other_cameras() {
    let bytes = std::fs::read(format!("{TINY}/nexo-tiny-stream.onnx")).unwrap();
    let net = nexo::model::Network::decode("nexo-tiny-stream.onnx", &bytes).unwrap();
    assert!(net.contract.camera_mask && net.contract.streaming);
    let v = 4;
    let plane = (net.contract.width * net.contract.height) as usize;
    let mut plan = net.plan(v, None).unwrap();
    let mut x = tiny_inputs(&net, v, 11);
    x[8][2] = 0.0; // camera 2 masked
    let a = run_tiny(&mut plan, &net, &x);
    // Anything in camera 2's inputs: its image, ERPE, anchors and past tokens redrawn.
    let y = tiny_inputs(&net, v, 12);
    let mut z = x.clone();
    for (k, per) in [
        (0, z[0].len() / v),
        (1, z[1].len() / v),
        (2, z[2].len() / v),
        (4, z[4].len() / v),
    ] {
        z[k][2 * per..3 * per].copy_from_slice(&y[k][2 * per..3 * per]);
    }
    let b = run_tiny(&mut plan, &net, &z);
    let others = |d: &[f32]| -> Vec<u32> {
        (0..v)
            .filter(|&c| c != 2)
            .flat_map(|c| {
                d[c * plane..(c + 1) * plane]
                    .iter()
                    .map(|x| x.to_bits())
                    .collect::<Vec<_>>()
            })
            .collect()
    };
    assert_eq!(
        others(&a),
        others(&b),
        "a masked camera's inputs reached another camera"
    );
    // Unmasked, the same change does reach them (the check above can fail).
    z[8][2] = 1.0;
    let c = run_tiny(&mut plan, &net, &z);
    x[8][2] = 1.0;
    let d = run_tiny(&mut plan, &net, &x);
    assert_ne!(others(&c), others(&d));
}

#[test]
fn the_runtime_masks_a_missing_camera_in_camera_valid() {
    let rig = rig();
    let fs = frames(&rig);
    let mut rt = runtime(&rig, RuntimeConfig::default());
    assert!(rt.info().camera_mask);
    let slot_of_2 = nexo::runtime::ring_order(&rig)
        .iter()
        .position(|&c| c == 2)
        .unwrap();
    for missing in [vec![], vec![2]] {
        let f = &fs[0];
        run_missing(&mut rt, &rig, f, f.timestamp_us, Some(f.ego_pose), &missing);
        let inputs = rt.network_inputs();
        let (_, cv) = inputs.iter().find(|(n, _)| *n == "camera_valid").unwrap();
        let cv = cv.try_as_plain_ram().unwrap();
        let cv = cv.as_slice::<f32>().unwrap();
        for (slot, x) in cv.iter().enumerate() {
            let want = if slot == slot_of_2 && !missing.is_empty() {
                0.0
            } else {
                1.0
            };
            assert_eq!(*x, want, "slot {slot} with cameras {missing:?} missing");
        }
    }
}

#[test]
fn a_format_version_that_disagrees_with_the_inputs_is_refused() {
    use nexo::model::Network;
    use tract_onnx::prelude::Framework;
    let relabel = |path: &str, format: &str| {
        let bytes = std::fs::read(path).unwrap();
        let mut proto = tract_onnx::onnx()
            .proto_model_for_read(&mut bytes.as_slice())
            .unwrap();
        for p in proto.metadata_props.iter_mut() {
            if p.key == "nexo.format" {
                p.value = format.into();
            }
        }
        Network::from_proto(path, proto)
    };
    let tiny = format!("{TINY}/nexo-tiny-stream.onnx");
    assert!(relabel(&tiny, "nexo-small-stream/2").is_ok());
    // Version 1 has no camera_valid input; the file does.
    let e = relabel(&tiny, "nexo-small-stream/1").err().unwrap();
    assert!(matches!(e, nexo::Error::Contract { .. }), "{e}");
    assert!(e.to_string().contains("camera_valid"), "{e}");
    // The shipped single-frame network (version 1) labelled version 2: no camera_valid.
    let shipped = concat!(env!("CARGO_MANIFEST_DIR"), "/models/nexo-small.onnx");
    assert!(
        !relabel(shipped, "nexo-small/1")
            .unwrap()
            .contract
            .camera_mask
    );
    let e = relabel(shipped, "nexo-small/2").err().unwrap();
    assert!(e.to_string().contains("camera_valid"), "{e}");
    let e = relabel(shipped, "nexo-small/3").err().unwrap();
    assert!(e.to_string().contains("nexo.format"), "{e}");
    // Version 3 of the streaming network has anchor_age, last; version 2 has not.
    let aged = format!("{TINY}/nexo-tiny-stream-age.onnx");
    assert!(
        relabel(&aged, "nexo-small-stream/3")
            .unwrap()
            .contract
            .anchor_age
    );
    for (file, label) in [
        (&aged, "nexo-small-stream/2"),
        (&tiny, "nexo-small-stream/3"),
    ] {
        let e = relabel(file, label).err().unwrap();
        assert!(matches!(e, nexo::Error::Contract { .. }), "{e}");
        assert!(
            e.to_string().contains("anchor_age"),
            "{file} as {label}: {e}"
        );
    }
}

/// `f` with its sweep thinned to every `k`-th point (a sparse prompt).
fn thinned(f: &NativeFrame, k: usize) -> NativeFrame {
    let mut t = f.clone();
    t.lidar = f
        .lidar
        .chunks_exact(5)
        .step_by(k)
        .flatten()
        .copied()
        .collect();
    t
}

#[test]
fn past_sweeps_fill_in_a_sparse_sweep_on_frames_with_a_past_only() {
    let rig = rig();
    let fs: Vec<NativeFrame> = frames(&rig).iter().map(|f| thinned(f, 400)).collect();
    let mut rt = runtime(&rig, RuntimeConfig::default());
    let mut none = runtime(
        &rig,
        RuntimeConfig {
            past_sweeps: 0,
            ..Default::default()
        },
    );
    assert_eq!(rt.info().past_sweeps, nexo::runtime::PAST_SWEEPS_DEFAULT);
    assert_eq!(
        rt.info().past_sweep_bytes,
        4 * 3 * nexo::runtime::SWEEP_POINTS * (nexo::runtime::PAST_SWEEPS_DEFAULT + 1)
    );
    assert_eq!(
        (none.info().past_sweeps, none.info().past_sweep_bytes),
        (0, 0)
    );
    for (i, f) in fs.iter().enumerate() {
        let (st, d) = run(&mut rt, &rig, f, f.timestamp_us, Some(f.ego_pose));
        let (st0, d0) = run(&mut none, &rig, f, f.timestamp_us, Some(f.ego_pose));
        let a = st.anchors;
        assert_eq!(st0.anchors.past_selected, 0);
        // The sweep's own anchors are the same either way; the past adds to them.
        assert_eq!(
            a.selected - a.past_selected,
            st0.anchors.selected,
            "frame {i}"
        );
        if i == 0 {
            assert_eq!(st.stream, StreamStatus::First);
            assert_eq!((a.past_points, a.past_selected), (0, 0));
            assert!(d == d0, "a reset frame with past sweeps differs");
        } else {
            assert_eq!(st.stream, StreamStatus::Past);
            assert!(a.past_selected > 0, "frame {i}: {a:?}");
            // Up to three sweeps of the same thinned size.
            let n = (fs[0].lidar.len() / 5) as u32;
            assert!(a.past_points > 0 && a.past_points <= i.min(3) as u32 * n + 3);
            assert_eq!(st.allocations.own, 0, "frame {i}: {:?}", st.allocations);
            assert_eq!(st.allocations.system, 0, "frame {i}: {:?}", st.allocations);
            assert_eq!(st.minor_faults, 0, "frame {i}");
        }
    }
    // A reset forgets the sweeps: the next frame has no past, the one after one sweep.
    rt.reset_stream();
    let f = &fs[3];
    let ts = f.timestamp_us + 100_000;
    let (st, _) = run(&mut rt, &rig, f, ts, Some(moved(f, 1.0)));
    assert_eq!(st.stream, StreamStatus::Requested);
    assert_eq!(st.anchors.past_points, 0);
    let (st, _) = run(&mut rt, &rig, f, ts + 100_000, Some(moved(f, 2.0)));
    assert_eq!(st.stream, StreamStatus::Past);
    assert_eq!(st.anchors.past_points as usize, f.lidar.len() / 5);
}

#[test]
fn zero_anchor_ages_are_the_network_without_them() {
    let load = |file: &str| {
        let bytes = std::fs::read(format!("{TINY}/{file}")).unwrap();
        nexo::model::Network::decode(file, &bytes).unwrap()
    };
    // The aged tiny model is the tiny streaming model plus its age directions.
    let (plain, aged) = (
        load("nexo-tiny-stream.onnx"),
        load("nexo-tiny-stream-age.onnx"),
    );
    assert!(!plain.contract.anchor_age && aged.contract.anchor_age);
    let v = 3;
    let a = aged.contract.anchors;
    let mut x = tiny_inputs(&plain, v, 21);
    let without = run_tiny(&mut plain.plan(v, None).unwrap(), &plain, &x);
    let mut plan = aged.plan(v, None).unwrap();
    x.push(vec![0.0; v * a]);
    assert_eq!(without, run_tiny(&mut plan, &aged, &x));
    x[9][a / 2..].fill(0.1);
    assert_ne!(without, run_tiny(&mut plan, &aged, &x));
}

#[test]
fn a_network_that_takes_anchor_ages_gets_each_past_anchors_age() {
    let rig = rig();
    let fs: Vec<NativeFrame> = frames(&rig).iter().map(|f| thinned(f, 400)).collect();
    let aged = format!("{TINY}/nexo-tiny-stream-age.onnx");
    let mut rt = Runtime::new(
        &ModelSource::Files {
            network: aged.clone().into(),
            erpe_mlp: format!("{TINY}/erpe_mlp.onnx").into(),
        },
        &rig,
        RuntimeConfig {
            pool_bytes: 64 << 20,
            warmup_frames: 1,
            past_sweeps: 2,
            ..Default::default()
        },
    )
    .unwrap();
    assert!(rt.info().anchor_age);
    assert!(!runtime(&rig, RuntimeConfig::default()).info().anchor_age);
    let net = nexo::model::Network::decode("aged", &std::fs::read(&aged).unwrap()).unwrap();
    assert!(net.contract.anchor_age);
    let mut plan = net.plan(rig.len(), None).unwrap();
    let mut oldest = 0;
    for (i, f) in fs.iter().enumerate() {
        let (st, _) = run(&mut rt, &rig, f, f.timestamp_us, Some(f.ego_pose));
        let inputs = rt.network_inputs();
        let names: Vec<&str> = inputs.iter().map(|(n, _)| *n).collect();
        assert_eq!(names.last(), Some(&"anchor_age"));
        let floats = |name: &str| -> Vec<f32> {
            let (_, t) = inputs.iter().find(|(n, _)| *n == name).unwrap();
            t.try_as_plain_ram()
                .unwrap()
                .as_slice::<f32>()
                .unwrap()
                .to_vec()
        };
        let (ages, mask) = (floats("anchor_age"), floats("anchor_mask"));
        // The seconds since the sweep of each anchor, as the runtime takes them from the
        // timestamps: 0 for the current sweep's and for empty slots.
        let gap = |k: usize| (f.timestamp_us - fs[i - k].timestamp_us) as f32 * 1e-6;
        let mut from_past = 0u32;
        for (g, m) in ages.iter().zip(&mask) {
            if *g == 0.0 {
                continue;
            }
            assert_eq!(*m, 1.0, "frame {i}: an age on an empty slot");
            let k = (1..=i.min(2)).find(|&k| *g == gap(k));
            let k = k.unwrap_or_else(|| panic!("frame {i}: age {g} is no sweep's"));
            oldest = oldest.max(k);
            from_past += 1;
        }
        assert_eq!(from_past, st.anchors.past_selected, "frame {i}");
        if i == 0 {
            assert_eq!(from_past, 0);
            continue;
        }
        assert!(from_past > 0, "frame {i}: {:?}", st.anchors);
        assert_eq!(st.allocations.own, 0, "frame {i}: {:?}", st.allocations);
        // The network reads them: the same inputs with every age 0 give other depth.
        let mut x: Vec<Vec<f32>> = names.iter().map(|n| floats(n)).collect();
        let with = run_tiny(&mut plan, &net, &x);
        x[9].fill(0.0);
        assert_ne!(with, run_tiny(&mut plan, &net, &x), "frame {i}");
    }
    assert_eq!(oldest, 2, "the second past sweep filled no anchor");
}

#[test]
fn too_many_past_sweeps_is_a_typed_error() {
    let rig = rig();
    let err = Runtime::new(
        &ModelSource::Files {
            network: format!("{TINY}/nexo-tiny-stream.onnx").into(),
            erpe_mlp: format!("{TINY}/erpe_mlp.onnx").into(),
        },
        &rig,
        RuntimeConfig {
            past_sweeps: nexo::runtime::MAX_PAST_SWEEPS + 1,
            ..Default::default()
        },
    )
    .err()
    .expect("refused");
    assert!(matches!(err, nexo::Error::InvalidArgument(_)), "{err}");
    assert!(err.to_string().contains("past_sweeps"), "{err}");
}

#[test]
fn a_lidar_slower_than_the_cameras_fills_the_frames_between_its_sweeps() {
    let rig = rig();
    let fs = frames(&rig);
    let mut rt = runtime(&rig, RuntimeConfig::default());
    let no_lidar = |f: &NativeFrame| {
        let mut t = f.clone();
        t.lidar.clear();
        t
    };
    // A sweep at frame 0 only; frames come 100 ms apart (the stream's gap limit is 250 ms).
    let (st, _) = run(
        &mut rt,
        &rig,
        &fs[0],
        fs[0].timestamp_us,
        Some(fs[0].ego_pose),
    );
    assert!(st.anchors.selected > 0);
    let mut filled = Vec::new();
    for f in &fs[1..4] {
        let f = no_lidar(f);
        let (st, _) = run(&mut rt, &rig, &f, f.timestamp_us, Some(f.ego_pose));
        assert_eq!(st.stream, StreamStatus::Past);
        assert_eq!(st.anchors.selected, st.anchors.past_selected);
        filled.push(st.anchors.past_selected > 0);
    }
    // 100 and 200 ms after the sweep its points still fill in; at 300 ms it is too old.
    assert_eq!(filled, [true, true, false]);
}

#[test]
fn frames_with_a_past_alternate_the_anchor_selection() {
    let rig = rig();
    let fs = frames(&rig);
    let alternating = RuntimeConfig {
        alternate_anchors: true,
        ..Default::default()
    };
    let mut rt = runtime(&rig, alternating.clone());
    assert!(rt.info().alternate_anchors);
    // Off by default.
    let mut fixed = runtime(&rig, RuntimeConfig::default());
    assert!(!fixed.info().alternate_anchors);
    let mut phases = Vec::new();
    for (i, f) in fs.iter().enumerate() {
        let (s, d) = run(&mut rt, &rig, f, f.timestamp_us, Some(f.ego_pose));
        let (sf, df) = run(&mut fixed, &rig, f, f.timestamp_us, Some(f.ego_pose));
        assert_eq!((s.stream, sf.anchor_phase), (sf.stream, 0), "frame {i}");
        assert_eq!(s.anchors.selected, sf.anchors.selected, "frame {i}");
        phases.push(s.anchor_phase);
        if i == 0 {
            // A reset frame takes the single-frame selection.
            assert!(d == df, "frame 0 differs");
        } else if i == 1 {
            // The sweep fills more than twice the anchor count's cells: other anchors,
            // other depth.
            assert!(d != df, "frame 1: the other phase changed nothing");
        }
    }
    assert_eq!(phases, [0, 1, 0, 1]);
    // After a reset, phase 0 again, then the other one.
    rt.reset_stream();
    let last = fs.last().unwrap();
    let ts = last.timestamp_us;
    let (s, _) = run(&mut rt, &rig, last, ts + 100_000, Some(last.ego_pose));
    assert_eq!((s.stream, s.anchor_phase), (StreamStatus::Requested, 0));
    let (s, _) = run(&mut rt, &rig, last, ts + 200_000, Some(last.ego_pose));
    assert_eq!((s.stream, s.anchor_phase), (StreamStatus::Past, 1));
    // Without a pose the frame is a reset frame: phase 0.
    let (s, _) = run(&mut rt, &rig, last, ts + 300_000, None);
    assert_eq!((s.stream, s.anchor_phase), (StreamStatus::NoPose, 0));
    // A runtime that does not use its past never alternates.
    let mut off = runtime(
        &rig,
        RuntimeConfig {
            temporal: false,
            ..alternating
        },
    );
    for f in &fs[..3] {
        let (s, _) = run(&mut off, &rig, f, f.timestamp_us, Some(f.ego_pose));
        assert_eq!((s.stream, s.anchor_phase), (StreamStatus::Disabled, 0));
    }
}
