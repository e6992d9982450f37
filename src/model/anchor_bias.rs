//! `NexoAnchorBias`: SMA's spatial bias `m − ((cx − u)² + (cy − v)²) · s` between patch
//! centres and anchors as one tract op ([`crate::kernels::anchor_bias`]). The exported graph
//! builds it from the anchors' `u`, `v` (`[V, 1, A]`), their mask term `m` and constant
//! centres (`[1, N, 1]`) in seven element-wise nodes over `[V, N, A]`, tract's own, on one
//! thread (about 0.6 ms of a Zen 5 frame for the two SMA blocks).
//!
//! [`fused_anchor_bias`] finds each such chain and swaps the op in only after it has
//! reproduced tract's own subgraph **bit for bit** on random anchors and masks, so a model
//! whose bias differs is left as it is.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;
use tract_onnx::tract_core::ops::math::{Add, Mul, Square, Sub};

use crate::kernels::anchor_bias::anchor_bias;
use crate::kernels::cpu::KernelPath;
use crate::kernels::workers::par_chunks_try_mut;

/// `u`, `v`, `m` (`[V, 1, A]` each) → `[V, N, A]`.
#[derive(Debug, Clone, PartialEq)]
pub struct NexoAnchorBias {
    pub cameras: usize,
    pub anchors: usize,
    /// The patch centres (N each).
    pub cx: Arc<Vec<f32>>,
    pub cy: Arc<Vec<f32>>,
    /// `1/σ_l²` of the block.
    pub scale: f32,
}

// Centres and scale are finite model constants (checked by the pass), so equality is an
// equivalence.
impl Eq for NexoAnchorBias {}

impl NexoAnchorBias {
    fn centres(&self) -> usize {
        self.cx.len()
    }

    pub fn output_shape(&self) -> [usize; 3] {
        [self.cameras, self.centres(), self.anchors]
    }

    fn input_shape(&self) -> [usize; 3] {
        [self.cameras, 1, self.anchors]
    }

    /// Runs the op, one task per camera on the current worker pool (no allocation besides
    /// the output tensor).
    pub fn run(&self, inputs: &[TValue]) -> TractResult<TVec<TValue>> {
        ensure!(inputs.len() == 3, "{} inputs", inputs.len());
        for t in inputs {
            ensure!(
                t.datum_type() == f32::datum_type() && t.shape() == self.input_shape(),
                "NexoAnchorBias: input {:?} {:?}, expected f32 {:?}",
                t.datum_type(),
                t.shape(),
                self.input_shape()
            );
        }
        let [u, v, m] = [0, 1, 2].map(|i| inputs[i].try_as_plain_ram());
        let (u, v, m) = (u?, v?, m?);
        let (u, v, m) = (
            u.as_slice::<f32>()?,
            v.as_slice::<f32>()?,
            m.as_slice::<f32>()?,
        );
        let (a, n) = (self.anchors, self.centres());
        let path = KernelPath::detect();
        let mut output = crate::kernels::output_for_overwrite(&self.output_shape())?;
        {
            let mut plain = output.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            let all = par_chunks_try_mut(out, n * a, &|c, ys| {
                let at = c * a..(c + 1) * a;
                let (u, v, m) = (&u[at.clone()], &v[at.clone()], &m[at]);
                anchor_bias(&self.cx, &self.cy, u, v, m, self.scale, ys, path)
            })
            .map_err(|e| format_err!("NexoAnchorBias: {e}"))?;
            ensure!(all, "NexoAnchorBias: a camera's buffers did not fit");
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl Op for NexoAnchorBias {
    fn name(&self) -> StaticName {
        "NexoAnchorBias".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{} centres × {} anchors, {} cameras, 1/σ² {}",
            self.centres(),
            self.anchors,
            self.cameras,
            self.scale
        )])
    }

    op_as_typed_op!();
}

impl TypedOp for NexoAnchorBias {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 3, "{} inputs", inputs.len());
        for fact in inputs {
            ensure!(fact.datum_type == f32::datum_type(), "not f32: {fact:?}");
            ensure!(
                fact.shape.as_concrete() == Some(&self.input_shape()[..]),
                "shape {:?}, expected {:?}",
                fact.shape,
                self.input_shape()
            );
        }
        Ok(tvec!(f32::fact(self.output_shape())))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let n = 7 * self.cameras * self.centres() * self.anchors;
        Ok(tvec!((Cost::FMA(f32::datum_type()), n.into())))
    }

    as_op!();
}

impl EvalOp for NexoAnchorBias {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        self.run(&inputs)
    }
}

/// A bias chain found at a `Sub` node: the op, its three inputs (u, v, m) and the inlets
/// where each enters the chain (for the bit-for-bit check).
struct Found {
    op: NexoAnchorBias,
    inputs: [OutletId; 3],
    entries: [InletId; 3],
}

/// An f32 outlet's concrete shape ([`super::passes::concrete`], errors as no match).
fn concrete(model: &TypedModel, o: OutletId) -> Option<TVec<usize>> {
    super::passes::concrete(model, o).ok().flatten()
}

fn constant(model: &TypedModel, o: OutletId) -> Option<Vec<f32>> {
    let k = model.outlet_fact(o).ok()?.konst.clone()?;
    (k.datum_type() == f32::datum_type())
        .then(|| {
            k.try_as_plain_ram()
                .ok()?
                .as_slice::<f32>()
                .ok()
                .map(<[f32]>::to_vec)
        })
        .flatten()
}

/// The node's two inputs when it is the plain binary op `B`.
fn binary<B: tract_onnx::tract_core::ops::binary::BinMiniOp>(
    node: &TypedNode,
) -> Option<[OutletId; 2]> {
    let bin = node.op_as::<TypedBinOp>()?;
    (bin.0.is::<B>() && bin.1.is_none() && node.inputs.len() == 2)
        .then(|| [node.inputs[0], node.inputs[1]])
}

/// `Square(Sub(c[1, N, 1] constant, w[V, 1, A]))`: (c, w's outlet, the Sub's inlet of w).
fn squared_distance(
    model: &TypedModel,
    o: OutletId,
    [v, n, a]: [usize; 3],
) -> Option<(Vec<f32>, OutletId, InletId)> {
    let sq = model.node(o.node);
    let ew = sq.op_as::<ElementWiseOp>()?;
    if ew.0.downcast_ref::<Square>().is_none() || sq.inputs.len() != 1 {
        return None;
    }
    let sub = model.node(sq.inputs[0].node);
    let [c, w] = binary::<Sub>(sub)?;
    (concrete(model, c)?[..] == [1, n, 1] && concrete(model, w)?[..] == [v, 1, a]).then_some(())?;
    let c = constant(model, c)?;
    c.iter().all(|x| x.is_finite()).then_some(())?;
    Some((c, w, InletId::new(sub.id, 1)))
}

fn match_bias(model: &TypedModel, id: usize) -> Option<Found> {
    let node = model.node(id);
    let [m, x] = binary::<Sub>(node)?;
    let shape = concrete(model, OutletId::new(id, 0))?;
    let &[v, n, a] = &shape[..] else {
        return None;
    };
    (concrete(model, m)?[..] == [v, 1, a]).then_some(())?;
    let mul = model.node(x.node);
    let [p, q] = binary::<Mul>(mul)?;
    // d2 · s, the scalar on either side.
    let (d2, s) = match (constant(model, p), constant(model, q)) {
        (None, Some(s)) => (p, s),
        (Some(s), None) => (q, s),
        _ => return None,
    };
    let &[s] = &s[..] else {
        return None;
    };
    (s.is_finite() && concrete(model, x)? == shape).then_some(())?;
    let [e0, e1] = binary::<Add>(model.node(d2.node))?;
    let (cx, u, u_in) = squared_distance(model, e0, [v, n, a])?;
    let (cy, w, w_in) = squared_distance(model, e1, [v, n, a])?;
    Some(Found {
        op: NexoAnchorBias {
            cameras: v,
            anchors: a,
            cx: Arc::new(cx),
            cy: Arc::new(cy),
            scale: s,
        },
        inputs: [u, w, m],
        entries: [u_in, w_in, InletId::new(id, 0)],
    })
}

/// Replaces, in a **decluttered** network, each `m − ((cx − u)² + (cy − v)²) · s` over
/// `[V, N, A]` (constant centres, a constant scalar `s`) by [`NexoAnchorBias`], where the
/// op gives the chain's bits on random anchors and masks. Returns the number replaced and
/// the number found but left because their bits differed.
pub fn fused_anchor_bias(model: &mut TypedModel) -> TractResult<(usize, usize)> {
    let (mut fused, mut left) = (0, 0);
    for id in model.eval_order()? {
        let Some(found) = match_bias(model, id) else {
            continue;
        };
        if !same_bits_as_tract(model, id, &found)? {
            left += 1;
            continue;
        }
        let name = format!("{}.nexo_anchor_bias", model.node(id).name);
        let mut patch = TypedModelPatch::default();
        let taps = found
            .inputs
            .iter()
            .map(|o| patch.tap_model(model, *o))
            .collect::<TractResult<TVec<_>>>()?;
        let out = patch.wire_node(name, found.op, &taps)?;
        patch.shunt_outside(model, OutletId::new(id, 0), out[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok((fused, left))
}

/// Whether the op gives the chain at `id` bit for bit, on random anchors (inside, outside
/// and on the edges of the image) and masks.
fn same_bits_as_tract(model: &TypedModel, id: usize, found: &Found) -> TractResult<bool> {
    let op = &found.op;
    let shape = [op.cameras, 1, op.anchors];
    let mut sub = model.clone();
    let mut sources = tvec!();
    for (k, inlet) in found.entries.iter().enumerate() {
        let s = sub.add_source(format!("nexo_anchor_bias.input{k}"), f32::fact(shape))?;
        sub.add_edge(s, *inlet)?;
        sources.push(s);
    }
    sub.inputs = sources.to_vec();
    sub.outputs = vec![OutletId::new(id, 0)];
    let plan = SimplePlan::new(sub)?;
    let mut rng = crate::rng::Rng::new(0xB1A5);
    let count = op.cameras * op.anchors;
    let mut coordinate = || -> Vec<f32> {
        (0..count)
            .map(|i| match i % 6 {
                0 => 0.0,
                1 => 1.0,
                2 => rng.range(-0.5, 0.0) as f32,
                _ => rng.f64() as f32,
            })
            .collect()
    };
    let (u, v) = (coordinate(), coordinate());
    let m: Vec<f32> = (0..count)
        .map(|i| if i % 4 == 0 { -1e4 } else { 0.0 })
        .collect();
    let inputs: TVec<TValue> = [u, v, m]
        .iter()
        .map(|x| Ok(Tensor::from_shape(&shape, x)?.into_tvalue()))
        .collect::<TractResult<_>>()?;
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
