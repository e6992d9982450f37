//! nexo's convolution operators. `NexoPointwiseConv`: the pass fuses the depth
//! head's 1×1 convolutions of the shipped and the tiny network, the op equals tract's own
//! EinSum + bias Add on random shapes (odd pixel counts, channel counts that are not a
//! multiple of the register tile, rank 3, no bias), the pass leaves alone what is not a
//! 1×1 convolution, the op allocates only its output. `NexoConv`: equals tract's Conv on
//! random windows (kernel, stride, padding, odd sizes), takes `stem1` and `stem2` and leaves
//! the patch embedding to tract; on `stem1`, which tract runs as its direct convolution, it
//! rounds differently, within 1e-6 of the terms' magnitude. `NexoPlaneDeconv`: equals
//! tract's one-channel transposed convolutions with overlapping taps bit for bit (the
//! prior's ×4 upsampling, borders, uneven axes, 1–3 threads) and takes the network's one.
//! `NexoDepthwise`: tract's depthwise convolutions bit for bit (the head's 3×3 ones, padded
//! borders, strides, uneven kernels, 1–3 threads), the network's two taken, a grouped
//! convolution that is not depthwise left alone.
//! `NexoPatchEmbed`: the patch embedding to token rows, tract's bit for bit on the network's
//! and on uneven windows, at 1–3 threads; overlapping, padded and untransposed
//! convolutions are left alone. The whole network is tract's bit for bit with every pass
//! but `stem1`'s, and within 1e-5 with it.

mod common;

use common::EMBEDDED_F32;
use nexo::kernels::workers::{Workers, DEFAULT_SPIN};
use nexo::model::conv::{self, fused_conv, NexoConv};
use nexo::model::deconv::{self, fused_deconv, NexoDeconv};
use nexo::model::depthwise::{self, fused_depthwise, NexoDepthwise};
use nexo::model::plane_deconv::{self, fused_plane_deconv, NexoPlaneDeconv};
use nexo::model::pointwise::{self, fused_pointwise, NexoPointwiseConv};
use nexo::model::{Network, PlanOptions};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::einsum::EinSum;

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

fn conv_model(shape: &[usize], o: usize, bias: bool, seed: u64) -> TypedModel {
    let w = values(o * shape[1], seed);
    let b = bias.then(|| values(o, seed + 1));
    pointwise::reference_subgraph(shape, &w, b.as_deref()).unwrap()
}

/// Largest |got − want| and the reference's scale (max |want|, at least 1).
fn max_difference(got: &[f32], want: &[f32]) -> (f32, f32) {
    assert_eq!(got.len(), want.len());
    let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
    let d = got
        .iter()
        .zip(want)
        .fold(0f32, |m, (g, w)| m.max((g - w).abs()));
    (d, scale)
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
        let (d, scale) = max_difference(&got, &want);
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

/// The plan with and without the convolution passes: the same network up to the rounding
/// of `stem1` (the one convolution tract runs as its direct convolution; see
/// `direct_convolution_passes_aside_the_network_is_bitwise_tracts` for the others).
#[test]
fn whole_network_with_the_fused_convolutions_is_tracts_up_to_stem1s_rounding() {
    let net = Network::decode("nexo-small.onnx", &EMBEDDED_F32).unwrap();
    let inputs = common::network_inputs(&net);
    let run = |fused_conv: bool| {
        let options = PlanOptions {
            fused_attention: true,
            fused_prior: true,
            fused_conv,
            fused_linear: false,
            int8_scores: false,
            bf16_attention: Some(false),
        };
        let mut plan = net.plan_with(2, None, &options).unwrap();
        let out = plan.state.run(inputs.clone()).unwrap();
        (
            plan.fused_conv,
            common::f32s(&out[0]),
            common::f32s(&out[1]),
        )
    };
    let (n0, d0, c0) = run(false);
    let (n1, d1, c1) = run(true);
    // The seven 1×1 convolutions of the head, stem1, stem2, the patch embedding, the head's
    // three ×2 upsamplings, the prior's ×4 one and the head's two depthwise 3×3.
    // (The head's two depthwise convolutions stay tract's on aarch64.)
    let want = if cfg!(target_arch = "aarch64") {
        14
    } else {
        16
    };
    assert_eq!((n0, n1), (0, want));
    let relative = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| ((x - y).abs() / y.abs().max(1e-3)) as f64)
            .fold(0f64, f64::max)
    };
    let (dd, dc) = (relative(&d1, &d0), relative(&c1, &c0));
    eprintln!("stem1's rounding through the network: depth {dd:e}, confidence {dc:e} relative");
    assert!(dd <= 1e-5 && dc <= 1e-5, "depth {dd}, confidence {dc}");
}

/// Every convolution pass but `stem1`'s (windows deeper than tract's direct convolution
/// takes) leaves the network's output bit for bit as tract computes it.
#[test]
fn direct_convolution_passes_aside_the_network_is_bitwise_tracts() {
    let (net, model) = common::decluttered(&EMBEDDED_F32, 2);
    let inputs = common::network_inputs(&net);
    let mut fused = model.clone();
    let n = fused_pointwise(&mut fused).unwrap()
        + conv::fused_conv_from(&mut fused, conv::TRACT_DIRECT_MAX_DEPTH + 1).unwrap()
        + nexo::model::patch_embed::fused_patch_embed(&mut fused).unwrap()
        + fused_deconv(&mut fused).unwrap()
        + fused_plane_deconv(&mut fused).unwrap()
        + fused_depthwise(&mut fused).unwrap();
    // (The head's two depthwise convolutions stay tract's on aarch64.)
    assert_eq!(
        n,
        if cfg!(target_arch = "aarch64") {
            13
        } else {
            15
        }
    );
    // The ReLUs after stem2 and the head's conv8.pw, conv4.pw and conv2 join those ops.
    assert_eq!(pointwise::fused_relu(&mut fused).unwrap(), 4);
    // The ×2 stages with skips (up4 with skip4 and prior4; up2 with skip2, then conv2
    // and out) as banded ops.
    assert_eq!(
        nexo::model::up_stage::fused_up_stage(&mut fused).unwrap(),
        2
    );
    let run = |m: TypedModel| {
        let plan = m.into_optimized().unwrap().into_runnable().unwrap();
        let out = plan.run(inputs.clone()).unwrap();
        (common::f32s(&out[0]), common::f32s(&out[1]))
    };
    let ((d0, c0), (d1, c1)) = (run(model), run(fused));
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert!(
        bits(&d0) == bits(&d1),
        "the fused convolutions changed the depth"
    );
    assert!(
        bits(&c0) == bits(&c1),
        "the fused convolutions changed the confidence"
    );
}

/// `stem1` (3 → 16 channels, 3×3, stride 2, on the network's 160 × 288 images) against
/// tract's direct convolution, which rounds differently: every output within 1e-6 of the
/// magnitude of its terms (Σ|w·x| + |b|), both within 1e-6 of an f64 reference; the same
/// bits on 1, 2 and 3 threads.
#[test]
fn shallow_conv_is_tracts_direct_convolution_within_rounding() {
    let (x, o, k, st, pad) = ([2, 3, 160, 288], 16, [3, 3], [2, 2], [1, 1, 1, 1]);
    let model = window_model(x, o, k, st, pad, 41);
    // window_model's weights and bias.
    let (w, b) = (values(o * x[1] * 9, 41), values(o, 42));
    let n: usize = x.iter().product();
    let input = Tensor::from_shape(&x, &values(n, 43)).unwrap();
    let tract = run(model.clone(), &input);
    let mut fused = model.into_decluttered().unwrap();
    assert_eq!(fused_conv(&mut fused).unwrap(), 1);
    let plan = fused.into_optimized().unwrap().into_runnable().unwrap();
    let go = || common::f32s(&plan.run(tvec![input.clone().into_tvalue()]).unwrap()[0]);
    let got = go();
    let xs = common::f32s(&input);
    let (c, h, wd, oh, ow) = (x[1], x[2], x[3], 80, 144);
    let (mut worst_tract, mut worst_exact, mut differing) = (0f64, 0f64, 0usize);
    for img in 0..x[0] {
        for oc in 0..o {
            for oy in 0..oh {
                for ox in 0..ow {
                    let (mut exact, mut mag) = (b[oc] as f64, (b[oc] as f64).abs());
                    for ci in 0..c {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (iy, ix) =
                                    ((2 * oy + ky) as isize - 1, (2 * ox + kx) as isize - 1);
                                if iy < 0 || ix < 0 || iy >= h as isize || ix >= wd as isize {
                                    continue;
                                }
                                let t = w[((oc * c + ci) * 3 + ky) * 3 + kx] as f64
                                    * xs[((img * c + ci) * h + iy as usize) * wd + ix as usize]
                                        as f64;
                                exact += t;
                                mag += t.abs();
                            }
                        }
                    }
                    let at = ((img * o + oc) * oh + oy) * ow + ox;
                    let (g, t) = (got[at] as f64, tract[at] as f64);
                    differing += usize::from(got[at].to_bits() != tract[at].to_bits());
                    worst_tract = worst_tract.max((g - t).abs() / mag);
                    worst_exact = worst_exact
                        .max((g - exact).abs() / mag)
                        .max((t - exact).abs() / mag);
                }
            }
        }
    }
    eprintln!(
        "stem1: {differing} of {} outputs differ from tract's; worst |nexo − tract| {worst_tract:e}, \
         worst |· − f64| {worst_exact:e} of the terms' magnitude",
        got.len()
    );
    assert!(worst_tract <= 1e-6 && worst_exact <= 1e-6);
    same_bits_on_2_and_3_threads(&got, go, 0);
}

fn window_model(
    x: [usize; 4],
    o: usize,
    k: [usize; 2],
    s: [usize; 2],
    pad: [usize; 4],
    seed: u64,
) -> TypedModel {
    let shape = [o, x[1], k[0], k[1]];
    let w = Tensor::from_shape(&shape, &values(shape.iter().product(), seed)).unwrap();
    conv::reference_subgraph(x, &w, &values(o, seed + 1), s, pad).unwrap()
}

#[test]
fn unfolded_conv_matches_tract_on_random_windows() {
    // (input, outputs, kernel, stride, padding before/after (rows, cols, rows, cols)).
    type Case = ([usize; 4], usize, [usize; 2], [usize; 2], [usize; 4]);
    let cases: [Case; 5] = [
        ([2, 16, 80, 144], 32, [3, 3], [2, 2], [1, 1, 1, 1]), // stem2
        ([1, 16, 9, 13], 7, [3, 3], [2, 2], [1, 1, 1, 1]),    // odd sizes
        ([3, 8, 10, 11], 5, [3, 3], [1, 1], [1, 1, 1, 1]),    // stride 1
        ([1, 9, 12, 7], 6, [5, 3], [2, 1], [2, 0, 1, 1]),     // asymmetric
        ([2, 16, 8, 8], 4, [3, 3], [2, 2], [0, 0, 0, 0]),     // no padding
    ];
    for (k, &(x, o, kernel, stride, pad)) in cases.iter().enumerate() {
        let model = window_model(x, o, kernel, stride, pad, 10 + k as u64);
        let n: usize = x.iter().product();
        let input = Tensor::from_shape(&x, &values(n, 200 + k as u64)).unwrap();
        let want = run(model.clone(), &input);
        let mut fused = model.into_decluttered().unwrap();
        assert_eq!(
            fused_conv(&mut fused).unwrap(),
            1,
            "{x:?} {kernel:?}/{stride:?}"
        );
        assert!(fused.nodes().iter().any(|n| n.op_is::<NexoConv>()));
        let got = run(fused, &input);
        let (d, scale) = max_difference(&got, &want);
        eprintln!("{x:?} → {o}, kernel {kernel:?} stride {stride:?} pad {pad:?}: max difference {d:e} of scale {scale}");
        assert!(d <= 1e-5 * scale, "{x:?}: difference {d}");
    }
}

#[test]
fn unfolded_conv_pass_leaves_shallow_and_non_overlapping_windows_to_tract() {
    // 2 channels × 3×3 = 18 < MIN_DEPTH; a 4×4 stride-4 patch embedding does not overlap.
    for model in [
        window_model([1, 2, 16, 16], 16, [3, 3], [2, 2], [1, 1, 1, 1], 1),
        window_model([1, 32, 16, 16], 64, [4, 4], [4, 4], [0, 0, 0, 0], 2),
    ] {
        let mut d = model.into_decluttered().unwrap();
        assert_eq!(fused_conv(&mut d).unwrap(), 0);
    }
    let (_, mut net) = common::decluttered(&EMBEDDED_F32, 6);
    assert_eq!(fused_conv(&mut net).unwrap(), 2);
    let names: Vec<&str> = net
        .nodes()
        .iter()
        .filter(|n| n.op_is::<NexoConv>())
        .map(|n| n.name.as_str())
        .collect();
    assert_eq!(names, ["/stem1/Conv.nexo_conv", "/stem2/Conv.nexo_conv"]);
}

#[test]
fn unfolded_conv_allocates_only_its_output() {
    let model = window_model([6, 16, 80, 144], 32, [3, 3], [2, 2], [1, 1, 1, 1], 3);
    let mut fused = model.into_decluttered().unwrap();
    fused_conv(&mut fused).unwrap();
    let op = fused
        .nodes()
        .iter()
        .find_map(|n| n.op_as::<NexoConv>())
        .unwrap()
        .clone();
    let x = Tensor::from_shape(&[6, 16, 80, 144], &values(6 * 16 * 11520, 5))
        .unwrap()
        .into_tvalue();
    let mut cols = [vec![0f32; op.scratch_len()]];
    let d = common::allocations_in_ten_calls(|| drop(op.run(&x, &mut cols).unwrap()));
    assert_eq!(d.own + d.tract, 20, "{d:?}");
    assert_eq!(d.system, 0);
}

// ---------------------------------------------------------------------------------------
// NexoPatchEmbed: non-overlapping windows to channels-last token rows.

/// A convolution without padding, reshaped to [N, O, OH·OW] and transposed to tokens: the
/// patch embedding as the decluttered network has it.
fn patch_model(x: [usize; 4], o: usize, k: [usize; 2], s: [usize; 2], seed: u64) -> TypedModel {
    use tract_onnx::tract_core::ops::change_axes::AxisOp;
    let mut m = window_model(x, o, k, s, [0, 0, 0, 0], seed);
    let (oh, ow) = ((x[2] - k[0]) / s[0] + 1, (x[3] - k[1]) / s[1] + 1);
    let y = m.output_outlets().unwrap()[0];
    let r = m
        .wire_node(
            "reshape",
            AxisOp::Reshape(2, tvec![oh.into(), ow.into()], tvec![(oh * ow).into()]),
            &[y],
        )
        .unwrap();
    let t = m.wire_node("tokens", AxisOp::Move(1, 2), &r).unwrap();
    m.select_output_outlets(&t).unwrap();
    m
}

#[test]
fn patch_embedding_is_tracts_bit_for_bit() {
    use nexo::model::patch_embed::{fused_patch_embed, NexoPatchEmbed};
    // (input, outputs, kernel, stride): the network's, a gap between windows, odd sizes.
    type Case = ([usize; 4], usize, [usize; 2], [usize; 2]);
    let cases: [Case; 3] = [
        ([2, 32, 40, 72], 64, [4, 4], [4, 4]),
        ([1, 5, 11, 13], 7, [2, 3], [3, 3]),
        ([3, 3, 9, 10], 20, [3, 2], [3, 2]),
    ];
    for (k, &(x, o, kernel, stride)) in cases.iter().enumerate() {
        let model = patch_model(x, o, kernel, stride, 60 + k as u64);
        let n: usize = x.iter().product();
        let input = Tensor::from_shape(&x, &values(n, 70 + k as u64)).unwrap();
        let want = run(model.clone(), &input);
        let mut fused = model.into_decluttered().unwrap();
        assert_eq!(fused_patch_embed(&mut fused).unwrap(), 1, "{x:?}");
        assert!(fused.nodes().iter().any(|n| n.op_is::<NexoPatchEmbed>()));
        let plan = fused.into_optimized().unwrap().into_runnable().unwrap();
        let go = || common::f32s(&plan.run(tvec![input.clone().into_tvalue()]).unwrap()[0]);
        let got = go();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(
            bits(&got),
            bits(&want),
            "{x:?} → {o}, {kernel:?}/{stride:?}"
        );
        same_bits_on_2_and_3_threads(&got, go, k);
    }
    // Overlapping or padded windows, and a convolution whose output is not transposed to
    // tokens, are left alone.
    for mut m in [
        window_model([1, 4, 8, 8], 8, [3, 3], [2, 2], [0, 0, 0, 0], 1),
        window_model([1, 4, 8, 8], 8, [2, 2], [2, 2], [1, 1, 1, 1], 2),
        window_model([1, 4, 8, 8], 8, [2, 2], [2, 2], [0, 0, 0, 0], 3),
    ] {
        m = m.into_decluttered().unwrap();
        assert_eq!(fused_patch_embed(&mut m).unwrap(), 0);
    }
    // The network's patch embedding.
    let (_, mut net) = common::decluttered(&EMBEDDED_F32, 6);
    assert_eq!(fused_patch_embed(&mut net).unwrap(), 1);
    // Allocations of one run: its output only.
    let op = patch_model([6, 32, 40, 72], 64, [4, 4], [4, 4], 9)
        .into_decluttered()
        .map(|mut m| {
            fused_patch_embed(&mut m).unwrap();
            m.nodes()
                .iter()
                .find_map(|n| n.op_as::<NexoPatchEmbed>())
                .unwrap()
                .clone()
        })
        .unwrap();
    let x = Tensor::from_shape(&[6, 32, 40, 72], &values(6 * 32 * 2880, 5))
        .unwrap()
        .into_tvalue();
    let mut rows = vec![0f32; op.scratch_len()];
    let d = common::allocations_in_ten_calls(|| drop(op.run(&x, &mut rows).unwrap()));
    assert_eq!(d.own + d.tract, 20, "{d:?}");
    assert_eq!(d.system, 0);
}

/// `run` on pools of 2 and 3 threads gives `one_thread`'s bits.
fn same_bits_on_2_and_3_threads(one_thread: &[f32], run: impl Fn() -> Vec<f32>, case: usize) {
    for threads in [2, 3] {
        let pool = Workers::start(threads, DEFAULT_SPIN, |_| Ok(())).unwrap();
        let par = pool.enter(&run);
        assert!(
            par.len() == one_thread.len()
                && par
                    .iter()
                    .zip(one_thread)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
            "case {case}: {threads} threads"
        );
    }
}

// ---------------------------------------------------------------------------------------
// NexoDeconv: transposed convolutions with kernel = stride, with their skips and ReLU.

fn deconv_model(
    x: [usize; 4],
    o: usize,
    k: [usize; 2],
    skip: bool,
    relu: bool,
    seed: u64,
) -> TypedModel {
    let shape = [o, x[1], k[0], k[1]];
    let w = Tensor::from_shape(&shape, &values(shape.iter().product(), seed)).unwrap();
    deconv::reference_subgraph(x, &w, &values(o, seed + 1), skip, relu).unwrap()
}

#[test]
fn deconv_is_bitwise_equal_to_tract_with_its_skip_and_relu() {
    type Case = ([usize; 4], usize, [usize; 2], bool, bool);
    let cases: [Case; 5] = [
        ([6, 64, 10, 18], 48, [2, 2], false, true), // up8
        ([6, 32, 40, 72], 16, [2, 2], true, true),  // up2 + skip + ReLU
        ([2, 5, 3, 7], 3, [2, 2], true, false),
        ([1, 4, 5, 5], 6, [3, 2], false, false), // kernel = stride, not square
        ([3, 1, 2, 2], 1, [1, 1], false, true),
    ];
    for (c, &(x, o, k, skip, relu)) in cases.iter().enumerate() {
        let model = deconv_model(x, o, k, skip, relu, 30 + c as u64);
        let mut inputs =
            vec![Tensor::from_shape(&x, &values(x.iter().product(), 60 + c as u64)).unwrap()];
        let out = [x[0], o, x[2] * k[0], x[3] * k[1]];
        if skip {
            inputs.push(
                Tensor::from_shape(&out, &values(out.iter().product(), 90 + c as u64)).unwrap(),
            );
        }
        let run = |m: TypedModel| {
            let plan = m.into_optimized().unwrap().into_runnable().unwrap();
            let r = plan
                .run(inputs.iter().map(|t| t.clone().into_tvalue()).collect())
                .unwrap();
            common::f32s(&r[0])
        };
        let want = run(model.clone());
        let mut fused = model.into_decluttered().unwrap();
        assert_eq!(fused_deconv(&mut fused).unwrap(), 1, "case {c}");
        let op = fused
            .nodes()
            .iter()
            .find_map(|n| n.op_as::<NexoDeconv>())
            .unwrap();
        assert_eq!(
            op.steps.len(),
            skip as usize + relu as usize,
            "case {c}: {:?}",
            op.steps
        );
        let got = run(fused.clone());
        let same = got
            .iter()
            .zip(&want)
            .all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(
            same && got.len() == want.len(),
            "case {c}: {x:?} → {o}, kernel {k:?}"
        );
        same_bits_on_2_and_3_threads(&got, || run(fused.clone()), c);
    }
}

// NexoPlaneDeconv: one-channel transposed convolutions whose taps overlap.

#[test]
fn plane_deconv_is_bitwise_equal_to_tract() {
    // (input, kernel, stride, pad): the prior's ×4 bilinear upsampling of a padded
    // [V, 1, 42, 74] map, a small one with every pixel near a border, and uneven axes.
    type Case = ([usize; 4], [usize; 2], [usize; 2], [usize; 2]);
    let cases: [Case; 4] = [
        ([6, 1, 42, 74], [8, 8], [4, 4], [6, 6]),
        ([2, 1, 3, 4], [8, 8], [4, 4], [6, 6]),
        ([1, 1, 5, 9], [3, 5], [2, 3], [1, 0]),
        ([3, 1, 7, 6], [4, 2], [2, 2], [0, 0]),
    ];
    for (c, &(x, k, s, p)) in cases.iter().enumerate() {
        let w =
            Tensor::from_shape(&[1, 1, k[0], k[1]], &values(k[0] * k[1], 40 + c as u64)).unwrap();
        let model = plane_deconv::reference_subgraph(x, &w, 0.25 * c as f32, s, p).unwrap();
        let input = Tensor::from_shape(&x, &values(x.iter().product(), 70 + c as u64)).unwrap();
        let case = format!("case {c}: {x:?}, kernel {k:?}, stride {s:?}, pad {p:?}");
        fused_is_tracts_bit_for_bit::<NexoPlaneDeconv>(model, &input, fused_plane_deconv, c, &case);
    }
}

/// `model` with the pass `fuse` (which must take one node, to op `O`) against tract's own
/// plan of it, bit for bit, and the fused plan the same on 1, 2 and 3 threads.
fn fused_is_tracts_bit_for_bit<O: TypedOp>(
    model: TypedModel,
    input: &Tensor,
    fuse: fn(&mut TypedModel) -> TractResult<usize>,
    c: usize,
    case: &str,
) {
    let run = |m: TypedModel| {
        let plan = m.into_optimized().unwrap().into_runnable().unwrap();
        common::f32s(&plan.run(tvec![input.clone().into_tvalue()]).unwrap()[0])
    };
    let want = run(model.clone());
    let mut fused = model.into_decluttered().unwrap();
    assert_eq!(fuse(&mut fused).unwrap(), 1, "{case}");
    assert!(fused.nodes().iter().any(|n| n.op_is::<O>()), "{case}");
    let got = run(fused.clone());
    assert_eq!(got.len(), want.len(), "{case}");
    assert!(
        got.iter()
            .zip(&want)
            .all(|(a, b)| a.to_bits() == b.to_bits()),
        "{case}"
    );
    same_bits_on_2_and_3_threads(&got, || run(fused.clone()), c);
}

#[test]
fn plane_deconv_leaves_other_transposed_convolutions() {
    // Kernel = stride (no overlap: NexoDeconv's), and two channels.
    let w = Tensor::from_shape(&[1, 1, 2, 2], &values(4, 1)).unwrap();
    let mut m = plane_deconv::reference_subgraph([1, 1, 4, 4], &w, 0.0, [2, 2], [0, 0])
        .unwrap()
        .into_decluttered()
        .unwrap();
    assert_eq!(fused_plane_deconv(&mut m).unwrap(), 0);
    let mut m = deconv_model([1, 2, 3, 3], 1, [2, 2], false, false, 5)
        .into_decluttered()
        .unwrap();
    assert_eq!(fused_plane_deconv(&mut m).unwrap(), 0);
}

#[test]
fn deconv_pass_takes_the_heads_three_upsamplings() {
    let (_, mut net) = common::decluttered(&EMBEDDED_F32, 6);
    fused_pointwise(&mut net).unwrap();
    assert_eq!(fused_deconv(&mut net).unwrap(), 3);
    // The final 8×8 stride-4 upsampling of the depth overlaps its taps: tract's.
    let left: Vec<&str> = net
        .nodes()
        .iter()
        .filter(|n| n.op.name() == "Deconv")
        .map(|n| n.name.as_str())
        .collect();
    assert_eq!(left, ["/up/ConvTranspose"]);
    // That one is NexoPlaneDeconv's.
    assert_eq!(fused_plane_deconv(&mut net).unwrap(), 1);
    assert!(!net.nodes().iter().any(|n| n.op.name() == "Deconv"));
}

// ---------------------------------------------------------------------------------------
// NexoDepthwise: depthwise convolutions (one filter per channel).

#[test]
fn depthwise_is_bitwise_equal_to_tract() {
    if cfg!(target_arch = "aarch64") {
        eprintln!("the depthwise pass is off on aarch64 (not tract's bits there)");
        return;
    }
    // (input, kernel, stride, pad before/after as rows, cols, rows, cols): the head's two
    // 3×3 convolutions, a 3×5 one on rows wide enough for the kernel's blocks, a plane
    // smaller than its kernel, strides, uneven kernels and pads.
    type Case = ([usize; 4], [usize; 2], [usize; 2], [usize; 4]);
    let cases: [Case; 7] = [
        ([6, 48, 20, 36], [3, 3], [1, 1], [1, 1, 1, 1]),
        ([2, 3, 7, 41], [3, 5], [1, 1], [1, 2, 1, 2]),
        ([6, 32, 40, 72], [3, 3], [1, 1], [1, 1, 1, 1]),
        ([2, 3, 2, 2], [3, 3], [1, 1], [1, 1, 1, 1]),
        ([1, 5, 9, 13], [5, 3], [2, 1], [2, 1, 2, 1]),
        ([3, 4, 7, 8], [3, 3], [2, 2], [0, 1, 1, 0]),
        ([1, 2, 6, 17], [1, 4], [1, 3], [0, 2, 0, 1]),
    ];
    for (c, &(x, k, s, p)) in cases.iter().enumerate() {
        let w = Tensor::from_shape(
            &[x[1], 1, k[0], k[1]],
            &values(x[1] * k[0] * k[1], 90 + c as u64),
        )
        .unwrap();
        let b = values(x[1], 95 + c as u64);
        let model = depthwise::reference_subgraph(x, &w, &b, s, p).unwrap();
        let input = Tensor::from_shape(&x, &values(x.iter().product(), 99 + c as u64)).unwrap();
        let tract_plan = model.clone().into_optimized().unwrap();
        assert!(
            tract_plan
                .nodes()
                .iter()
                .any(|n| n.op.name() == "DepthWiseConv"),
            "case {c}: tract did not plan a DepthWiseConv"
        );
        let case = format!("case {c}: {x:?}, kernel {k:?}, stride {s:?}, pad {p:?}");
        fused_is_tracts_bit_for_bit::<NexoDepthwise>(model, &input, fused_depthwise, c, &case);
    }
}

#[test]
fn depthwise_pass_takes_the_heads_two_and_leaves_grouped_convolutions() {
    if cfg!(target_arch = "aarch64") {
        let (_, mut net) = common::decluttered(&EMBEDDED_F32, 6);
        assert_eq!(fused_depthwise(&mut net).unwrap(), 0, "off on aarch64");
        return;
    }
    let (_, mut net) = common::decluttered(&EMBEDDED_F32, 6);
    assert_eq!(fused_depthwise(&mut net).unwrap(), 2);
    let names: Vec<&str> = net
        .nodes()
        .iter()
        .filter(|n| n.op_is::<NexoDepthwise>())
        .map(|n| n.name.as_str())
        .collect();
    assert_eq!(
        names,
        [
            "/head/conv8/dw/Conv.nexo_depthwise",
            "/head/conv4/dw/Conv.nexo_depthwise"
        ]
    );
    // Two groups of two channels: grouped, not depthwise (and not a plain convolution).
    let w = Tensor::from_shape(&[4, 2, 3, 3], &values(72, 3)).unwrap();
    let m = conv::grouped_reference_subgraph([1, 4, 5, 5], &w, &[0.0; 4], [1, 1], [1, 1, 1, 1], 2)
        .unwrap();
    let mut m = m.into_decluttered().unwrap();
    assert_eq!(fused_depthwise(&mut m).unwrap(), 0);
    assert_eq!(fused_conv(&mut m).unwrap(), 0);
}

// ---------------------------------------------------------------------------------------
// NexoUpStage: a ×2 stage (transposed convolution, its skip 1×1 convolutions and ReLU, the
// 1×1 convolutions after it) a band of rows at a time.

/// The stage against its ops run one after the other, bit for bit: the head's last stage,
/// a stage whose rows do not fill the last band with two skips and an uneven kernel, and
/// one without skips; at one, two and three threads.
#[test]
fn up_stage_is_its_ops_run_one_after_the_other() {
    use nexo::kernels::deconv::DeconvStep;
    use nexo::kernels::pointwise::PointwiseWeights;
    use nexo::model::up_stage::NexoUpStage;
    use std::sync::Arc;
    // (x, outputs, kernel, skip input channels (each skip's own ReLU), ReLU after the
    // sum, the 1×1 chain's (outputs, ReLU)).
    type Case = (
        [usize; 4],
        usize,
        [usize; 2],
        Vec<(usize, bool)>,
        bool,
        Vec<(usize, bool)>,
    );
    let cases: Vec<Case> = vec![
        (
            [6, 32, 40, 72],
            16,
            [2, 2],
            vec![(16, false)],
            true,
            vec![(16, true), (8, false)],
        ),
        (
            [2, 5, 7, 3],
            3,
            [3, 2],
            vec![(4, true), (2, false)],
            true,
            vec![(5, false)],
        ),
        (
            [1, 8, 5, 9],
            6,
            [2, 2],
            vec![],
            false,
            vec![(4, true), (3, true), (2, false)],
        ),
        // The head's middle stage: two skips, no 1×1 after.
        (
            [6, 48, 20, 36],
            32,
            [2, 2],
            vec![(32, false), (2, false)],
            true,
            vec![],
        ),
    ];
    for (c, (x, o, k, skips, relu, after)) in cases.into_iter().enumerate() {
        let seed = 500 + 40 * c as u64;
        let weights = |outs: usize, ins: usize, relu: bool, s: u64| {
            let w = PointwiseWeights::new(
                &values(outs * ins, s),
                outs,
                ins,
                Some(&values(outs, s + 1)),
            )
            .unwrap();
            Arc::new(if relu { w.with_relu() } else { w })
        };
        let out_shape = [x[0], o, x[2] * k[0], x[3] * k[1]];
        let mut steps: TVec<DeconvStep> = (0..skips.len()).map(DeconvStep::Add).collect();
        if relu {
            steps.push(DeconvStep::Relu);
        }
        let deconv = NexoDeconv {
            input_shape: x,
            kernel: k,
            outputs: o,
            weights: weights(o * k[0] * k[1], x[1], false, seed),
            bias: Arc::new(values(o, seed + 2)),
            steps,
        };
        let skip_ops: TVec<NexoPointwiseConv> = skips
            .iter()
            .enumerate()
            .map(|(j, &(cj, r))| NexoPointwiseConv {
                input_shape: tvec![out_shape[0], cj, out_shape[2], out_shape[3]],
                weights: weights(o, cj, r, seed + 10 + j as u64 * 3),
            })
            .collect();
        let mut ins = o;
        let chain: TVec<Arc<PointwiseWeights>> = after
            .iter()
            .enumerate()
            .map(|(j, &(n, r))| {
                let w = weights(n, ins, r, seed + 20 + j as u64 * 3);
                ins = n;
                w
            })
            .collect();
        let mut inputs: TVec<TValue> =
            tvec![
                Tensor::from_shape(&x, &values(x.iter().product(), seed + 30))
                    .unwrap()
                    .into_tvalue()
            ];
        for (j, s) in skip_ops.iter().enumerate() {
            let n: usize = s.input_shape.iter().product();
            inputs.push(
                Tensor::from_shape(&s.input_shape, &values(n, seed + 31 + j as u64))
                    .unwrap()
                    .into_tvalue(),
            );
        }
        // The ops one after the other.
        let mut dinputs = tvec![inputs[0].clone()];
        for (j, s) in skip_ops.iter().enumerate() {
            dinputs.extend(s.run(&inputs[1 + j]).unwrap());
        }
        let mut cols = vec![vec![0f32; deconv.scratch_len()]];
        let mut y = deconv.run(&dinputs, &mut cols).unwrap().remove(0);
        let mut shape: TVec<usize> = out_shape.iter().copied().collect();
        for w in &chain {
            let p = NexoPointwiseConv {
                input_shape: shape.clone(),
                weights: w.clone(),
            };
            y = p.run(&y).unwrap().remove(0);
            shape[1] = w.outputs();
        }
        let want = common::f32s(&y);
        let stage = NexoUpStage {
            deconv,
            skips: skip_ops,
            after: chain,
        };
        let run = || {
            let threads = nexo::kernels::workers::current_threads();
            let mut slots: Vec<_> = (0..threads).map(|_| stage.scratch()).collect();
            common::f32s(&stage.run(&inputs, &mut slots).unwrap()[0])
        };
        let got = run();
        assert_eq!(stage.output_shape()[..], shape[..], "case {c}");
        assert!(
            got.len() == want.len()
                && got
                    .iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
            "case {c}: the stage is not its ops' bits"
        );
        same_bits_on_2_and_3_threads(&got, run, c);
    }
}
