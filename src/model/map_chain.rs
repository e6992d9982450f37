//! `NexoMapChain`: a chain of tract's element-wise nodes over one tensor as one op, split
//! by the tensor's leading axis (the cameras) over the worker pool
//! ([`crate::kernels::map_chain`]). The network's output stage is such a chain:
//! `exp(min(max(head + prior + log 10, lo), hi))` for the depth and
//! `exp(min(max(c, lo), hi)) + 1` for the confidence, over `[V, 1, 160, 288]` each — about
//! 0.35 ms of a Zen 5 frame that tract runs on one thread, whatever the thread count.
//!
//! [`fused_map_chains`] finds each chain of at least two such nodes (Add, Mul, Max, Min
//! with a constant scalar, Exp; the first may add a second tensor of the same shape) and
//! swaps the op in only after it has reproduced tract's *optimized* subgraph — what tract
//! would run — bit for bit on random values, so a chain whose roundings differ is left.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;
use tract_onnx::tract_core::ops::math::{Add, Exp, Max, Min, Mul};

use crate::kernels::cpu::KernelPath;
use crate::kernels::map_chain::{map_chain, MapStep};
use crate::kernels::workers::par_chunks_try_mut;

/// Tensors smaller than this stay with tract: the pool's start costs more than it saves.
const MIN_ELEMENTS: usize = 16_384;

/// `x` (and `r` for [`MapStep::AddInput`]) of `shape` → `shape`.
#[derive(Debug, Clone, PartialEq)]
pub struct NexoMapChain {
    pub shape: TVec<usize>,
    pub steps: TVec<MapStep>,
}

// The steps' constants are finite (checked by the pass), so equality is an equivalence.
impl Eq for NexoMapChain {}

impl NexoMapChain {
    fn inputs(&self) -> usize {
        1 + self.steps.contains(&MapStep::AddInput) as usize
    }

    /// Runs the op, one task per slice of the leading axis on the current worker pool (no
    /// allocation besides the output tensor).
    pub fn run(&self, inputs: &[TValue]) -> TractResult<TVec<TValue>> {
        ensure!(
            inputs.len() == self.inputs(),
            "NexoMapChain: {} inputs, expected {}",
            inputs.len(),
            self.inputs()
        );
        for t in inputs {
            ensure!(
                t.datum_type() == f32::datum_type() && t.shape() == &self.shape[..],
                "NexoMapChain: input {:?} {:?}, expected f32 {:?}",
                t.datum_type(),
                t.shape(),
                self.shape
            );
        }
        let x = inputs[0].try_as_plain_ram()?;
        let x = x.as_slice::<f32>()?;
        let r = inputs.get(1).map(|r| r.try_as_plain_ram()).transpose()?;
        let r = r.as_ref().map(|r| r.as_slice::<f32>()).transpose()?;
        let slice = self.shape[1..].iter().product::<usize>().max(1);
        let mut output = crate::kernels::output_for_overwrite(&self.shape)?;
        {
            let mut plain = output.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            let path = KernelPath::detect();
            let all = par_chunks_try_mut(out, slice, &|i, ys| {
                let at = i * slice..i * slice + ys.len();
                map_chain(&self.steps, &x[at.clone()], r.map(|r| &r[at]), ys, path)
            })
            .map_err(|e| format_err!("NexoMapChain: {e}"))?;
            ensure!(all, "NexoMapChain: a slice's buffers did not fit");
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl Op for NexoMapChain {
    fn name(&self) -> StaticName {
        "NexoMapChain".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("{:?} over {:?}", self.steps, self.shape)])
    }

    op_as_typed_op!();
}

impl TypedOp for NexoMapChain {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == self.inputs(), "{} inputs", inputs.len());
        for fact in inputs {
            ensure!(fact.datum_type == f32::datum_type(), "not f32: {fact:?}");
            ensure!(
                fact.shape.as_concrete() == Some(&self.shape[..]),
                "shape {:?}, expected {:?}",
                fact.shape,
                self.shape
            );
        }
        Ok(tvec!(f32::fact(&*self.shape)))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let n = self.steps.len() * self.shape.iter().product::<usize>();
        Ok(tvec!((Cost::FMA(f32::datum_type()), n.into())))
    }

    as_op!();
}

impl EvalOp for NexoMapChain {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        self.run(&inputs)
    }
}

/// A constant outlet's single finite f32 value.
fn scalar(model: &TypedModel, o: OutletId) -> Option<f32> {
    super::passes::scalar(model, o).filter(|v| v.is_finite())
}

/// The step node `id` is, over an input `x` of concrete `shape` (the outlet it reads, the
/// step, and the second tensor for an Add of two same-shape tensors).
fn step_of(
    model: &TypedModel,
    id: usize,
    shape: &[usize],
) -> Option<(OutletId, MapStep, Option<OutletId>)> {
    let node = model.node(id);
    let out = super::passes::concrete(model, OutletId::new(id, 0)).ok()??;
    if out[..] != *shape {
        return None;
    }
    if let Some(ew) = node.op_as::<ElementWiseOp>() {
        return (ew.0.is::<Exp>() && ew.1.is_none() && node.inputs.len() == 1)
            .then(|| (node.inputs[0], MapStep::Exp, None));
    }
    let bin = node.op_as::<TypedBinOp>()?;
    if bin.1.is_some() || node.inputs.len() != 2 {
        return None;
    }
    let [a, b] = [node.inputs[0], node.inputs[1]];
    let make = |c: f32| -> Option<MapStep> {
        Some(if bin.0.is::<Add>() {
            MapStep::Add(c)
        } else if bin.0.is::<Mul>() {
            MapStep::Mul(c)
        } else if bin.0.is::<Max>() {
            MapStep::Max(c)
        } else if bin.0.is::<Min>() {
            MapStep::Min(c)
        } else {
            return None;
        })
    };
    // Each of these is commutative bit for bit, so the constant may be on either side.
    match (scalar(model, a), scalar(model, b)) {
        (None, Some(c)) => Some((a, make(c)?, None)),
        (Some(c), None) => Some((b, make(c)?, None)),
        (None, None) if bin.0.is::<Add>() => {
            let same = |o| super::passes::concrete(model, o).ok().flatten();
            (same(a).as_deref() == Some(shape) && same(b).as_deref() == Some(shape)).then_some((
                a,
                MapStep::AddInput,
                Some(b),
            ))
        }
        _ => None,
    }
}

/// A chain found: its input(s), the node ids in order, the steps.
struct Found {
    x: OutletId,
    r: Option<OutletId>,
    nodes: Vec<usize>,
    steps: TVec<MapStep>,
}

/// The longest chain starting at node `id`: its own step, then sole consumers that are
/// steps over its output (an `AddInput` only first).
fn match_chain(model: &TypedModel, id: usize) -> Option<Found> {
    let shape = super::passes::concrete(model, OutletId::new(id, 0)).ok()??;
    if shape.is_empty() || shape.iter().product::<usize>() < MIN_ELEMENTS {
        return None;
    }
    let (x, first, r) = step_of(model, id, &shape)?;
    let mut found = Found {
        x,
        r,
        nodes: vec![id],
        steps: tvec![first],
    };
    let mut out = OutletId::new(id, 0);
    while let Some(inlet) = super::passes::sole_consumer(model, out) {
        match step_of(model, inlet.node, &shape) {
            Some((from, step, None)) if from == out => {
                found.steps.push(step);
                found.nodes.push(inlet.node);
                out = OutletId::new(inlet.node, 0);
            }
            _ => break,
        }
    }
    (found.nodes.len() >= 2).then_some(found)
}

/// Replaces, in a **decluttered** network, each chain of two or more element-wise nodes
/// over a tensor of at least [`MIN_ELEMENTS`] by [`NexoMapChain`], where the op gives the
/// optimized chain's bits on random values. Returns the number replaced and the number
/// found but left because their bits differed.
pub fn fused_map_chains(model: &mut TypedModel) -> TractResult<(usize, usize)> {
    crate::kernels::map_chain::prepare().map_err(|e| format_err!("{e}"))?;
    let (mut fused, mut left) = (0, 0);
    let mut taken = std::collections::HashSet::new();
    for id in model.eval_order()? {
        if taken.contains(&id) {
            continue;
        }
        let Some(found) = match_chain(model, id) else {
            continue;
        };
        taken.extend(found.nodes.iter().copied());
        let last = *found.nodes.last().unwrap_or(&id);
        let shape = super::passes::concrete(model, OutletId::new(last, 0))?
            .ok_or_else(|| format_err!("a chain without a concrete shape"))?;
        let op = NexoMapChain {
            shape,
            steps: found.steps.clone(),
        };
        if !same_bits_as_tract(model, &found, &op)? {
            left += 1;
            continue;
        }
        let name = format!("{}.nexo_map_chain", model.node(last).name);
        let mut patch = TypedModelPatch::default();
        let mut taps = tvec![patch.tap_model(model, found.x)?];
        if let Some(r) = found.r {
            taps.push(patch.tap_model(model, r)?);
        }
        let out = patch.wire_node(name, op, &taps)?;
        patch.shunt_outside(model, OutletId::new(last, 0), out[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok((fused, left))
}

/// Whether the op gives the chain bit for bit against tract's optimized plan of it, on
/// random values over the range the steps' constants span (and zeros, and the edges).
fn same_bits_as_tract(model: &TypedModel, found: &Found, op: &NexoMapChain) -> TractResult<bool> {
    let mut sub = TypedModel::default();
    let fact = f32::fact(&*op.shape);
    let x = sub.add_source("x", fact.clone())?;
    let mut sources = vec![x];
    let r = match found.r {
        Some(_) => {
            let r = sub.add_source("r", fact.clone())?;
            sources.push(r);
            Some(r)
        }
        None => None,
    };
    let mut y = x;
    for (k, (&id, step)) in found.nodes.iter().zip(&found.steps).enumerate() {
        let node = model.node(id);
        // The node's own op, with its constant where the graph has it.
        let mut inputs = tvec!();
        for &i in &node.inputs {
            let konst = model.outlet_fact(i)?.konst.clone();
            inputs.push(match (konst, step) {
                (Some(c), _) => sub.add_const(format!("c{k}.{}", inputs.len()), c)?,
                (None, MapStep::AddInput) if i == found.x => y,
                (None, MapStep::AddInput) => r.ok_or_else(|| format_err!("no second input"))?,
                (None, _) => y,
            });
        }
        y = sub.wire_node(format!("n{k}"), node.op.clone(), &inputs)?[0];
    }
    sub.inputs = sources;
    sub.outputs = vec![y];
    let plan = SimplePlan::new(sub.into_optimized()?)?;
    let n: usize = op.shape.iter().product();
    let mut rng = crate::rng::Rng::new(0x3A9C);
    let spread = op
        .steps
        .iter()
        .filter_map(|s| match *s {
            MapStep::Add(c) | MapStep::Max(c) | MapStep::Min(c) => Some(c.abs()),
            _ => None,
        })
        .fold(12f32, f32::max);
    let mut values = || -> Vec<f32> {
        (0..n)
            .map(|i| match i % 7 {
                0 => 0.0,
                1 => spread,
                2 => -spread,
                _ => rng.range(-2.0 * spread as f64, 2.0 * spread as f64) as f32,
            })
            .collect()
    };
    let mut inputs: TVec<TValue> = tvec![Tensor::from_shape(&op.shape, &values())?.into_tvalue()];
    if found.r.is_some() {
        inputs.push(Tensor::from_shape(&op.shape, &values())?.into_tvalue());
    }
    let want = plan.run(inputs.clone())?;
    let got = op.run(&inputs)?;
    let (want, got) = (want[0].try_as_plain_ram()?, got[0].try_as_plain_ram()?);
    let (want, got) = (want.as_slice::<f32>()?, got.as_slice::<f32>()?);
    Ok(want.len() == got.len()
        && want
            .iter()
            .zip(got)
            .all(|(w, g)| w.to_bits() == g.to_bits()))
}
