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
