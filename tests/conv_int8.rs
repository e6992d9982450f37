//! The integer convolutions of the int8 network: both stems (`NexoConvInt8`) and the patch
//! embedding (`NexoPatchEmbed` with int8 weights) on integer kernels where the CPU has them
//! (the f32 convolutions on the same weights elsewhere), and the network's output bitwise
//! tract's own graph for them (`QuantizeLinear → ConvInteger → Cast → Mul → Add`), at one
//! and at two threads.

mod common;

use common::EMBEDDED_INT8;
use nexo::kernels::linear_int8::Int8Path;
use nexo::model::conv_int8::{fused_conv_int8, int8_convs};
use nexo::model::patch_embed::fused_patch_embed;
use nexo::model::{Network, PlanOptions};
use tract_onnx::prelude::*;

#[test]
fn the_int8_network_takes_both_stems() {
    if EMBEDDED_INT8.is_empty() {
        return;
    }
    let (_, mut net) = common::decluttered(&EMBEDDED_INT8, 2);
    // The patch embedding first, as the load does: its quantized convolution is the third.
    assert_eq!(fused_patch_embed(&mut net).unwrap(), 1);
    let (fused, integer) = fused_conv_int8(&mut net).unwrap();
    assert_eq!(fused, 2, "quantized convolutions taken");
    let fast = Int8Path::detect().is_fast();
    assert_eq!(integer, if fast { 2 } else { 0 });
    assert_eq!(int8_convs(&net), if fast { 3 } else { 0 });
    let names: Vec<&str> = net
        .nodes()
        .iter()
        .filter(|n| n.name.contains(".nexo_conv"))
        .map(|n| n.name.as_str())
        .collect();
    let suffix = if fast { "nexo_conv_int8" } else { "nexo_conv" };
    assert_eq!(
        names,
        [format!("qc0_convi.{suffix}"), format!("qc1_convi.{suffix}")]
    );
}

#[test]
fn the_integer_stems_give_tracts_bits_at_any_thread_count() {
    if EMBEDDED_INT8.is_empty() || !Int8Path::detect().is_fast() {
        eprintln!("no embedded int8 model or no SIMD integer kernel here");
        return;
    }
    let net = Network::decode("nexo-small-int8.onnx", &EMBEDDED_INT8).unwrap();
    let inputs = common::network_inputs(&net);
    // Only the convolution passes differ between the runs; tract's products and attention
    // elsewhere (the f32 scores tract's graph computes).
    let options = |fused_conv: bool| PlanOptions {
        fused_conv,
        fused_linear: false,
        fused_attention: false,
        fused_prior: false,
        int8_scores: false,
        bf16_attention: Some(false),
    };
    let (p0, d0, c0) = common::run_planned(&net, 2, &options(false), &inputs, 1);
    let (p1, d1, c1) = common::run_planned(&net, 2, &options(true), &inputs, 1);
    let (p2, d2, c2) = common::run_planned(&net, 2, &options(true), &inputs, 2);
    assert_eq!(p0.int8_convs, 0);
    assert_eq!((p1.int8_convs, p2.int8_convs), (3, 3));
    assert!(d1 == d2 && c1 == c2, "two threads changed the output");
    let changed = d0.iter().zip(&d1).filter(|(a, b)| a != b).count();
    assert!(
        d0 == d1 && c0 == c1,
        "nexo's convolutions changed {changed} of {} depths against tract's graph",
        d0.len()
    );
}

/// The quantized convolutions' parameters: an activation scale that is zero, negative, NaN
/// or infinite, a rescale (`sx · sw`) that is not positive, a zero point that is not int8 /
/// uint8 — a contract error at load naming the tensor.
#[test]
fn bad_convolution_quantization_is_a_contract_error_naming_the_tensor() {
    use nexo::Error;
    if EMBEDDED_INT8.is_empty() {
        return;
    }
    let edit = |f: &dyn Fn(&mut tract_onnx::pb::GraphProto)| {
        let mut proto = tract_onnx::onnx()
            .proto_model_for_read(&mut &EMBEDDED_INT8[..])
            .unwrap();
        f(proto.graph.as_mut().unwrap());
        Network::from_proto("edited-int8.onnx", proto)
    };
    let set = |name: &'static str, values: Vec<f32>| {
        move |g: &mut tract_onnx::pb::GraphProto| {
            let t = g.initializer.iter_mut().find(|t| t.name == name).unwrap();
            t.float_data.clear();
            t.raw_data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        }
    };
    let expect = |r: Result<Network, Error>, name: &str| match r {
        Err(Error::Contract { what, .. }) => assert!(what.contains(name), "{name}: {what}"),
        other => panic!("{name}: {:?}", other.err()),
    };
    for v in [0.0f32, -0.01, f32::NAN, f32::INFINITY] {
        expect(edit(&set("qc1_sx", vec![v])), "qc1_sx");
        let mut scale = vec![1e-3f32; 32];
        scale[5] = v;
        expect(edit(&set("qc1_scale", scale)), "qc1_scale");
    }
    // The ConvInteger's weight zero point as an INT16 constant of its own.
    let wide = edit(&|g| {
        let mut t = g
            .initializer
            .iter()
            .find(|t| t.name == "q_zero_i8")
            .unwrap()
            .clone();
        t.name = "qc0_wzero".into();
        t.data_type = 5; // INT16
        t.raw_data = vec![0, 0];
        g.initializer.push(t);
        let conv = g.node.iter_mut().find(|n| n.name == "qc0_convi").unwrap();
        conv.input[3] = "qc0_wzero".into();
    });
    expect(wide, "qc0_wzero");
}
