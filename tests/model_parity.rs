//! The shipped model files run by tract against onnxruntime's outputs on committed
//! vectors (`tests/data/model_parity/`, written by `python/parity.py --write`):
//! nexo's Rust ERPE Fourier table, tract's `erpe_mlp`, and the network's depth and
//! confidence. The third leg (torch vs onnxruntime) is `parity.py`'s own assertion.

mod common;

use common::{f32s, network_inputs, tensor, vectors};
use common::{EMBEDDED_F32, EMBEDDED_INT8};
use nexo::calib::{shipped_rig, Rig};
use nexo::erpe::{features, PatchGrid};
use nexo::model::{ErpeMlp, Network, EMBEDDED_ERPE_MLP};
use nexo::runtime::ring_order;
use tract_onnx::prelude::*;

/// The two parity cameras: the shipped nuscenes rig in ring order, first two kept.
fn parity_rig() -> Rig {
    let rig = shipped_rig("nuscenes").unwrap();
    let order = ring_order(&rig);
    Rig::new(order[..2].iter().map(|&i| rig.cameras[i].clone()).collect()).unwrap()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Runs `bytes` in tract on the parity inputs; returns (depth, confidence).
fn run_network(bytes: &[u8], erpe: Tensor) -> (Vec<f32>, Vec<f32>) {
    let net = Network::decode("parity", bytes).unwrap();
    let mut plan = net.plan(2, None).unwrap();
    let mut inputs = network_inputs(&net);
    inputs[1] = erpe.into();
    let out = plan.state.run(inputs).unwrap();
    let depth = f32s(&out[0]);
    let conf = f32s(&out[1]);
    (depth, conf)
}

#[test]
fn rust_fourier_table_matches_the_committed_one() {
    let net = Network::decode("nexo-small.onnx", &EMBEDDED_F32).unwrap();
    let grid = PatchGrid::new(net.contract.width, net.contract.height, net.contract.patch).unwrap();
    let ours = features(&parity_rig(), &grid);
    let (shape, theirs) = vectors("erpe_fourier.npy");
    assert_eq!(shape, [2, grid.len(), net.contract.fourier_dim]);
    let d = max_abs_diff(&ours, &theirs);
    assert!(d <= 1e-5, "Fourier features differ by {d}");
}

#[test]
fn tract_erpe_mlp_matches_onnxruntime() {
    let net = Network::decode("nexo-small.onnx", &EMBEDDED_F32).unwrap();
    let mlp = ErpeMlp::load("erpe_mlp.onnx", EMBEDDED_ERPE_MLP, &net.contract, 2).unwrap();
    let (_, fourier) = vectors("erpe_fourier.npy");
    let table = mlp.run(&fourier).unwrap();
    let (shape, expected) = vectors("erpe.npy");
    assert_eq!(table.shape(), &shape[..]);
    let d = max_abs_diff(&f32s(&table), &expected);
    assert!(d <= 1e-5, "ERPE table differs by {d}");
}

#[test]
fn tract_f32_network_matches_onnxruntime_within_1mm() {
    let (depth, conf) = run_network(&EMBEDDED_F32, tensor("erpe.npy"));
    let (_, want_depth) = vectors("depth.npy");
    let (_, want_conf) = vectors("confidence.npy");
    let dd = max_abs_diff(&depth, &want_depth);
    assert!(dd <= 1e-3, "max |Δdepth| = {dd} m");
    let rel = conf
        .iter()
        .zip(&want_conf)
        .map(|(a, b)| (a - b).abs() / b.abs().max(1.0))
        .fold(0.0, f32::max);
    assert!(rel <= 1e-3, "max relative Δconfidence = {rel}");
    // Not a vacuous comparison: real, varied metric depth.
    let (lo, hi) = depth
        .iter()
        .fold((f32::MAX, 0f32), |(l, h), &d| (l.min(d), h.max(d)));
    assert!(lo > 0.0 && hi > 3.0 * lo, "depth range {lo}..{hi}");
}

#[test]
fn int8_network_stays_close_to_f32() {
    if EMBEDDED_INT8.is_empty() {
        eprintln!("no int8 model in this build");
        return;
    }
    let (depth, _) = run_network(&EMBEDDED_INT8, tensor("erpe.npy"));
    let (_, want) = vectors("depth.npy");
    let rel: f64 = depth
        .iter()
        .zip(&want)
        .map(|(a, b)| ((a - b).abs() / b) as f64)
        .sum::<f64>()
        / want.len() as f64;
    // eval.md: int8 AbsRel equals f32's to 1e-4 on the held-out set; per pixel the two
    // differ by quantization noise of well under 1 %.
    assert!(rel < 0.01, "mean relative int8-f32 difference {rel}");
    assert!(
        rel > 0.0,
        "int8 output identical to f32: is it really quantized?"
    );
}
