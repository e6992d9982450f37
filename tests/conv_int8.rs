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
    convolutions_keep_tracts_bits(&net, 3);
}

/// Only the convolution passes differ between the runs (tract's products and attention
/// elsewhere, the f32 scores tract's graph computes): with them, `int8_convs` integer
/// convolutions, the same output at one and at two threads, and tract's bits. Returns the
/// depth bits with them.
fn convolutions_keep_tracts_bits(net: &Network, int8_convs: usize) -> Vec<u32> {
    let inputs = common::network_inputs(net);
    let options = |fused_conv: bool| PlanOptions {
        fused_conv,
        fused_linear: false,
        fused_attention: false,
        fused_prior: false,
        int8_scores: false,
        bf16_attention: Some(false),
    };
    let (p0, d0, c0) = common::run_planned(net, 2, &options(false), &inputs, 1);
    let (p1, d1, c1) = common::run_planned(net, 2, &options(true), &inputs, 1);
    let (p2, d2, c2) = common::run_planned(net, 2, &options(true), &inputs, 2);
    assert_eq!(p0.int8_convs, 0);
    assert_eq!((p1.int8_convs, p2.int8_convs), (int8_convs, int8_convs));
    assert!(d1 == d2 && c1 == c2, "two threads changed the output");
    let changed = d0.iter().zip(&d1).filter(|(a, b)| a != b).count();
    assert!(
        d0 == d1 && c0 == c1,
        "nexo's convolutions changed {changed} of {} depths against tract's graph",
        d0.len()
    );
    d1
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

/// The embedded int8 network with the named f32 1×1 convolutions of the head rewritten as
/// `python/quantize.py --convs` writes them (`QuantizeLinear → ConvInteger → Cast → Mul →
/// Add`, 7-bit weights per output channel, the activation scale `sx`).
fn with_quantized_pointwise(names: &[&str], sx: f32) -> Network {
    use tract_onnx::pb::{tensor_proto::DataType, AttributeProto, NodeProto, TensorProto};
    let mut proto = tract_onnx::onnx()
        .proto_model_for_read(&mut &EMBEDDED_INT8[..])
        .unwrap();
    let g = proto.graph.as_mut().unwrap();
    let floats = |g: &tract_onnx::pb::GraphProto, name: &str| -> (Vec<i64>, Vec<f32>) {
        let t = g.initializer.iter().find(|t| t.name == name).unwrap();
        let v = if t.raw_data.is_empty() {
            t.float_data.clone()
        } else {
            t.raw_data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                .collect()
        };
        (t.dims.clone(), v)
    };
    let tensor = |name: String, dims: Vec<i64>, dt: DataType, raw: Vec<u8>| TensorProto {
        name,
        dims,
        data_type: dt as i32,
        raw_data: raw,
        ..Default::default()
    };
    let node = |op: &str, name: String, input: Vec<String>, output: String| NodeProto {
        op_type: op.into(),
        name,
        input,
        output: vec![output],
        ..Default::default()
    };
    for (k, conv_name) in names.iter().enumerate() {
        let at = g.node.iter().position(|n| n.name == *conv_name).unwrap();
        let conv = g.node[at].clone();
        let (dims, w) = floats(g, &conv.input[1]);
        let (_, b) = floats(g, &conv.input[2]);
        let (o, i) = (dims[0] as usize, dims[1] as usize);
        assert_eq!(dims[2..], [1, 1], "{conv_name}: not 1×1");
        let p = format!("qp{k}");
        let mut wq = vec![0u8; o * i];
        let mut scale = vec![0f32; o];
        for oc in 0..o {
            let row = &w[oc * i..(oc + 1) * i];
            let sw = row.iter().fold(1e-12f32, |m, v| m.max(v.abs())) / 63.0;
            for (q, v) in wq[oc * i..].iter_mut().zip(row) {
                *q = (v / sw).round().clamp(-63.0, 63.0) as i8 as u8;
            }
            scale[oc] = sx * sw;
        }
        let le = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let per_channel = vec![1, o as i64, 1, 1];
        g.initializer.extend([
            tensor(format!("{p}_sx"), vec![], DataType::Float, le(&[sx])),
            tensor(format!("{p}_wq"), dims.clone(), DataType::Int8, wq),
            tensor(
                format!("{p}_scale"),
                per_channel.clone(),
                DataType::Float,
                le(&scale),
            ),
            tensor(format!("{p}_bias"), per_channel, DataType::Float, le(&b)),
        ]);
        let s = |x: &str| format!("{p}_{x}");
        let mut convi = node(
            "ConvInteger",
            s("convi"),
            vec![s("xq"), s("wq"), "q_zero_i8".into(), "q_zero_i8".into()],
            s("y32"),
        );
        convi.attribute = conv
            .attribute
            .iter()
            .filter(|a| a.name != "group")
            .cloned()
            .collect();
        let mut cast = node("Cast", s("cast"), vec![s("y32")], s("yf"));
        cast.attribute = vec![AttributeProto {
            name: "to".into(),
            r#type: 2, // INT
            i: DataType::Float as i64,
            ..Default::default()
        }];
        let nodes = [
            node(
                "QuantizeLinear",
                s("quant"),
                vec![conv.input[0].clone(), s("sx"), "q_zero_i8".into()],
                s("xq"),
            ),
            convi,
            cast,
            node("Mul", s("rescale"), vec![s("yf"), s("scale")], s("ys")),
            node(
                "Add",
                s("bias_add"),
                vec![s("ys"), s("bias")],
                conv.output[0].clone(),
            ),
        ];
        g.node.splice(at..at + 1, nodes);
    }
    Network::from_proto("pointwise-int8.onnx", proto).unwrap()
}

/// A quantized 1×1 convolution (tract declutters it into an integer EinSum) is taken by
/// `NexoConvInt8` as well, packed from its image in place, and gives tract's bits at one
/// and at two threads. The head's are not quantized in the shipped file: with f32 maps
/// between the ops they do not pay (docs/performance.md, lever 3f); a file that quantizes
/// them must not fall back on tract's integer path, which is several times slower.
#[test]
fn quantized_pointwise_convolutions_give_tracts_bits_at_any_thread_count() {
    if EMBEDDED_INT8.is_empty() || !Int8Path::detect().is_fast() {
        eprintln!("no embedded int8 model or no SIMD integer kernel here");
        return;
    }
    // skip2 reads stem1's map (16 channels, 80 × 144), conv2 the ReLU after the last
    // deconvolution; a small scale saturates some activations.
    let net = with_quantized_pointwise(&["/head/skip2/Conv", "/head/conv2/Conv"], 0.02);
    let quantized = convolutions_keep_tracts_bits(&net, 5);
    // And the 1×1s are not what tract's graph computes without them: the depth moves.
    let shipped = Network::decode("nexo-small-int8.onnx", &EMBEDDED_INT8).unwrap();
    assert_ne!(
        convolutions_keep_tracts_bits(&shipped, 3),
        quantized,
        "the quantized 1×1s changed nothing"
    );
}
