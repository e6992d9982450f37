//! SMA's spatial bias as nexo's operator (`NexoAnchorBias`): both SMA blocks' chains of the
//! shipped network taken, and the network's output bitwise tract's own graph for them.

mod common;

use common::{EMBEDDED_F32, EMBEDDED_INT8};
use nexo::model::anchor_bias::{fused_anchor_bias, NexoAnchorBias};
use tract_onnx::prelude::*;

fn run(model: TypedModel, inputs: &TVec<TValue>) -> Vec<u32> {
    let plan = model.into_runnable().unwrap();
    let out = plan.run(inputs.clone()).unwrap();
    out.iter()
        .flat_map(|t| {
            t.try_as_plain_ram()
                .unwrap()
                .as_slice::<f32>()
                .unwrap()
                .iter()
                .map(|x| x.to_bits())
                .collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn both_sma_biases_are_taken_and_give_tracts_bits() {
    for bytes in [&*EMBEDDED_F32, &*EMBEDDED_INT8] {
        if bytes.is_empty() {
            continue;
        }
        let (net, model) = common::decluttered(bytes, 2);
        let inputs = common::network_inputs(&net);
        let mut fused = model.clone();
        assert_eq!(fused_anchor_bias(&mut fused).unwrap(), (2, 0));
        let ops = fused
            .nodes()
            .iter()
            .filter(|n| n.op_is::<NexoAnchorBias>())
            .count();
        assert_eq!(ops, 2);
        let (want, got) = (run(model, &inputs), run(fused, &inputs));
        let changed = want.iter().zip(&got).filter(|(a, b)| a != b).count();
        assert!(
            want == got,
            "the fused biases changed {changed} of {} outputs",
            want.len()
        );
    }
}
