//! `NexoDepthToSpace`: the depth head's last pixel shuffle (ONNX `DepthToSpace`, CRD, blocks
//! of 2) as one tract op over [`crate::kernels::depth_to_space`]. tract expands it into a
//! reshape, two axis moves and a reshape; the moves are two passes over each output map
//! (`[V, 1, 160, 288]` twice: about 0.6 ms of a Zen 5 frame, on one thread). Here each
//! plane is one pass, the planes the tasks of the worker pool. A permutation: tract's bits.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

use crate::kernels::depth_to_space::depth_to_space_2x2;
use crate::kernels::workers::par_chunks_try_mut;

/// `[N, C, 2, 2, H, W]` → `[N, C, 2H, 2W]`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct NexoDepthToSpace {
    /// N, C, H, W of the input.
    pub shape: [usize; 4],
}

impl NexoDepthToSpace {
    fn input_shape(&self) -> [usize; 6] {
        let [n, c, h, w] = self.shape;
        [n, c, 2, 2, h, w]
    }

    pub fn output_shape(&self) -> [usize; 4] {
        let [n, c, h, w] = self.shape;
        [n, c, 2 * h, 2 * w]
    }

    /// Runs the op, one task per plane on the current worker pool (no allocation besides
    /// the output tensor).
    pub fn run(&self, input: &TValue) -> TractResult<TVec<TValue>> {
        ensure!(
            input.datum_type() == f32::datum_type() && input.shape() == self.input_shape(),
            "NexoDepthToSpace: input {:?} {:?}, expected f32 {:?}",
            input.datum_type(),
            input.shape(),
            self.input_shape()
        );
        let x = input.try_as_plain_ram()?.as_slice::<f32>()?;
        let [_, _, h, w] = self.shape;
        let plane = 4 * h * w;
        let mut output = crate::kernels::output_for_overwrite(&self.output_shape())?;
        {
            let mut plain = output.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            let all = par_chunks_try_mut(out, plane, &|i, ys| {
                depth_to_space_2x2(&x[i * plane..(i + 1) * plane], [h, w], ys)
            })
            .map_err(|e| format_err!("NexoDepthToSpace: {e}"))?;
            ensure!(all, "NexoDepthToSpace: a plane's buffers did not fit");
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl Op for NexoDepthToSpace {
    fn name(&self) -> StaticName {
        "NexoDepthToSpace".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{:?} → {:?}",
            self.input_shape(),
            self.output_shape()
        )])
    }

    op_as_typed_op!();
}

impl TypedOp for NexoDepthToSpace {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1, "{} inputs", inputs.len());
        let f = inputs[0];
        ensure!(
            f.datum_type == f32::datum_type()
                && f.shape.as_concrete() == Some(&self.input_shape()[..]),
            "input {f:?}, expected f32 {:?}",
            self.input_shape()
        );
        Ok(tvec!(f32::fact(self.output_shape())))
    }

    as_op!();
}

impl EvalOp for NexoDepthToSpace {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        ensure!(inputs.len() == 1, "{} inputs", inputs.len());
        self.run(&inputs[0])
    }
}

/// The node of `o`'s single consumer ([`super::passes::sole_consumer`]).
fn next(model: &TypedModel, o: OutletId) -> Option<&TypedNode> {
    super::passes::sole_consumer(model, o).map(|i| model.node(i.node))
}

fn dims(d: &[TDim]) -> Option<Vec<usize>> {
    d.iter().map(|x| x.to_usize().ok()).collect()
}

/// At a `Move(3, 5)` of an f32 `[N, C, 2, 2, H, W]`: `Move(2, 3)` then `Reshape(2, [H, 2,
/// W, 2] → [2H, 2W])`, each the sole consumer of the one before — tract's expansion of a
/// CRD DepthToSpace of blocks 2 after the channels' reshape. The op and the outlet it
/// replaces.
fn match_chain(model: &TypedModel, id: usize) -> Option<(NexoDepthToSpace, OutletId)> {
    let node = model.node(id);
    if node.op_as::<AxisOp>()? != &AxisOp::Move(3, 5) || node.inputs.len() != 1 {
        return None;
    }
    let fact = model.outlet_fact(node.inputs[0]).ok()?;
    let shape = fact.shape.as_concrete()?;
    let &[n, c, 2, 2, h, w] = shape else {
        return None;
    };
    if fact.datum_type != f32::datum_type() {
        return None;
    }
    let second = next(model, OutletId::new(id, 0))?;
    if second.op_as::<AxisOp>()? != &AxisOp::Move(2, 3) {
        return None;
    }
    let third = next(model, OutletId::new(second.id, 0))?;
    let AxisOp::Reshape(2, from, to) = third.op_as::<AxisOp>()? else {
        return None;
    };
    if dims(from)? != [h, 2, w, 2] || dims(to)? != [2 * h, 2 * w] {
        return None;
    }
    Some((
        NexoDepthToSpace {
            shape: [n, c, h, w],
        },
        OutletId::new(third.id, 0),
    ))
}

/// Replaces each such chain of a **decluttered** model by [`NexoDepthToSpace`]. Returns the
/// number replaced.
pub fn fused_depth_to_space(model: &mut TypedModel) -> TractResult<usize> {
    let mut fused = 0;
    for id in model.eval_order()? {
        let Some((op, end)) = match_chain(model, id) else {
            continue;
        };
        let node = model.node(id);
        let (name, input) = (format!("{}.nexo_depth_to_space", node.name), node.inputs[0]);
        let mut patch = TypedModelPatch::default();
        let x = patch.tap_model(model, input)?;
        let out = patch.wire_node(name, op, &[x])?;
        patch.shunt_outside(model, end, out[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok(fused)
}
