//! The shipped streaming network over two consecutive frames against onnxruntime
//! (`tests/data/stream_parity/`, written by `python/parity_stream.py --write`): tract's depth
//! and tokens of a reset frame, tract's depth of the next frame given those tokens, and the
//! past inputs nexo computes from the two ego poses against the training-time formula. The
//! third leg (torch vs onnxruntime) is `parity_stream.py`'s own assertion.

use nexo::calib::{shipped_rig, Rig};
use nexo::erpe::{rays, PatchGrid};
use nexo::model::Network;
use nexo::runtime::{ring_order, write_past_fourier};
use nexo::EgoPose;
use tract_onnx::prelude::*;

const DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/stream_parity");
const NET: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/models/nexo-small-stream.onnx");

fn path(file: &str) -> std::path::PathBuf {
    std::path::Path::new(DIR).join(file)
}

fn f32s(name: &str) -> (Vec<usize>, Vec<f32>) {
    nexo::npy::load::<f32>(&path(&format!("{name}.npy"))).unwrap()
}

fn tensor(name: &str) -> Tensor {
    let (shape, data) = f32s(name);
    Tensor::from_shape(&shape, &data).unwrap()
}

fn pose(name: &str) -> EgoPose {
    let (shape, m) = nexo::npy::load::<f64>(&path(&format!("{name}.npy"))).unwrap();
    assert_eq!(shape, [4, 4]);
    EgoPose::from_row_major(&m).unwrap()
}

fn images(net: &Network, name: &str) -> Tensor {
    let (shape, px) = nexo::npy::load::<u8>(&path(&format!("{name}.npy"))).unwrap();
    let (v, h, w) = (shape[0], shape[1], shape[2]);
    let (mean, std) = (net.contract.mean, net.contract.std);
    let mut out = vec![0f32; v * 3 * h * w];
    for cam in 0..v {
        for c in 0..3 {
            for i in 0..h * w {
                let x = px[(cam * h * w + i) * 3 + c] as f32 / 255.0;
                out[(cam * 3 + c) * h * w + i] = (x - mean[c]) / std[c];
            }
        }
    }
    Tensor::from_shape(&[v, 3, h, w], &out).unwrap()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn plain(t: &TValue) -> Vec<f32> {
    t.try_as_plain_ram()
        .and_then(|v| v.as_slice::<f32>().map(|s| s.to_vec()))
        .unwrap()
}

#[test]
fn tract_runs_two_consecutive_frames_like_onnxruntime() {
    let bytes = std::fs::read(NET).unwrap();
    let net = Network::decode("nexo-small-stream.onnx", &bytes).unwrap();
    assert!(net.contract.streaming);
    let (n, c, f) = (
        net.contract.tokens(),
        net.contract.channels,
        net.contract.fourier_dim,
    );
    // The shipped streaming network has the camera mask (format version 2).
    assert!(net.contract.camera_mask);
    let mut plan = net.plan(2, None).unwrap();
    let zeros = |shape: &[usize]| Tensor::zero::<f32>(shape).unwrap();
    let pair = |a: f32, b: f32| -> TValue { Tensor::from_shape(&[2], &[a, b]).unwrap().into() };
    let out0 = plan
        .state
        .run(tvec![
            images(&net, "images0_u8").into(),
            tensor("erpe0").into(),
            tensor("anchors0").into(),
            tensor("anchor_mask0").into(),
            zeros(&[2, n, c]).into(),
            zeros(&[2, n, f]).into(),
            zeros(&[1, 4]).into(),
            zeros(&[2]).into(),
            pair(1.0, 1.0),
        ])
        .unwrap();
    let d0 = max_abs_diff(&plain(&out0[0]), &f32s("depth0").1);
    let t0 = max_abs_diff(&plain(&out0[2]), &f32s("tokens0").1);
    let out1 = plan
        .state
        .run(tvec![
            images(&net, "images1_u8").into(),
            tensor("erpe1").into(),
            tensor("anchors1").into(),
            tensor("anchor_mask1").into(),
            out0[2].clone(),
            tensor("past_fourier").into(),
            tensor("past_motion").into(),
            pair(1.0, 1.0),
            pair(1.0, 1.0),
        ])
        .unwrap();
    let d1 = max_abs_diff(&plain(&out1[0]), &f32s("depth1").1);
    // Frame 1 with camera 1 masked as the runtime feeds a missing camera: blank image, no
    // anchors, no past, camera_valid 0.
    let blank = |t: Tensor| -> TValue {
        let mut t = t;
        {
            let mut view = t.try_as_plain_ram_mut().unwrap();
            let s = view.as_slice_mut::<f32>().unwrap();
            let half = s.len() / 2;
            s[half..].fill(0.0);
        }
        t.into()
    };
    let out1m = plan
        .state
        .run(tvec![
            blank(images(&net, "images1_u8")),
            tensor("erpe1").into(),
            blank(tensor("anchors1")),
            blank(tensor("anchor_mask1")),
            out0[2].clone(),
            tensor("past_fourier").into(),
            tensor("past_motion").into(),
            pair(1.0, 0.0),
            pair(1.0, 0.0),
        ])
        .unwrap();
    let dm = max_abs_diff(&plain(&out1m[0]), &f32s("depth1_masked").1);
    println!(
        "tract vs onnxruntime: depth0 {d0:.2e} m, tokens0 {t0:.2e}, depth1 {d1:.2e} m, \
         depth1 with camera 1 masked {dm:.2e} m"
    );
    assert!(d0 <= 1e-3 && d1 <= 1e-3, "depth differs: {d0} / {d1} m");
    assert!(dm <= 1e-3, "masked depth differs by {dm} m");
    assert!(t0 <= 1e-3, "tokens differ by {t0}");
}

#[test]
fn nexo_computes_the_past_inputs_of_the_training_formula() {
    let bytes = std::fs::read(NET).unwrap();
    let net = Network::decode("nexo-small-stream.onnx", &bytes).unwrap();
    let rig = shipped_rig("nuscenes").unwrap();
    let order = ring_order(&rig);
    let rig = Rig::new(order[..2].iter().map(|&i| rig.cameras[i].clone()).collect()).unwrap();
    let grid = PatchGrid::new(net.contract.width, net.contract.height, net.contract.patch).unwrap();
    let (p0, p1) = (pose("world_to_ego0"), pose("world_to_ego1"));
    assert!(p0.is_rigid() && p1.is_rigid());
    let (r, t) = p1.relative_to(&p0);
    let mut ours = vec![0f32; 2 * grid.len() * net.contract.fourier_dim];
    write_past_fourier(&rays(&rig, &grid), &r, &mut ours);
    let d = max_abs_diff(&ours, &f32s("past_fourier").1);
    assert!(d <= 1e-4, "past_fourier differs by {d}");
    let (_, ts) = nexo::npy::load::<f64>(&path("timestamps_us.npy")).unwrap();
    let (_, motion) = f32s("past_motion");
    let want = [
        t.x as f32,
        t.y as f32,
        t.z as f32,
        ((ts[1] - ts[0]) * 1e-6) as f32,
    ];
    assert!(
        max_abs_diff(&want, &motion) <= 1e-5,
        "{want:?} vs {motion:?}"
    );
}
