//! nexo's fused anchor prior (`NexoAnchorPrior`): the pass finds the prior in the
//! shipped and the tiny network, the op equals tract's own subgraph on random anchors and
//! masks (one camera all masked), the pass refuses a prior with other constants, the op
//! allocates only its output, and the whole network is unchanged within rounding.

mod common;

use common::EMBEDDED_F32;
use nexo::model::anchor_prior::{fused_anchor_prior, NexoAnchorPrior};
use nexo::model::{Network, PlanOptions};
use tract_onnx::prelude::*;

const TINY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/models/tiny/nexo-tiny.onnx");

/// Runs `model` truncated to the node the pass replaced, and the op, on the same random
/// anchors; returns the largest relative difference.
fn op_vs_tract(model: &TypedModel, op: &NexoAnchorPrior, seed: u64, masked: &[usize]) -> f32 {
    let (v, a) = (op.cameras, op.anchors);
    let mut s = seed;
    let mut rnd = move || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 40) as f32 / (1u64 << 24) as f32
    };
    let anchors: Vec<f32> = (0..v * a)
        .flat_map(|_| [rnd(), rnd(), 0.01 + 120.0 * rnd() * rnd()])
        .collect();
    let mask: Vec<f32> = (0..v * a)
        .map(|i| (!masked.contains(&(i / a)) && rnd() < 0.7) as u8 as f32)
        .collect();
    let inputs = tvec![
        Tensor::from_shape(&[v, a, 3], &anchors)
            .unwrap()
            .into_tvalue(),
        Tensor::from_shape(&[v, a], &mask).unwrap().into_tvalue(),
    ];
    let plan = model.clone().into_runnable().unwrap();
    let want = plan.run(inputs.clone()).unwrap();
    let got = op
        .run(
            &inputs,
            &mut [nexo::kernels::anchor_prior::PriorScratch::new(a)],
        )
        .unwrap();
    let want = want[0].try_as_plain_ram().unwrap();
    let got = got[0].try_as_plain_ram().unwrap();
    let (want, got) = (
        want.as_slice::<f32>().unwrap(),
        got.as_slice::<f32>().unwrap(),
    );
    assert_eq!(want.len(), got.len());
    // The all-masked cameras: prior exactly 0 and closeness 0 on both sides.
    let q = op.geometry.cells();
    for &c in masked {
        assert!(got[c * 2 * q..(c + 1) * 2 * q].iter().all(|&x| x == 0.0));
        assert!(want[c * 2 * q..(c + 1) * 2 * q].iter().all(|&x| x == 0.0));
    }
    want.iter()
        .zip(got)
        .map(|(w, g)| (w - g).abs() / w.abs().max(1.0))
        .fold(0f32, f32::max)
}

/// The prior subgraph as its own model: anchors and mask in, the replaced node out.
fn prior_subgraph(original: &TypedModel, fused: &TypedModel) -> (TypedModel, NexoAnchorPrior) {
    let node = fused
        .nodes()
        .iter()
        .find(|n| n.op_is::<NexoAnchorPrior>())
        .expect("no NexoAnchorPrior in the fused graph");
    let op = node.op_as::<NexoAnchorPrior>().unwrap().clone();
    let replaced = node.name.trim_end_matches(".nexo_anchor_prior");
    let out = original.node_by_name(replaced).unwrap().id;
    let mut sub = original.clone();
    sub.inputs = sub.inputs[2..].to_vec();
    sub.select_output_outlets(&[OutletId::new(out, 0)]).unwrap();
    (sub, op)
}

#[test]
fn pass_finds_the_prior_and_the_op_matches_tract_on_random_anchors() {
    for (bytes, v, masked) in [
        (EMBEDDED_F32.to_vec(), 6, vec![0usize]),
        (EMBEDDED_F32.to_vec(), 1, vec![]),
        (std::fs::read(TINY).unwrap(), 5, vec![1, 4]),
    ] {
        let (net, original) = common::decluttered(&bytes, v);
        let mut fused = original.clone();
        let (n, diff) = fused_anchor_prior(&mut fused, &net.contract).unwrap();
        assert_eq!(n, 1, "pass did not fuse (difference {diff:?})");
        assert!(diff.unwrap() <= 1e-5, "load-time difference {diff:?}");
        let (sub, op) = prior_subgraph(&original, &fused);
        assert_eq!(op.cameras, v);
        for seed in 1..4 {
            let d = op_vs_tract(&sub, &op, seed, &masked);
            eprintln!(
                "V {v}, A {}, seed {seed}: max relative difference {d:e}",
                op.anchors
            );
            assert!(d <= 1e-5, "difference {d}");
        }
    }
}

#[test]
fn pass_refuses_a_prior_with_other_constants() {
    let (net, original) = common::decluttered(&EMBEDDED_F32, 2);
    let mut contract = net.contract.clone();
    contract.patch *= 2; // a coarser token grid: other distances, another prior
    let mut m = original.clone();
    let (n, diff) = fused_anchor_prior(&mut m, &contract).unwrap();
    assert_eq!(n, 0);
    assert!(diff.unwrap() > 1e-2, "{diff:?}");
    assert!(!m.nodes().iter().any(|n| n.op_is::<NexoAnchorPrior>()));
    assert_eq!(m.nodes().len(), original.nodes().len());
}

#[test]
fn op_run_allocates_only_its_output() {
    let op = NexoAnchorPrior::for_network(6, 256, 288, 160, 16, 0.1);
    // Valid anchors spread over the image, so that both passes of the kernel run (an
    // all-masked camera skips the second).
    let spread: Vec<f32> = (0..6 * 256)
        .flat_map(|i| [(i % 16) as f32 / 16.0, (i / 16 % 16) as f32 / 16.0, 5.0])
        .collect();
    let anchors = Tensor::from_shape(&[6, 256, 3], &spread)
        .unwrap()
        .into_tvalue();
    let mask = Tensor::from_shape(&[6, 256], &vec![1f32; 6 * 256])
        .unwrap()
        .into_tvalue();
    let x = [anchors, mask];
    let mut scratch = [nexo::kernels::anchor_prior::PriorScratch::new(256)];
    let d = common::allocations_in_ten_calls(|| drop(op.run(&x, &mut scratch).unwrap()));
    // The output's buffer and its `Arc`, as for every tract op; nothing per camera.
    assert_eq!(d.own + d.tract, 20, "{d:?}");
    assert_eq!(d.system, 0);
}

#[test]
fn whole_network_with_the_fused_prior_matches_tract() {
    let net = Network::decode("nexo-small.onnx", &EMBEDDED_F32).unwrap();
    let inputs = common::network_inputs(&net);
    let run = |fused_prior: bool| {
        let options = PlanOptions {
            fused_attention: true,
            fused_prior,
            fused_conv: false,
            fused_linear: false,
            int8_scores: false,
            bf16_attention: Some(false),
        };
        let mut plan = net.plan_with(2, None, &options).unwrap();
        let out = plan.state.run(inputs.clone()).unwrap();
        let depth = out[0]
            .try_as_plain_ram()
            .unwrap()
            .as_slice::<f32>()
            .unwrap()
            .to_vec();
        (plan.fused_prior, depth)
    };
    let (n0, d0) = run(false);
    let (n1, d1) = run(true);
    assert_eq!((n0, n1), (0, 1));
    let rel = d0
        .iter()
        .zip(&d1)
        .map(|(a, b)| (a - b).abs() / a.abs())
        .fold(0f32, f32::max);
    eprintln!("fused prior vs tract: max relative Δdepth {rel:e}");
    assert!(rel <= 1e-5, "max relative Δdepth = {rel}");
}
