//! `NexoLinearGroup`: the linear layers that read one layer-normed input, as one op that
//! normalizes each tile of rows once ([`crate::kernels::linear::linear_group`]).
//!
//! Why: the network's attention blocks compute q, k and v with one `[C, 3C]` MatMul, and
//! tract's declutter splits it over its three output slices (`…/qkv/Add.split-over-2.…`),
//! so [`super::linear::fused_layer_norm`] gives each of the three its own copy of the
//! block's layer norm. The norm then ran three times per row: `benches/linear.rs` read the
//! three 64-column layers at ~1.4× the one 192-column layer, all of the difference the
//! prologue. [`grouped_linear`] puts such siblings back together; each keeps its own
//! weights, steps and output, and the bits of running alone.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

use super::linear::NexoLinear;
use crate::kernels::linear::{linear_group, tile_height, Linear, Step};
use crate::kernels::workers::MAX_GROUP;

/// The layers, in the order of the op's outputs; all read input 0 with the same layer norm.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NexoLinearGroup {
    pub parts: TVec<NexoLinear>,
}

impl NexoLinearGroup {
    /// Runs the op (no allocation besides the output tensors).
    pub fn run(&self, inputs: &[TValue]) -> TractResult<TVec<TValue>> {
        ensure!(
            inputs.len() == 1,
            "NexoLinearGroup: {} inputs, expected 1",
            inputs.len()
        );
        let first = &self.parts[0];
        let x = &inputs[0];
        ensure!(
            x.datum_type() == f32::datum_type() && x.shape() == &first.input_shape[..],
            "NexoLinearGroup: input {:?} {:?}, expected f32 {:?}",
            x.datum_type(),
            x.shape(),
            first.input_shape
        );
        let x = x.try_as_plain_ram()?.as_slice::<f32>()?;
        let mut outputs: TVec<Tensor> = tvec![];
        for p in &self.parts {
            outputs.push(crate::kernels::output_for_overwrite(&p.output_shape)?);
        }
        {
            let mut views: TVec<_> = tvec![];
            for o in outputs.iter_mut() {
                views.push(o.try_as_plain_ram_mut()?);
            }
            let mut outs: TVec<&mut [f32]> = tvec![];
            for v in views.iter_mut() {
                outs.push(v.as_slice_mut::<f32>()?);
            }
            let layers: TVec<Linear<'_>> = self
                .parts
                .iter()
                .map(|p| Linear {
                    weights: &p.weights,
                    norm: p.norm.as_ref(),
                    steps: &p.steps,
                })
                .collect();
            linear_group(&layers, x, first.rows, &mut outs)
                .map_err(|e| format_err!("NexoLinearGroup: {e}"))?;
        }
        Ok(outputs.into_iter().map(|t| t.into_tvalue()).collect())
    }
}

impl Op for NexoLinearGroup {
    fn name(&self) -> StaticName {
        "NexoLinearGroup".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let mut lines = vec![];
        for p in &self.parts {
            lines.extend(p.info()?);
        }
        Ok(lines)
    }

    op_as_typed_op!();
}

impl TypedOp for NexoLinearGroup {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let mut facts = tvec![];
        for p in &self.parts {
            facts.push(p.output_facts(inputs)?.remove(0));
        }
        Ok(facts)
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let mut fma = 0usize;
        for p in &self.parts {
            fma += p.rows * p.weights.k() * p.weights.n();
        }
        Ok(tvec!((Cost::FMA(f32::datum_type()), fma.into())))
    }

    as_op!();
}

impl EvalOp for NexoLinearGroup {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        self.run(&inputs)
    }
}

/// Whether two layers may share a prologue: the same input (shape and rows, so the same K)
/// and layer norm, tiles of one height on this CPU, no residual input. The tile height,
/// not the weight kind, is what `linear_group` needs: 8-bit int8 weights holding −128 take
/// another tile on AVX2 than their siblings, and such a group would fail at run time.
fn compatible(a: &NexoLinear, b: &NexoLinear) -> bool {
    a.input_shape == b.input_shape
        && a.rows == b.rows
        && a.norm == b.norm
        && tile_height(&a.weights) == tile_height(&b.weights)
        && !b.steps.contains(&Step::Residual)
}

/// Replaces the [`NexoLinear`] nodes that read the same wire with the same layer norm (and
/// no residual input, tiles of one height) by one [`NexoLinearGroup`] per wire, up to `MAX_GROUP` (4) layers each
/// (in the order of the wire's consumers). Returns the number of layers grouped.
pub fn grouped_linear(model: &mut TypedModel) -> TractResult<usize> {
    let mut grouped = 0;
    // The members of the groups made so far: the patch leaves them in the graph, unwired.
    let mut done: Vec<usize> = vec![];
    for id in model.eval_order()? {
        if done.contains(&id) {
            continue;
        }
        let node = model.node(id);
        let Some(lead) = node.op_as::<NexoLinear>() else {
            continue;
        };
        if lead.norm.is_none() || lead.steps.contains(&Step::Residual) {
            continue;
        }
        let x = node.inputs[0];
        let mut members: TVec<usize> = tvec![];
        for s in model.outlet_successors(x) {
            let n = model.node(s.node);
            if s.slot == 0
                && members.len() < MAX_GROUP
                && !members.contains(&s.node)
                && !done.contains(&s.node)
                && n.op_as::<NexoLinear>().is_some_and(|o| compatible(lead, o))
            {
                members.push(s.node);
            }
        }
        // The first member the order meets makes the group (it is one of the wire's
        // consumers, so among the members unless MAX_GROUP came first).
        if members.len() < 2 || !members.contains(&id) {
            continue;
        }
        let parts: TVec<NexoLinear> = members
            .iter()
            .map(|&m| model.node(m).op_as::<NexoLinear>().cloned())
            .collect::<Option<_>>()
            .context("a group member is not a NexoLinear")?;
        let name = format!("{}.nexo_group", model.node(members[0]).name);
        let mut patch = TypedModelPatch::default();
        let input = patch.tap_model(model, x)?;
        let wired = patch.wire_node(name, NexoLinearGroup { parts }, &[input])?;
        for (i, &m) in members.iter().enumerate() {
            patch.shunt_outside(model, OutletId::new(m, 0), wired[i])?;
        }
        patch.apply(model)?;
        grouped += members.len();
        done.extend(&members);
    }
    Ok(grouped)
}

/// The layers of `model`'s groups, for the counts the plan reports.
pub fn group_parts(model: &TypedModel) -> impl Iterator<Item = &NexoLinear> {
    model
        .nodes()
        .iter()
        .filter_map(|n| n.op_as::<NexoLinearGroup>())
        .flat_map(|g| g.parts.iter())
}
