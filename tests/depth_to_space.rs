//! The depth head's pixel shuffles as nexo's operator (`NexoDepthToSpace`): both of the
//! shipped networks' taken, and the network's output bitwise tract's own graph for them.

mod common;

use common::{EMBEDDED_F32, EMBEDDED_INT8};
use nexo::model::depth_to_space::{fused_depth_to_space, NexoDepthToSpace};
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
fn the_heads_pixel_shuffles_are_taken_and_give_tracts_bits() {
    for bytes in [&*EMBEDDED_F32, &*EMBEDDED_INT8] {
        if bytes.is_empty() {
            continue;
        }
        let (net, model) = common::decluttered(bytes, 2);
        let inputs = common::network_inputs(&net);
        let mut fused = model.clone();
        // The depth and the confidence map: one shuffle each.
        assert_eq!(fused_depth_to_space(&mut fused).unwrap(), 2);
        let ops = fused
            .nodes()
            .iter()
            .filter(|n| n.op_is::<NexoDepthToSpace>())
            .count();
        assert_eq!(ops, 2);
        let (want, got) = (run(model, &inputs), run(fused, &inputs));
        let changed = want.iter().zip(&got).filter(|(a, b)| a != b).count();
        assert!(
            want == got,
            "the fused shuffles changed {changed} of {} outputs",
            want.len()
        );
    }
}
