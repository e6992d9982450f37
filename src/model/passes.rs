//! Graph passes nexo applies to tract's optimized model at load time. The ONNX file stays
//! standard (onnxruntime runs the same file); only tract's plan changes.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::change_axes::AxisOp;
use tract_onnx::tract_core::ops::nn::Softmax;

/// tract's Softmax has a vectorized fast path only when the reduced axis is the trailing
/// axis of a contiguous tensor; any other axis falls to a per-row ndarray loop that was
/// 50–100× slower here (SMA's softmax over the anchors axis, [V, h, A, N] reduced over A:
/// ~350 ms per node of a ~110 ms network). This pass rewrites such a Softmax as
/// `Move(axis → last) → Softmax(last) → Move(last → axis)`: two copies of the tensor, and
/// the fast kernel. Returns the number of nodes rewritten.
pub fn trailing_softmax(model: &mut TypedModel) -> TractResult<usize> {
    let mut rewritten = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some(sm) = node.op_as::<Softmax>() else {
            continue;
        };
        let rank = model.outlet_fact(node.inputs[0])?.rank();
        if sm.axes.len() != 1 || sm.axes[0] + 1 == rank {
            continue;
        }
        let axis = sm.axes[0];
        let last = rank - 1;
        let op = Softmax {
            axes: tvec![last],
            ..sm.clone()
        };
        let name = node.name.clone();
        let mut patch = TypedModelPatch::default();
        let x = patch.tap_model(model, node.inputs[0])?;
        let moved = patch.wire_node(
            format!("{name}.nexo_to_last"),
            AxisOp::Move(axis, last),
            &[x],
        )?;
        let soft = patch.wire_node(format!("{name}.nexo_trailing"), op, &moved)?;
        let back = patch.wire_node(format!("{name}.nexo_back"), AxisOp::Move(last, axis), &soft)?;
        patch.shunt_outside(model, OutletId::new(id, 0), back[0])?;
        patch.apply(model)?;
        rewritten += 1;
    }
    Ok(rewritten)
}
