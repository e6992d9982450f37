//! nexo's linear layer (`NexoLinear`). The kernel against an f64 reference on odd shapes,
//! every SIMD path bitwise against the portable one; the op bitwise against tract's own
//! subgraph (EinSum + bias Add, with scale, GELU, residual, and the layer norm before it);
//! what the passes take from the shipped network and what they leave; the whole network
//! bitwise equal with and without the op, at one and two threads; refusals; allocations.

mod common;

use common::EMBEDDED_F32;
use nexo::kernels::cpu::KernelPath;
use nexo::kernels::linear::{self, LayerNorm, Linear, LinearWeights, Step, Weights};
use nexo::kernels::workers::Workers;
use nexo::model::linear::{fused_layer_norm, fused_linear, reference_subgraph, NexoLinear};
use nexo::model::product_layout::plain_products;
use nexo::model::Network;
use tract_onnx::prelude::*;

const TINY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/models/tiny/nexo-tiny.onnx");

fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_add(0x9E37_79B9);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn product_matches_an_f64_reference_on_every_path() {
    let shapes = [
        (1, 1, 1),
        (7, 3, 5),
        (13, 64, 17),
        (48, 64, 192),
        (50, 256, 64),
        (9, 4, 16),
        (31, 33, 33),
    ];
    for &(m, k, n) in &shapes {
        let w = values(k * n, 1);
        let b = values(n, 2);
        let x = values(m * k, 3);
        let packed = LinearWeights::from_kn(&w, k, n, Some(&b)).unwrap();
        let mut portable = vec![0f32; m * n];
        linear::product_on(&packed, KernelPath::Scalar, &x, m, &mut portable);
        for mm in 0..m {
            for nn in 0..n {
                let want: f64 = b[nn] as f64
                    + (0..k)
                        .map(|kk| x[mm * k + kk] as f64 * w[kk * n + nn] as f64)
                        .sum::<f64>();
                let got = portable[mm * n + nn] as f64;
                let tol = 2e-6 * (1.0 + want.abs()) * (k as f64).sqrt();
                assert!(
                    (got - want).abs() <= tol,
                    "{m}×{k}×{n} at ({mm},{nn}): {got} vs {want}"
                );
            }
        }
        for path in linear::paths() {
            let mut out = vec![f32::NAN; m * n];
            linear::product_on(&packed, path, &x, m, &mut out);
            assert_eq!(
                bits(&out),
                bits(&portable),
                "{path:?} vs portable, {m}×{k}×{n}"
            );
        }
    }
}

#[test]
fn refuses_mismatched_buffers_without_writing() {
    let w = Weights::F32(LinearWeights::from_kn(&[1.0; 6], 2, 3, None).unwrap());
    let layer = Linear {
        weights: &w,
        norm: None,
        steps: &[],
    };
    let mut out = vec![7.0f32; 9];
    assert!(linear::linear(&layer, &[0.0; 5], None, 3, &mut out).is_err());
    assert!(linear::linear(&layer, &[0.0; 6], None, 3, &mut out[..8]).is_err());
    let with_residual = Linear {
        steps: &[Step::Residual],
        ..layer
    };
    assert!(linear::linear(&with_residual, &[0.0; 6], None, 3, &mut out).is_err());
    assert!(linear::linear(&with_residual, &[0.0; 6], Some(&[0.0; 8]), 3, &mut out).is_err());
    assert!(out.iter().all(|&v| v == 7.0));
    assert!(LinearWeights::from_kn(&[1.0; 5], 2, 3, None).is_err());
    assert!(LinearWeights::from_kn(&[1.0; 6], 2, 3, Some(&[0.0; 2])).is_err());
    assert!(LinearWeights::from_kn(&[], 0, 3, None).is_err());
}

fn run_model(model: TypedModel, inputs: &[Tensor]) -> Vec<f32> {
    let plan = model.into_optimized().unwrap().into_runnable().unwrap();
    let out = plan
        .run(inputs.iter().map(|t| t.clone().into_tvalue()).collect())
        .unwrap();
    common::f32s(&out[0])
}

/// The op against tract's own subgraph: the same bits, with every kind of step and with the
/// layer norm taken into its prologue, at the model's shapes and odd ones.
#[test]
fn op_is_bitwise_equal_to_tracts_subgraph() {
    let ln = |k: usize, seed: u64| LayerNorm {
        eps: 1e-5,
        gamma: Some(values(k, seed).iter().map(|v| 1.0 + 0.5 * v).collect()),
        beta: Some(values(k, seed + 1)),
    };
    type Case = (&'static [usize], usize, bool, bool, Vec<Step>);
    let late_bias = |n: usize, seed: u64| Step::Bias(values(n, seed).into());
    let cases: [Case; 11] = [
        (&[6, 180, 64], 64, true, false, vec![]), // k/v projection
        (&[6, 180, 64], 64, true, true, vec![Step::Scale(0.17677669)]), // q: norm, bias, scale
        (&[6, 180, 64], 256, true, true, vec![Step::Gelu]), // fc1
        (&[6, 180, 256], 64, true, false, vec![Step::Residual]), // fc2
        (&[6, 256, 4], 16, false, false, vec![Step::Residual]), // SMA encoder piece
        // SMA's fuse.0, the last of its partial products: the sum, the bias, the GELU.
        (
            &[6, 256, 16],
            64,
            false,
            false,
            vec![Step::Residual, late_bias(64, 60), Step::Gelu],
        ),
        (
            &[2, 37, 33],
            21,
            true,
            true,
            vec![Step::Gelu, Step::Residual],
        ),
        (&[1, 5, 7], 3, false, true, vec![]),
        (
            &[3, 49, 64],
            40,
            true,
            false,
            vec![Step::Scale(-2.5), Step::Gelu],
        ),
        (
            &[4, 9, 12],
            24,
            true,
            false,
            vec![Step::Scale(0.5), late_bias(24, 61)],
        ),
        (&[1, 1, 1], 1, true, false, vec![]),
    ];
    for (c, (shape, n, bias, norm, steps)) in cases.iter().enumerate() {
        let (shape, n, bias, norm, steps) = (*shape, *n, *bias, *norm, steps.as_slice());
        let k = shape[2];
        let w = values(k * n, 10 + c as u64);
        let b = bias.then(|| values(n, 20 + c as u64));
        let norm = norm.then(|| ln(k, 30 + c as u64));
        let model = reference_subgraph(shape, &w, b.as_deref(), norm.as_ref(), steps).unwrap();
        let mut inputs =
            vec![
                Tensor::from_shape(shape, &values(shape.iter().product(), 40 + c as u64)).unwrap(),
            ];
        if steps.contains(&Step::Residual) {
            let rs = [shape[0], shape[1], n];
            inputs.push(
                Tensor::from_shape(&rs, &values(rs.iter().product(), 50 + c as u64)).unwrap(),
            );
        }
        let want = run_model(model.clone(), &inputs);
        let mut fused = model.into_decluttered().unwrap();
        assert_eq!(fused_linear(&mut fused).unwrap(), 1, "case {c}");
        assert_eq!(
            fused_layer_norm(&mut fused).unwrap(),
            norm.is_some() as usize,
            "case {c}"
        );
        let op = fused
            .nodes()
            .iter()
            .find_map(|n| n.op_as::<NexoLinear>())
            .unwrap()
            .clone();
        assert_eq!(op.steps.as_slice(), steps, "case {c}: the steps it took");
        assert_eq!(op.norm.is_some(), norm.is_some());
        let optimized = fused.clone().into_optimized().unwrap();
        let left: Vec<String> = optimized
            .nodes()
            .iter()
            .filter(|n| {
                !n.op_is::<NexoLinear>()
                    && !n.op.name().contains("Source")
                    && !n.op.name().contains("Const")
            })
            .map(|n| n.op.name().to_string())
            .collect();
        assert!(left.is_empty(), "case {c}: tract nodes left: {left:?}");
        let got = run_model(fused, &inputs);
        assert_eq!(
            bits(&got),
            bits(&want),
            "case {c}: {shape:?} → {n}, steps {steps:?}"
        );
    }
}

/// A 1×1 convolution read channels-last and written channels-first, with its bias: the
/// product is rewritten with the channels last, its bias Add moved before the axis move,
/// and the op takes both — the same bits as tract's graph. Outputs whose rows are not x's
/// leading axes in order are left alone.
#[test]
fn channels_first_products_become_linears_with_their_bias() {
    use tract_onnx::tract_core::ops::einsum::EinSum;
    let build_w = |spec: &str, w_shape: &[usize], bias_shape: &[usize]| {
        let mut m = TypedModel::default();
        let x = m.add_source("x", f32::fact([2, 3, 5, 8])).unwrap();
        let w = m
            .add_const(
                "w",
                Tensor::from_shape(w_shape, &values(w_shape.iter().product(), 3)).unwrap(),
            )
            .unwrap();
        let axes = spec.parse().unwrap();
        let y = m
            .wire_node("conv", EinSum::new(axes, f32::datum_type()), &[x, w])
            .unwrap();
        let n: usize = bias_shape.iter().product();
        let b = m
            .add_const("b", Tensor::from_shape(bias_shape, &values(n, 4)).unwrap())
            .unwrap();
        let z = m
            .wire_node("bias", tract_onnx::tract_core::ops::math::add(), &[y[0], b])
            .unwrap();
        m.select_output_outlets(&z).unwrap();
        m
    };
    let build = |spec: &str, bias_shape: &[usize]| build_w(spec, &[6, 8], bias_shape);
    let x = Tensor::from_shape(&[2, 3, 5, 8], &values(240, 5)).unwrap();
    // (Typed binary ops take operands of one rank: tract's importer adds the unit axes.)
    {
        let bias_shape = &[1, 6, 1, 1][..];
        let model = build("nhwc,oc->nohw", bias_shape);
        let want = run_model(model.clone(), std::slice::from_ref(&x));
        let mut m = model.into_decluttered().unwrap();
        assert_eq!(plain_products(&mut m).unwrap(), 1);
        assert_eq!(fused_linear(&mut m).unwrap(), 1);
        let optimized = m.clone().into_optimized().unwrap();
        let ops: Vec<String> = optimized
            .nodes()
            .iter()
            .filter(|n| !n.op.name().contains("Source") && !n.op.name().contains("Const"))
            .map(|n| n.op.name().to_string())
            .collect();
        assert_eq!(ops, ["NexoLinear", "MoveAxis"], "bias {bias_shape:?}");
        assert_eq!(
            bits(&run_model(m, std::slice::from_ref(&x))),
            bits(&want),
            "bias {bias_shape:?}"
        );
    }
    // A bias per spatial position is not the product's epilogue: the move stays after the
    // Add, which stays tract's; the values are unchanged.
    let model = build("nhwc,oc->nohw", &[1, 1, 1, 5]);
    let want = run_model(model.clone(), std::slice::from_ref(&x));
    let mut m = model.into_decluttered().unwrap();
    assert_eq!(plain_products(&mut m).unwrap(), 1);
    assert_eq!(bits(&run_model(m, std::slice::from_ref(&x))), bits(&want));
    // Rows out of x's order, or the weight's axis already last: left alone.
    for spec in ["nhwc,oc->nowh", "nhwc,oc->nhwo"] {
        let mut m = build(spec, &[1, 1, 1, 1]).into_decluttered().unwrap();
        assert_eq!(plain_products(&mut m).unwrap(), 0, "{spec}");
    }
    // A weight with an axis of the rows (a batched product): not NexoLinear's, left alone.
    let mut m = build_w("nhwc,noc->nohw", &[2, 6, 8], &[1, 1, 1, 1])
        .into_decluttered()
        .unwrap();
    assert_eq!(plain_products(&mut m).unwrap(), 0, "batched weight");
}

#[test]
fn pass_leaves_activation_products_and_other_contractions_alone() {
    use tract_onnx::tract_core::ops::einsum::EinSum;
    let mut m = TypedModel::default();
    let x = m.add_source("x", f32::fact([2, 4, 3])).unwrap();
    let y = m.add_source("y", f32::fact([2, 3, 5])).unwrap();
    // Both operands activations (QKᵀ-like).
    let op = EinSum::new("amk,akn->amn".parse().unwrap(), f32::datum_type());
    let z = m.wire_node("act", op, &[x, y]).unwrap();
    // A constant contracted with a leading axis of x: not a row-major product.
    let k = m
        .add_const("k", Tensor::from_shape(&[2, 6], &values(12, 3)).unwrap())
        .unwrap();
    let op = EinSum::new("amn,ab->bmn".parse().unwrap(), f32::datum_type());
    let o = m.wire_node("lead", op, &[z[0], k]).unwrap();
    m.select_output_outlets(&o).unwrap();
    let mut d = m.into_decluttered().unwrap();
    assert_eq!(fused_linear(&mut d).unwrap(), 0);
}

#[test]
fn passes_take_every_weight_product_of_the_shipped_and_tiny_networks() {
    for (bytes, v) in [
        (EMBEDDED_F32.to_vec(), 6),
        (std::fs::read(TINY).unwrap(), 5),
    ] {
        let (_, mut model) = common::decluttered(&bytes, v);
        nexo::model::passes::fused_attention(&mut model).unwrap();
        nexo::model::pointwise::fused_pointwise(&mut model).unwrap();
        let taps = plain_products(&mut model).unwrap();
        assert_eq!(taps, 4, "the head's four taps, channels-first");
        let n = fused_linear(&mut model).unwrap();
        let normed = fused_layer_norm(&mut model).unwrap();
        // Per block: q, k, v, proj, fc1, fc2 (8 blocks); per SMA: 4 pos + 3 dep pieces,
        // vis, 3 fuse pieces, fuse.2, q, 2 kv, o (2 SMAs); the head's 4 taps.
        eprintln!("V {v}: {n} linear, {normed} with their layer norm");
        assert_eq!(n, 8 * 6 + 2 * 15 + 4, "linear nodes");
        // Shipped: q, k, v and fc1 of each block read a layer norm that feeds only them.
        // The untrained tiny model's norms are γ = 1, β = 0, which tract folds away and then
        // shares one norm between a block and a head tap: those stay tract's.
        if v == 6 {
            assert_eq!(normed, 8 * 4, "layer norms taken in");
        } else {
            assert!(normed >= 16, "layer norms taken in: {normed}");
        }
        // What stays EinSum: the SMA tent sampling (activation × activation), the
        // K = 1 products of the depth encoder (rank-1 weights), the anchor prior's product
        // (the prior's own op takes it).
        let left: Vec<String> = model
            .nodes()
            .iter()
            .filter(|n| n.op.name() == "EinSum")
            .map(|n| n.name.clone())
            .collect();
        assert!(
            left.iter()
                .all(|n| n.contains("/sma.") || n.contains("/prior/")),
            "{left:?}"
        );
    }
}

/// The whole shipped network: bitwise the same depth and confidence with the op as with
/// tract's graph, and at two threads as at one.
#[test]
fn whole_network_is_bitwise_unchanged_and_thread_count_independent() {
    let net = Network::decode("nexo-small.onnx", &EMBEDDED_F32).unwrap();
    let inputs = common::network_inputs(&net);
    let run = |fused_linear: bool, threads: usize| {
        let (plan, d, c) = common::run_two_cameras(&net, &inputs, fused_linear, threads);
        (
            (
                plan.fused_linear,
                plan.fused_standalone_norms,
                plan.grouped_linear,
            ),
            d,
            c,
        )
    };
    let (n0, d0, c0) = run(false, 1);
    let (n1, d1, c1) = run(true, 1);
    let (n2, d2, c2) = run(true, 2);
    // 82 linear layers; the six layer norms left outside them (SMA's two `norm_x`, the
    // head's four tap norms) as nexo's standalone op; q, k and v of the eight blocks in
    // groups of three sharing their norm.
    assert_eq!((n0, n1, n2), ((0, 0, 0), (82, 6, 24), (82, 6, 24)));
    assert!(
        d0 == d1 && c0 == c1,
        "NexoLinear changed the network's output"
    );
    assert!(
        d1 == d2 && c1 == c2,
        "two threads changed the network's output"
    );
}

/// `LayerNorm → Mul(γ) → Add(β)` (or a part of it) over the last axis of `shape`.
/// One camera: tract's declutter drops the camera axis of size 1 from one side of the
/// products (`amk,kn->mn`, `mk,kn->amn`). Every weight product is still taken (the f32 and
/// the int8 network), bitwise as tract's graph.
#[test]
fn one_camera_network_takes_every_product_bitwise() {
    let mut nets = vec![(
        Network::decode("nexo-small.onnx", &EMBEDDED_F32).unwrap(),
        82,
        0,
    )];
    if !common::EMBEDDED_INT8.is_empty() {
        let int8 = Network::decode("nexo-small-int8.onnx", &common::EMBEDDED_INT8).unwrap();
        let fast = nexo::kernels::linear_int8::Int8Path::detect().is_fast();
        nets.push((int8, 78, if fast { 62 } else { 0 }));
    }
    for (net, linears, int8) in nets {
        let inputs = common::first_camera(&common::network_inputs(&net));
        let run = |fused_linear: bool| {
            // (Integer attention scores would leave tract's graph: tested apart.)
            let options = nexo::model::PlanOptions {
                fused_linear,
                int8_scores: false,
                bf16_attention: Some(false),
                ..Default::default()
            };
            let (plan, d, c) = common::run_planned(&net, 1, &options, &inputs, 1);
            ((plan.fused_linear, plan.int8_linears), d, c)
        };
        let (n0, d0, c0) = run(false);
        let (n1, d1, c1) = run(true);
        assert_eq!((n0, n1), ((0, 0), (linears, int8)), "{}", net.name);
        assert!(
            d0 == d1 && c0 == c1,
            "NexoLinear changed the one-camera output of {}",
            net.name
        );
    }
}

fn norm_model(shape: &[usize], gamma: bool, beta: bool, seed: u64) -> TypedModel {
    use tract_onnx::tract_core::ops::math::{add, mul};
    use tract_onnx::tract_core::ops::nn::LayerNorm as TractLayerNorm;
    let k = *shape.last().unwrap();
    let rank = shape.len();
    let mut m = TypedModel::default();
    let mut x = m.add_source("x", f32::fact(shape)).unwrap();
    let eps = tensor0(1e-5f32).into_arc_tensor();
    x = m
        .wire_node(
            "ln",
            TractLayerNorm {
                axis: rank - 1,
                eps,
            },
            &[x],
        )
        .unwrap()[0];
    let mut per_k = vec![1; rank];
    per_k[rank - 1] = k;
    if gamma {
        let g = m
            .add_const("g", Tensor::from_shape(&per_k, &values(k, seed)).unwrap())
            .unwrap();
        x = m.wire_node("ln.gamma", mul(), &[x, g]).unwrap()[0];
    }
    if beta {
        let b = m
            .add_const(
                "b",
                Tensor::from_shape(&per_k, &values(k, seed + 1)).unwrap(),
            )
            .unwrap();
        x = m.wire_node("ln.beta", add(), &[x, b]).unwrap()[0];
    }
    m.select_output_outlets(&[x]).unwrap();
    m
}

/// The standalone layer norm against tract's `LayerNorm` and affine nodes, bit for bit: the
/// network's rows (lanes), a K that is not a multiple of 4 (row by row), without γ or β,
/// rows of large and of equal values, at 1 and 3 threads.
#[test]
fn standalone_layer_norm_is_tracts_bit_for_bit() {
    use nexo::model::layer_norm::{fused_standalone_layer_norm, NexoLayerNorm};
    let cases: [(&[usize], bool, bool); 4] = [
        (&[6, 180, 64], true, true),
        (&[2, 37, 36], true, true),
        (&[3, 13, 64], false, true),
        (&[50, 20], true, false),
    ];
    for (i, &(shape, gamma, beta)) in cases.iter().enumerate() {
        let model = norm_model(shape, gamma, beta, 20 + i as u64);
        let n: usize = shape.iter().product();
        let k = *shape.last().unwrap();
        let mut x = values(n, 30 + i as u64);
        // A row of large values around an offset, and a row of equal values.
        for (j, v) in x[..k].iter_mut().enumerate() {
            *v = 3e4 + j as f32 * 0.5;
        }
        x[k..2 * k].fill(7.0);
        let input = Tensor::from_shape(shape, &x).unwrap().into_tvalue();
        let want = {
            let plan = model
                .clone()
                .into_optimized()
                .unwrap()
                .into_runnable()
                .unwrap();
            plan.run(tvec![input.clone()]).unwrap()[0].clone()
        };
        let mut fused = model.into_decluttered().unwrap();
        assert_eq!(
            fused_standalone_layer_norm(&mut fused).unwrap(),
            1,
            "{shape:?}"
        );
        assert!(fused.nodes().iter().any(|n| n.op_is::<NexoLayerNorm>()));
        let plan = fused.into_optimized().unwrap().into_runnable().unwrap();
        let bits = |t: &Tensor| {
            common::f32s(t)
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>()
        };
        for threads in [1, 3] {
            let pool =
                Workers::start(threads, nexo::kernels::workers::DEFAULT_SPIN, |_| Ok(())).unwrap();
            let got = pool.enter(|| plan.run(tvec![input.clone()]).unwrap());
            assert_eq!(bits(&got[0]), bits(&want), "{shape:?} at {threads} threads");
        }
    }
}

#[test]
fn op_run_allocates_only_its_output_at_one_and_two_threads() {
    let shape = [6usize, 180, 64];
    let norm = LayerNorm {
        eps: 1e-5,
        gamma: Some(values(64, 1)),
        beta: Some(values(64, 2)),
    };
    let model = reference_subgraph(
        &shape,
        &values(64 * 256, 3),
        Some(&values(256, 4)),
        Some(&norm),
        &[Step::Gelu],
    )
    .unwrap();
    let mut fused = model.into_decluttered().unwrap();
    fused_linear(&mut fused).unwrap();
    fused_layer_norm(&mut fused).unwrap();
    let op = fused
        .nodes()
        .iter()
        .find_map(|n| n.op_as::<NexoLinear>())
        .unwrap()
        .clone();
    let x = Tensor::from_shape(&shape, &values(6 * 180 * 64, 5))
        .unwrap()
        .into_tvalue();
    for threads in [1, 2] {
        let pool =
            Workers::start(threads, nexo::kernels::workers::DEFAULT_SPIN, |_| Ok(())).unwrap();
        let d = pool.enter(|| {
            common::allocations_in_ten_calls(|| drop(op.run(std::slice::from_ref(&x)).unwrap()))
        });
        // The output's buffer and its `Arc`, as for every tract op (on this thread; the
        // worker's share allocates nothing, counted in tests/no_alloc.rs).
        assert_eq!(d.own + d.tract, 20, "{threads} threads: {d:?}");
        assert_eq!(d.system, 0);
    }
}

/// Layers that read the same rows through one layer norm, run as a group: each layer's
/// output has the bits of running it alone, f32 and int8, with every step a group takes, on
/// row counts around the row block, at one, two and three threads.
#[test]
fn a_group_gives_each_layer_the_bits_of_running_it_alone() {
    use nexo::kernels::linear_int8::QuantWeights;
    let k = 64;
    let norm = LayerNorm {
        eps: 1e-5,
        gamma: Some(values(k, 1)),
        beta: Some(values(k, 2)),
    };
    let f32_layer = |n: usize, seed: u64| {
        Weights::F32(
            LinearWeights::from_kn(&values(k * n, seed), k, n, Some(&values(n, seed + 1))).unwrap(),
        )
    };
    let int8_layer = |n: usize, seed: u64| {
        let w = values(k * n, seed);
        let q = |r: usize, c: usize| ((w[r * n + c] * 63.0).round() as i8).clamp(-63, 63);
        let scale = vec![0.01f32; n];
        Weights::Int8(QuantWeights::new(k, n, q, 40.0, &scale, Some(&values(n, seed + 1))).unwrap())
    };
    let steps: [&[Step]; 3] = [&[Step::Scale(0.125)], &[], &[Step::Gelu]];
    for (kind, make) in [
        ("f32", &f32_layer as &dyn Fn(usize, u64) -> Weights),
        ("int8", &int8_layer),
    ] {
        let widths = [64usize, 64, 48];
        let weights: Vec<Weights> = widths
            .iter()
            .enumerate()
            .map(|(i, &n)| make(n, 10 + i as u64 * 7))
            .collect();
        let layers: Vec<Linear<'_>> = weights
            .iter()
            .zip(steps)
            .map(|(w, st)| Linear {
                weights: w,
                norm: Some(&norm),
                steps: st,
            })
            .collect();
        for m in [1usize, 23, 24, 25, 97, 1080] {
            let x = values(m * k, m as u64);
            let alone: Vec<Vec<f32>> = layers
                .iter()
                .zip(widths)
                .map(|(l, n)| {
                    let mut o = vec![0f32; m * n];
                    linear::linear(l, &x, None, m, &mut o).unwrap();
                    o
                })
                .collect();
            for threads in [1, 2, 3] {
                let pool =
                    Workers::start(threads, nexo::kernels::workers::DEFAULT_SPIN, |_| Ok(()))
                        .unwrap();
                let mut outs: Vec<Vec<f32>> =
                    widths.iter().map(|n| vec![f32::NAN; m * n]).collect();
                let mut views: Vec<&mut [f32]> = outs.iter_mut().map(|o| &mut o[..]).collect();
                pool.enter(|| linear::linear_group(&layers, &x, m, &mut views))
                    .unwrap();
                for (i, (got, want)) in outs.iter().zip(&alone).enumerate() {
                    assert_eq!(
                        bits(got),
                        bits(want),
                        "{kind} layer {i}, m {m}, {threads} threads"
                    );
                }
            }
        }
    }
}

/// What a group refuses: layers that do not read the same normed rows, a residual step,
/// outputs of the wrong size, more layers than outputs or than MAX_GROUP.
#[test]
fn a_group_refuses_what_it_cannot_share() {
    let k = 16;
    let norm = LayerNorm {
        eps: 1e-5,
        gamma: None,
        beta: None,
    };
    let other_norm = LayerNorm {
        eps: 1e-6,
        ..norm.clone()
    };
    let w = Weights::F32(LinearWeights::from_kn(&values(k * 8, 3), k, 8, None).unwrap());
    let wide = Weights::F32(LinearWeights::from_kn(&values(2 * k * 8, 4), 2 * k, 8, None).unwrap());
    let layer = |weights, norm, steps| Linear {
        weights,
        norm,
        steps,
    };
    let m = 5;
    let x = values(m * k, 5);
    let run = |layers: &[Linear<'_>], sizes: &[usize]| {
        let mut outs: Vec<Vec<f32>> = sizes.iter().map(|s| vec![0f32; *s]).collect();
        let mut views: Vec<&mut [f32]> = outs.iter_mut().map(|o| &mut o[..]).collect();
        linear::linear_group(layers, &x, m, &mut views).map(|_| ())
    };
    let ok = layer(&w, Some(&norm), &[][..]);
    assert!(run(&[ok, ok], &[40, 40]).is_ok());
    assert!(run(&[], &[]).is_err());
    assert!(run(&[ok, layer(&w, Some(&other_norm), &[])], &[40, 40]).is_err());
    assert!(run(&[ok, layer(&w, None, &[])], &[40, 40]).is_err());
    assert!(run(&[ok, layer(&wide, Some(&norm), &[])], &[40, 40]).is_err());
    assert!(run(&[ok, layer(&w, Some(&norm), &[Step::Residual])], &[40, 40]).is_err());
    assert!(run(&[ok, ok], &[40, 39]).is_err());
    assert!(run(&[ok, ok], &[40]).is_err());
    assert!(run(&[ok; 5], &[40; 5]).is_err());
}
