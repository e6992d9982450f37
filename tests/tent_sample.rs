//! SMA's bilinear sampling at the anchors as nexo's op (`NexoTentSample`): the pass takes
//! the two sampling products of the shipped network and the one of the tiny network, the
//! network with them is tract's bit for bit (on the parity frames and on anchors at token
//! centres, edges and outside the image), a sampling with other constants is left to
//! tract, and the op allocates only its output and gives the same bits on 1–3 threads.

mod common;

use common::EMBEDDED_F32;
use nexo::kernels::workers::{Workers, DEFAULT_SPIN};
use nexo::model::tent_sample::{fused_tent_sample, NexoTentSample};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::konst::Const;

const TINY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/models/tiny/nexo-tiny.onnx");

fn grid(net: &nexo::model::Network) -> (usize, usize) {
    let c = &net.contract;
    ((c.width / c.patch) as usize, (c.height / c.patch) as usize)
}

fn bits(t: &Tensor) -> Vec<u32> {
    common::f32s(t).iter().map(|x| x.to_bits()).collect()
}

/// Runs a decluttered network on `inputs`: depth and confidence bits.
fn outputs(model: TypedModel, inputs: &TVec<TValue>) -> (Vec<u32>, Vec<u32>) {
    let plan = model.into_optimized().unwrap().into_runnable().unwrap();
    let out = plan.run(inputs.clone()).unwrap();
    (bits(&out[0]), bits(&out[1]))
}

#[test]
fn the_network_with_the_op_is_tracts_bit_for_bit() {
    let (net, model) = common::decluttered(&EMBEDDED_F32, 2);
    let (cols, rows) = grid(&net);
    let mut fused = model.clone();
    assert_eq!(fused_tent_sample(&mut fused, cols, rows).unwrap(), (2, 0));
    let names: Vec<&str> = fused
        .nodes()
        .iter()
        .filter(|n| n.op_is::<NexoTentSample>())
        .map(|n| n.name.as_str())
        .collect();
    assert_eq!(
        names,
        [
            "/sma.3/MatMul.nexo_tent_sample",
            "/sma.7/MatMul.nexo_tent_sample"
        ]
    );
    let mut inputs = common::network_inputs(&net);
    assert_eq!(
        outputs(model.clone(), &inputs),
        outputs(fused.clone(), &inputs),
        "parity frames"
    );
    // Anchors on token centres, on the edges between tokens, on the image's borders and
    // outside it, every one valid.
    let a = net.contract.anchors;
    let anchors: Vec<f32> = (0..2 * a)
        .flat_map(|i| {
            let k = i as f32;
            let (u, v) = match i % 4 {
                0 => (((i % cols) as f32 + 0.5) / cols as f32, 0.5),
                1 => (
                    (i % cols) as f32 / cols as f32,
                    (i % rows) as f32 / rows as f32,
                ),
                2 => (-0.2 + 0.01 * (k % 7.0), 1.0 + 0.01 * (k % 5.0)),
                _ => ((k * 0.618).fract(), (k * 0.381).fract()),
            };
            [u, v, 2.0 + k % 40.0]
        })
        .collect();
    inputs[2] = Tensor::from_shape(&[2, a, 3], &anchors)
        .unwrap()
        .into_tvalue();
    inputs[3] = Tensor::from_shape(&[2, a], &vec![1f32; 2 * a])
        .unwrap()
        .into_tvalue();
    assert_eq!(
        outputs(model, &inputs),
        outputs(fused, &inputs),
        "anchors on centres, edges and borders"
    );
}

#[test]
fn the_tiny_network_has_its_sampling_taken() {
    let bytes = std::fs::read(TINY).unwrap();
    let (net, mut model) = common::decluttered(&bytes, 3);
    let (cols, rows) = grid(&net);
    let (fused, left) = fused_tent_sample(&mut model, cols, rows).unwrap();
    assert!(fused >= 1 && left == 0, "{fused} taken, {left} left");
}

#[test]
fn a_sampling_with_other_constants_is_left_to_tract() {
    let (net, mut model) = common::decluttered(&EMBEDDED_F32, 2);
    let (cols, rows) = grid(&net);
    // The clamp of the column coordinate at cols − 1, moved to cols − 2.
    let mut changed = 0;
    for node in model.nodes_mut() {
        if node.name.ends_with("/Clip.max.fix-rank.2") {
            if let Some(k) = node.op_as::<Const>() {
                let v = common::f32s(k.val());
                assert_eq!(v, [cols as f32 - 1.0], "{}", node.name);
                let t = Tensor::from_shape(k.val().shape(), &[cols as f32 - 2.0]).unwrap();
                node.op = Box::new(Const::new(t.into_arc_tensor()).unwrap());
                changed += 1;
            }
        }
    }
    assert!(changed >= 1);
    assert_eq!(fused_tent_sample(&mut model, cols, rows).unwrap(), (0, 2));
}

#[test]
fn the_op_allocates_only_its_output_and_is_the_same_on_any_thread_count() {
    let op = NexoTentSample {
        cameras: 6,
        anchors: 256,
        channels: 64,
        cols: 18,
        rows: 10,
    };
    let anchors: Vec<f32> = (0..6 * 256)
        .flat_map(|i| {
            let k = i as f32;
            [(k * 0.618).fract(), (k * 0.381).fract(), 10.0]
        })
        .collect();
    let x: Vec<f32> = (0..6 * 180 * 64)
        .map(|i| ((i * 37) % 101) as f32 * 0.02 - 1.0)
        .collect();
    let inputs = tvec![
        Tensor::from_shape(&[6, 256, 3], &anchors)
            .unwrap()
            .into_tvalue(),
        Tensor::from_shape(&[6, 180, 64], &x).unwrap().into_tvalue(),
    ];
    let one = bits(&op.run(&inputs).unwrap()[0]);
    let d = common::allocations_in_ten_calls(|| drop(op.run(&inputs).unwrap()));
    // The output's buffer and its `Arc`, as for every tract op.
    assert_eq!(d.own + d.tract, 20, "{d:?}");
    assert_eq!(d.system, 0);
    for threads in [2, 3] {
        let pool = Workers::start(threads, DEFAULT_SPIN, |_| Ok(())).unwrap();
        let par = pool.enter(|| bits(&op.run(&inputs).unwrap()[0]));
        assert_eq!(par, one, "{threads} threads");
    }
    // Inputs of another shape are an error, not a panic.
    let short = tvec![inputs[0].clone(), inputs[0].clone()];
    assert!(op.run(&short).is_err());
}
