//! nexo's 1×1 convolution operator (`NexoPointwiseConv`, issue 8): the pass fuses the
//! depth head's 1×1 convolutions of the shipped and the tiny network, the op equals tract's
//! own EinSum + bias Add on random shapes (odd pixel counts, channel counts that are not a
//! multiple of the register tile, rank 3, no bias), the pass leaves alone what is not a
//! 1×1 convolution, the op allocates only its output, and the whole network is unchanged
//! within rounding.

mod common;

use nexo::model::pointwise::{fused_pointwise, NexoPointwiseConv};
use nexo::model::{Network, PlanOptions, EMBEDDED_F32};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::math::add;

const TINY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/models/tiny/nexo-tiny.onnx");

fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

/// `EinSum(x, W)` [+ bias] as tract declutters a 1×1 Conv: x `[N, I, spatial…]`, W `[O, I]`,
/// bias `[1, O, 1, …]`.
fn conv_model(shape: &[usize], o: usize, bias: bool, seed: u64) -> TypedModel {
    let (rank, i) = (shape.len(), shape[1]);
    let letters = ["NIL", "NIHW"][rank - 3];
    let out = letters.replace('I', "O");
    let expr = format!("{letters},OI->{out}");
    let mut m = TypedModel::default();
    let x = m.add_source("x", f32::fact(shape)).unwrap();
    let w = Tensor::from_shape(&[o, i], &values(o * i, seed)).unwrap();
    let w = m.add_const("w", w).unwrap();
    let op = EinSum::new(expr.parse().unwrap(), f32::datum_type());
    let mut y = m.wire_node("conv.einsum", op, &[x, w]).unwrap();
    if bias {
        let mut bshape = vec![1; rank];
        bshape[1] = o;
        let b = Tensor::from_shape(&bshape, &values(o, seed + 1)).unwrap();
        let b = m.add_const("bias", b).unwrap();
        y = m.wire_node("conv", add(), &[y[0], b]).unwrap();
    }
    m.select_output_outlets(&y).unwrap();
    m
}

fn run(model: TypedModel, x: &Tensor) -> Vec<f32> {
    let plan = model.into_optimized().unwrap().into_runnable().unwrap();
    let out = plan.run(tvec![x.clone().into_tvalue()]).unwrap();
    common::f32s(&out[0])
}

#[test]
fn op_matches_tract_on_random_shapes() {
    let cases: [(&[usize], usize, bool); 6] = [
        (&[6, 16, 80, 144], 16, true),
        (&[2, 16, 7, 11], 8, true),
        (&[3, 5, 4, 6], 7, true),
        (&[1, 48, 20, 36], 48, false),
        (&[2, 32, 181], 6, true),
        (&[4, 2, 9, 9], 32, true),
    ];
    for (k, &(shape, o, bias)) in cases.iter().enumerate() {
        let model = conv_model(shape, o, bias, k as u64 + 1);
        let n: usize = shape.iter().product();
        let x = Tensor::from_shape(shape, &values(n, 100 + k as u64)).unwrap();
        let want = run(model.clone(), &x);
        let mut fused = model.into_decluttered().unwrap();
        assert_eq!(fused_pointwise(&mut fused).unwrap(), 1, "{shape:?} → {o}");
        let ops = fused
            .nodes()
            .iter()
            .filter(|n| n.op_is::<NexoPointwiseConv>());
        assert_eq!(ops.count(), 1);
        let got = run(fused.clone(), &x);
        // The bias Add went into the op: nothing but the source, the op and constants.
        assert!(
            !fused
                .into_optimized()
                .unwrap()
                .nodes()
                .iter()
                .any(|n| n.op.name() == "Add" || n.op.name().contains("MatMul")),
            "{shape:?}: tract nodes left"
        );
        assert_eq!(got.len(), want.len());
        let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
        let d = got
            .iter()
            .zip(&want)
            .fold(0f32, |m, (g, w)| m.max((g - w).abs()));
        eprintln!("{shape:?} → {o} (bias {bias}): max difference {d:e} of scale {scale}");
        assert!(d <= 1e-5 * scale, "{shape:?}: difference {d}");
    }
}

#[test]
fn pass_leaves_other_einsums_alone() {
    // Weights that are not a constant (a second source), and a contraction over another
    // axis than the channels: neither is a 1×1 convolution.
    let mut m = TypedModel::default();
    let x = m.add_source("x", f32::fact([2, 4, 3, 3])).unwrap();
    let w = m.add_source("w", f32::fact([5, 4])).unwrap();
    let op = EinSum::new("NIHW,OI->NOHW".parse().unwrap(), f32::datum_type());
    let y = m.wire_node("e", op, &[x, w]).unwrap();
    let k = m
        .add_const("k", Tensor::from_shape(&[5, 3], &values(15, 3)).unwrap())
        .unwrap();
    let op = EinSum::new("NOHW,KH->NOKW".parse().unwrap(), f32::datum_type());
    let z = m.wire_node("f", op, &[y[0], k]).unwrap();
    m.select_output_outlets(&z).unwrap();
    let mut d = m.into_decluttered().unwrap();
    assert_eq!(fused_pointwise(&mut d).unwrap(), 0);
    assert!(!d.nodes().iter().any(|n| n.op_is::<NexoPointwiseConv>()));
}

#[test]
fn pass_fuses_the_head_convolutions_of_the_shipped_and_tiny_networks() {
    for (bytes, v) in [
        (EMBEDDED_F32.to_vec(), 6),
        (std::fs::read(TINY).unwrap(), 5),
    ] {
        let (_, mut model) = common::decluttered(&bytes, v);
        let n = fused_pointwise(&mut model).unwrap();
        let ops: Vec<String> = model
            .nodes()
            .iter()
            .filter(|n| n.op_is::<NexoPointwiseConv>())
            .map(|n| n.name.clone())
            .collect();
        eprintln!("V {v}: {n} fused: {ops:?}");
        // skip4, prior4, conv8.pw, conv4.pw, skip2, conv2, out.
        assert_eq!(n, 7, "{ops:?}");
        assert_eq!(ops.len(), 7);
        assert!(ops.iter().all(|name| name.contains("/head/")), "{ops:?}");
    }
}

#[test]
fn op_run_allocates_only_its_output() {
    let model = conv_model(&[6, 16, 80, 144], 16, true, 9);
    let mut fused = model.into_decluttered().unwrap();
    fused_pointwise(&mut fused).unwrap();
    let op = fused
        .nodes()
        .iter()
        .find_map(|n| n.op_as::<NexoPointwiseConv>())
        .unwrap()
        .clone();
    let x = Tensor::from_shape(&[6, 16, 80, 144], &values(6 * 16 * 11520, 4))
        .unwrap()
        .into_tvalue();
    let d = common::allocations_in_ten_calls(|| drop(op.run(&x).unwrap()));
    // The output's buffer and its `Arc`, as for every tract op.
    assert_eq!(d.own + d.tract, 20, "{d:?}");
    assert_eq!(d.system, 0);
}

#[test]
fn whole_network_with_the_fused_convolutions_matches_tract() {
    let net = Network::decode("nexo-small.onnx", EMBEDDED_F32).unwrap();
    let inputs = common::network_inputs(&net);
    let run = |fused_pointwise: bool| {
        let options = PlanOptions {
            threads: 1,
            fused_attention: true,
            fused_prior: true,
            fused_pointwise,
        };
        let mut plan = net.plan_with(2, None, &options).unwrap();
        let out = plan.state.run(inputs.clone()).unwrap();
        (
            plan.fused_pointwise,
            common::f32s(&out[0]),
            common::f32s(&out[1]),
        )
    };
    let (n0, d0, c0) = run(false);
    let (n1, d1, c1) = run(true);
    assert_eq!((n0, n1), (0, 7));
    let rel = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs() / x.abs().max(1e-3))
            .fold(0f32, f32::max)
    };
    let (rd, rc) = (rel(&d0, &d1), rel(&c0, &c1));
    eprintln!("fused 1×1 convolutions vs tract: max relative Δdepth {rd:e}, Δconfidence {rc:e}");
    assert!(rd <= 1e-5, "max relative Δdepth = {rd}");
    assert!(rc <= 1e-5, "max relative Δconfidence = {rc}");
}
