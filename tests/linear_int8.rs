//! The integer path of `NexoLinear`. The kernel on every path this CPU runs against an
//! exact reference (i64 sums, then tract's f32 rescale and bias) on odd shapes, with 8-bit
//! and with 7-bit weights (AVX2's two schemes), at the worst case of the AVX2 kernels' i16
//! pairs, with NaN and infinities in x and with −128 weights; the whole int8 network
//! bitwise equal with and without the op at one and two threads; refusals of scales that
//! are not finite and positive.

mod common;

use common::{EMBEDDED_F32, EMBEDDED_INT8};
use nexo::kernels::linear_int8::{self, paths, quantize, Int8Path, QuantWeights};
use nexo::model::Network;
use tract_onnx::prelude::*;

fn rng(seed: u64) -> impl FnMut() -> u64 {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        s
    }
}

/// The reference: q by the scalar formula, exact sums in i64, then `f32(acc) · s + b`.
fn reference(
    x: &[f32],
    w: &[i8],
    k: usize,
    n: usize,
    xs: f32,
    s: &[f32],
    b: Option<&[f32]>,
) -> Vec<f32> {
    let m = x.len() / k;
    let mut out = vec![0f32; m * n];
    for r in 0..m {
        for c in 0..n {
            let acc: i64 = (0..k)
                .map(|kk| quantize(x[r * k + kk], xs) as i64 * w[kk * n + c] as i64)
                .sum();
            let acc = i32::try_from(acc).unwrap();
            let y = acc as f32 * s[c];
            out[r * n + c] = match b {
                Some(b) => y + b[c],
                None => y,
            };
        }
    }
    out
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn check(m: usize, k: usize, n: usize, x: &[f32], w: &[i8], xs: f32, bias: bool) {
    let mut next = rng((m * 31 + k * 7 + n) as u64);
    let s: Vec<f32> = (0..n)
        .map(|_| 1e-4 * (1.0 + (next() % 1000) as f32 / 100.0))
        .collect();
    let b: Vec<f32> = (0..n)
        .map(|_| (next() % 2001) as f32 / 1000.0 - 1.0)
        .collect();
    let b = bias.then_some(&b[..]);
    let q = QuantWeights::new(k, n, |kk, nn| w[kk * n + nn], xs, &s, b).unwrap();
    let want = reference(x, w, k, n, xs, &s, b);
    for path in paths() {
        let mut out = vec![f32::NAN; m * n];
        linear_int8::product(&q, path, x, m, &mut out);
        assert_eq!(
            bits(&out),
            bits(&want),
            "{path:?} m {m} k {k} n {n} bias {bias}"
        );
    }
}

#[test]
fn every_path_equals_the_exact_reference_on_odd_shapes() {
    eprintln!(
        "int8 paths here: {:?} (detected {:?})",
        paths(),
        Int8Path::detect()
    );
    for &(m, k, n) in &[
        (1, 1, 1),
        (3, 3, 5),
        (5, 4, 16),
        (7, 67, 17),
        (13, 64, 33),
        (9, 129, 47),
        (24, 256, 64),
        (11, 96, 100),
    ] {
        let mut next = rng((m + k + n) as u64);
        let x: Vec<f32> = (0..m * k)
            .map(|_| (next() % 20001) as f32 / 1000.0 - 10.0)
            .collect();
        let w: Vec<i8> = (0..k * n)
            .map(|_| ((next() % 255) as i32 - 127) as i8)
            .collect();
        check(m, k, n, &x, &w, 12.7, true);
        check(m, k, n, &x, &w, 12.7, false);
        // 7-bit weights (|w| ≤ 63): AVX2 takes the activations as u8.
        let w: Vec<i8> = (0..k * n)
            .map(|_| ((next() % 127) as i32 - 63) as i8)
            .collect();
        check(m, k, n, &x, &w, 12.7, true);
        check(m, k, n, &x, &w, 12.7, false);
    }
}

/// Which AVX2 scheme a layer gets: u8 activations where every |w| ≤ 63, the sign trick
/// where some weight is wider, the portable kernel where one is −128; other paths as asked.
#[test]
fn avx2_scheme_follows_the_weights_width() {
    let layer = |top: i8| {
        QuantWeights::new(
            8,
            4,
            |k, n| if k + n == 3 { top } else { 1 },
            1.0,
            &[1.0; 4],
            None,
        )
        .unwrap()
    };
    assert_eq!(layer(63).path_for(Int8Path::Avx2), Int8Path::Avx2U8);
    assert_eq!(layer(-63).path_for(Int8Path::Avx2), Int8Path::Avx2U8);
    assert!(layer(-63).is_narrow());
    assert_eq!(layer(64).path_for(Int8Path::Avx2), Int8Path::Avx2);
    assert_eq!(layer(-64).path_for(Int8Path::Avx2U8), Int8Path::Avx2);
    assert!(!layer(-64).is_narrow());
    assert_eq!(layer(-128).path_for(Int8Path::Avx2), Int8Path::Portable);
    assert_eq!(
        layer(63).path_for(Int8Path::Avx512Vnni),
        Int8Path::Avx512Vnni
    );
    assert_eq!(layer(63).path_for(Int8Path::Portable), Int8Path::Portable);
}

/// Every x at −128 (and at +127) against weights all at ±127, at the longest rows: the
/// AVX2 kernel's i16 pairs at their largest (128·127·2 = 32512), the i32 sums at ±66 M.
#[test]
fn worst_case_magnitudes_are_exact() {
    let (m, k, n) = (9, 4096, 33);
    for (xv, wv) in [(-1e9f32, 127i8), (-1e9, -127), (1e9, 127), (1e9, -127)] {
        let x = vec![xv; m * k];
        let w = vec![wv; k * n];
        check(m, k, n, &x, &w, 1.0, true);
    }
    // Alternating signs in x and w.
    let x: Vec<f32> = (0..m * 64)
        .map(|i| if i % 2 == 0 { -200.0 } else { 200.0 })
        .collect();
    let w: Vec<i8> = (0..64 * n)
        .map(|i| if i % 3 == 0 { -127 } else { 127 })
        .collect();
    check(m, 64, n, &x, &w, 1.0, false);
    // 7-bit weights at ±63 against x at its bounds: the u8 scheme's pairs at their largest
    // (q + 128 = 255: 255·63·2 = 32130) and smallest (q + 128 = 0).
    for (xv, wv) in [(1e9f32, 63i8), (1e9, -63), (-1e9, 63), (-1e9, -63)] {
        let x = vec![xv; m * k];
        let w = vec![wv; k * n];
        check(m, k, n, &x, &w, 1.0, true);
    }
}

/// NaN quantizes to 0 and ±∞ to the bounds, as tract's QuantizeLinear does; the SIMD
/// quantization agrees with the scalar formula on every kind of value (ties included).
#[test]
fn special_values_and_ties_quantize_as_tract_does() {
    assert_eq!(quantize(f32::NAN, 1.0), 0);
    assert_eq!(quantize(f32::INFINITY, 1.0), 127);
    assert_eq!(quantize(f32::NEG_INFINITY, 1.0), -128);
    assert_eq!(quantize(2.5, 1.0), 2);
    assert_eq!(quantize(-2.5, 1.0), -2);
    assert_eq!(quantize(3.5, 1.0), 4);
    let (m, n) = (5, 18);
    let specials = [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        0.5,
        -0.5,
        1.5,
        -1.5,
        126.5,
        127.5,
        -127.5,
        -128.5,
        1e30,
        -1e30,
        0.0,
        -0.0,
        1e-40,
    ];
    // Rows of 19 (the quantization's 8-wide loop and its tail) and 67 (its 32-wide loop
    // too), against 8-bit and 7-bit weights.
    for k in [19, 67] {
        let x: Vec<f32> = (0..m * k).map(|i| specials[i % specials.len()]).collect();
        let w: Vec<i8> = (0..k * n).map(|i| ((i * 37) % 255) as i8).collect();
        check(m, k, n, &x, &w, 1.0, true);
        let w: Vec<i8> = (0..k * n).map(|i| ((i * 37) % 127) as i8 - 63).collect();
        check(m, k, n, &x, &w, 1.0, true);
    }
}

/// A layer with a −128 weight: the AVX2 kernel's sign trick does not hold for it, so it
/// runs the portable path there — still exact.
#[test]
fn minus_128_weights_stay_exact() {
    let (m, k, n) = (6, 40, 20);
    let mut next = rng(5);
    let x: Vec<f32> = (0..m * k)
        .map(|_| (next() % 2001) as f32 / 10.0 - 100.0)
        .collect();
    let w: Vec<i8> = (0..k * n)
        .map(|i| {
            if i % 5 == 0 {
                -128
            } else {
                (next() % 256) as u8 as i8
            }
        })
        .collect();
    check(m, k, n, &x, &w, 1.0, true);
    let q = QuantWeights::new(k, n, |kk, nn| w[kk * n + nn], 1.0, &vec![1.0; n], None).unwrap();
    assert_eq!(q.path_for(Int8Path::Avx2), Int8Path::Portable);
    assert_eq!(q.path_for(Int8Path::Avx512Vnni), Int8Path::Avx512Vnni);
}

#[test]
fn refuses_bad_scales_and_shapes() {
    let w = |_: usize, _: usize| 1i8;
    for xs in [0.0, -1.0, f32::NAN, f32::INFINITY] {
        assert!(
            QuantWeights::new(2, 2, w, xs, &[1.0, 1.0], None).is_err(),
            "x scale {xs}"
        );
    }
    assert!(QuantWeights::new(2, 2, w, 1.0, &[1.0, f32::NAN], None).is_err());
    assert!(QuantWeights::new(2, 2, w, 1.0, &[1.0], None).is_err());
    assert!(QuantWeights::new(2, 2, w, 1.0, &[1.0, 1.0], Some(&[0.0])).is_err());
    assert!(QuantWeights::new(0, 2, w, 1.0, &[1.0, 1.0], None).is_err());
    assert!(QuantWeights::new(4097, 2, w, 1.0, &[1.0, 1.0], None).is_err());
}

/// The shipped int8 network: every quantized product of `python/quantize.py` on the integer
/// kernels (or on the f32 kernels of the same weights where the CPU has no SIMD integer
/// path), bitwise the same output as tract's own graph with integer kernels, at one and two
/// threads.
#[test]
fn whole_int8_network_is_bitwise_tracts_and_thread_count_independent() {
    if EMBEDDED_INT8.is_empty() {
        eprintln!("no embedded int8 model in this build");
        return;
    }
    let net = Network::decode("nexo-small-int8.onnx", &EMBEDDED_INT8).unwrap();
    let inputs = common::network_inputs(&net);
    let run = |fused_linear: bool, threads: usize| {
        let (plan, d, c) = common::run_two_cameras(&net, &inputs, fused_linear, threads);
        assert_eq!(
            plan.grouped_linear,
            if fused_linear { 24 } else { 0 },
            "q, k, v grouped"
        );
        (plan.fused_linear, plan.int8_linears, d, c)
    };
    let (n0, i0, d0, c0) = run(false, 1);
    let (n1, i1, d1, c1) = run(true, 1);
    let (n2, i2, d2, c2) = run(true, 2);
    eprintln!(
        "fused {n1} linears, {i1} on the {:?} integer kernel",
        Int8Path::detect()
    );
    assert_eq!((n0, i0), (0, 0));
    assert_eq!((n1, i1), (n2, i2));
    // tract splits the fused q/k/v products (and two more) into one EinSum per output
    // slice: quantize.py's 44 quantized MatMuls are 62 products, every one of them taken
    // (on the f32 kernels of the same weights where the CPU has no SIMD integer path);
    // 16 of the f32 ones too (the head's 4 channels-first taps among them).
    assert_eq!(n1, 78, "linears taken");
    if Int8Path::detect().is_fast() {
        assert_eq!(i1, 62, "quantized linears on integer kernels");
        // quantize.py's default: every layer's weights fit 7 bits.
        let narrow = net.plan(2, None).unwrap().int8_narrow_linears;
        assert_eq!(narrow, 62, "quantized linears with 7-bit weights");
        assert!(
            d0 == d1 && c0 == c1,
            "the integer NexoLinear changed the int8 network's output"
        );
    } else {
        assert_eq!(i1, 0);
    }
    assert!(
        d1 == d2 && c1 == c2,
        "two threads changed the network's output"
    );
}

/// An int8 model whose quantization scale is zero, negative, NaN, infinite or missing, or
/// whose zero point is not int8/uint8: a contract error at load naming the tensor.
#[test]
fn bad_quantization_parameters_are_contract_errors_naming_the_tensor() {
    use nexo::Error;
    if EMBEDDED_INT8.is_empty() {
        return;
    }
    let parse = || {
        tract_onnx::onnx()
            .proto_model_for_read(&mut &EMBEDDED_INT8[..])
            .unwrap()
    };
    let edit = |f: &dyn Fn(&mut tract_onnx::pb::GraphProto)| {
        let mut proto = parse();
        f(proto.graph.as_mut().unwrap());
        Network::from_proto("edited-int8.onnx", proto)
    };
    assert!(edit(&|_| {}).is_ok(), "the unedited model loads");
    let set_scale = |v: f32| {
        move |g: &mut tract_onnx::pb::GraphProto| {
            let t = g
                .initializer
                .iter_mut()
                .find(|t| t.name == "q0_sx")
                .unwrap();
            t.float_data.clear();
            t.raw_data = v.to_le_bytes().to_vec();
        }
    };
    for v in [0.0f32, -0.01, f32::NAN, f32::INFINITY] {
        match edit(&set_scale(v)) {
            Err(Error::Contract { what, .. }) => {
                assert!(what.contains("q0_sx"), "scale {v}: {what}")
            }
            other => panic!("scale {v}: {:?}", other.err()),
        }
    }
    let missing = edit(&|g| g.initializer.retain(|t| t.name != "q0_sx"));
    assert!(
        matches!(&missing, Err(Error::Contract { what, .. }) if what.contains("q0_sx")),
        "{:?}",
        missing.err()
    );
    let wide_zero = edit(&|g| {
        let t = g
            .initializer
            .iter_mut()
            .find(|t| t.name == "q_zero_i8")
            .unwrap();
        t.data_type = 5; // INT16
        t.raw_data = vec![0, 0];
    });
    assert!(
        matches!(&wide_zero, Err(Error::Contract { what, .. }) if what.contains("q_zero_i8")),
        "{:?}",
        wide_zero.err()
    );
}

/// The largest relative change between two depth maps (as bits), over the finite,
/// positive depths of the first.
fn largest_relative_change(d0: &[u32], d1: &[u32]) -> f32 {
    let depth = |b: &[u32]| b.iter().map(|x| f32::from_bits(*x)).collect::<Vec<f32>>();
    let (a, b) = (depth(d0), depth(d1));
    a.iter()
        .zip(&b)
        .filter(|(x, _)| x.is_finite() && **x > 0.0)
        .map(|(x, y)| ((x - y) / x).abs())
        .fold(0f32, f32::max)
}

/// The int8 network with integer attention scores (`PlanOptions::int8_scores`, off by
/// default): every attention node takes them where the CPU has a SIMD kernel for them, the
/// output is the same bits at one and two threads, and the depth stays within the
/// quantization's reach of the same network with f32 scores.
#[test]
fn int8_attention_scores_are_thread_count_independent_and_close_to_f32_scores() {
    if EMBEDDED_INT8.is_empty() {
        eprintln!("no embedded int8 model in this build");
        return;
    }
    let net = Network::decode("nexo-small-int8.onnx", &EMBEDDED_INT8).unwrap();
    let inputs = common::network_inputs(&net);
    let run = |int8_scores: bool, threads: usize| {
        let options = nexo::model::PlanOptions {
            int8_scores,
            bf16_attention: Some(false),
            ..Default::default()
        };
        let (plan, d, c) = common::run_planned(&net, 2, &options, &inputs, threads);
        (plan.fused_attention, plan.int8_attention, d, c)
    };
    let (_, none, d0, _) = run(false, 1);
    let (fused, taken, d1, c1) = run(true, 1);
    let (_, _, d2, c2) = run(true, 2);
    assert_eq!(none, 0);
    if !nexo::kernels::attention::int8_scores_fast() {
        assert_eq!(taken, 0, "no SIMD integer scores here: the f32 ones stay");
        return;
    }
    assert!(fused > 0);
    assert_eq!(taken, fused, "attention nodes with integer scores");
    assert!(d1 == d2 && c1 == c2, "two threads changed the output");
    let rel = largest_relative_change(&d0, &d1);
    eprintln!("largest relative depth change from integer scores: {rel:e}");
    assert!(d0 != d1, "integer scores changed nothing: not taken?");
    assert!(rel < 0.05, "depth moved by {rel} relative");
}

/// bf16 attention products (`PlanOptions::bf16_attention`; by default on for an int8
/// network): every attention node takes them where the CPU has AVX-512 BF16 (and none
/// elsewhere), in place of integer scores; the output is the same bits at one and two
/// threads, and the depth stays within bf16's reach of the same network with f32 products.
/// An f32 network keeps f32 products unless asked.
#[test]
fn bf16_attention_is_the_int8_default_thread_count_independent_and_close_to_f32() {
    if EMBEDDED_INT8.is_empty() {
        eprintln!("no embedded int8 model in this build");
        return;
    }
    let net = Network::decode("nexo-small-int8.onnx", &EMBEDDED_INT8).unwrap();
    let inputs = common::network_inputs(&net);
    let run = |bf16_attention: Option<bool>, threads: usize| {
        let options = nexo::model::PlanOptions {
            int8_scores: true,
            bf16_attention,
            ..Default::default()
        };
        let (plan, d, c) = common::run_planned(&net, 2, &options, &inputs, threads);
        (
            plan.fused_attention,
            plan.bf16_attention,
            plan.int8_attention,
            d,
            c,
        )
    };
    let (_, off, int8, d0, _) = run(Some(false), 1);
    let (fused, taken, int8_beside, d1, c1) = run(None, 1);
    assert_eq!(off, 0);
    if !nexo::kernels::attention::bf16_fast() {
        assert_eq!(taken, 0, "no AVX-512 BF16 here: f32 products stay");
        assert_eq!(int8_beside, int8, "integer scores stay as they were");
        return;
    }
    let (_, _, _, d2, c2) = run(None, 2);
    assert!(fused > 0);
    assert_eq!(taken, fused, "attention nodes with bf16 products");
    assert_eq!(
        int8_beside, 0,
        "bf16 products take the place of integer scores"
    );
    assert!(d1 == d2 && c1 == c2, "two threads changed the output");
    let rel = largest_relative_change(&d0, &d1);
    eprintln!("largest relative depth change from bf16 products: {rel:e}");
    assert!(d0 != d1, "bf16 products changed nothing: not taken?");
    assert!(rel < 0.05, "depth moved by {rel} relative");
    // The f32 network: f32 products by default, bf16 when asked.
    let f32_net = Network::decode("nexo-small.onnx", &EMBEDDED_F32).unwrap();
    let f32_inputs = common::network_inputs(&f32_net);
    for (asked, want) in [(None, 0), (Some(true), fused)] {
        let options = nexo::model::PlanOptions {
            bf16_attention: asked,
            ..Default::default()
        };
        let (plan, _, _) = common::run_planned(&f32_net, 2, &options, &f32_inputs, 1);
        assert_eq!(
            plan.bf16_attention, want,
            "f32 network, bf16_attention {asked:?}"
        );
    }
}
