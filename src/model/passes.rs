//! Graph passes nexo applies to tract's optimized model at load time. The ONNX file stays
//! standard (onnxruntime runs the same file); only tract's plan changes.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::axes::Axis;
use tract_onnx::tract_core::internal::InOut;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::change_axes::AxisOp;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::math::Add;
use tract_onnx::tract_core::ops::nn::{Softmax, SoftmaxKind};

use super::attention::{NexoAttention, Role, MAX_BATCH_AXES};
use crate::kernels::attention::Scores;

/// For each node of `model`, whether it is computed from `sources` and constants alone,
/// and from at least one of them (the sources themselves included).
pub(crate) fn computed_from(model: &TypedModel, sources: &[OutletId]) -> TractResult<Vec<bool>> {
    #[derive(Clone, Copy, PartialEq)]
    enum Kind {
        Other,
        Constant,
        FromSources,
    }
    let mut kind = vec![Kind::Other; model.nodes().len()];
    for id in model.eval_order()? {
        let node = model.node(id);
        kind[id] = if sources.iter().any(|s| s.node == id) {
            Kind::FromSources
        } else if node.op_is::<tract_onnx::tract_core::ops::konst::Const>() {
            Kind::Constant
        } else if node.inputs.is_empty() || node.inputs.iter().any(|i| kind[i.node] == Kind::Other)
        {
            // Another source, or computed from one.
            Kind::Other
        } else if node
            .inputs
            .iter()
            .any(|i| kind[i.node] == Kind::FromSources)
        {
            Kind::FromSources
        } else {
            Kind::Constant
        };
    }
    Ok(kind.into_iter().map(|k| k == Kind::FromSources).collect())
}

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

/// Replaces each `EinSum(q, k) [+ bias] → Softmax(key axis) → EinSum(·, v)` of a
/// **decluttered** model (what tract makes of ONNX `MatMul → [Add →] Softmax → MatMul`,
/// with the surrounding transposes folded into the EinSum axes) by one
/// [`NexoAttention`] node reading q, k, v (and the bias) in their own layouts. Patterns
/// whose intermediates are used elsewhere, whose shapes are symbolic, or whose EinSums are
/// not plain f32 contractions are left alone. Returns the number of nodes fused.
pub fn fused_attention(model: &mut TypedModel) -> TractResult<usize> {
    let mut fused = 0;
    for id in model.eval_order()? {
        let Some(found) = match_attention(model, id)? else {
            continue;
        };
        let mut patch = TypedModelPatch::default();
        let mut inputs = tvec![
            patch.tap_model(model, found.q)?,
            patch.tap_model(model, found.k)?,
            patch.tap_model(model, found.v)?,
        ];
        if let Some(b) = found.bias {
            inputs.push(patch.tap_model(model, b)?);
        }
        let name = format!("{}.nexo_attention", model.node(found.pv).name);
        let out = patch.wire_node(name, found.op, &inputs)?;
        patch.shunt_outside(model, OutletId::new(found.pv, 0), out[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok(fused)
}

struct Found {
    q: OutletId,
    k: OutletId,
    v: OutletId,
    bias: Option<OutletId>,
    pv: usize,
    op: NexoAttention,
}

/// A plain two-input f32 EinSum.
pub(super) fn plain_einsum(node: &TypedNode) -> Option<&EinSum> {
    let e = node.op_as::<EinSum>()?;
    (e.q_params.is_none()
        && e.operating_dt == f32::datum_type()
        && node.inputs.len() == 2
        && e.axes.input_count() == 2
        && e.axes.output_count() == 1)
        .then_some(e)
}

/// A binary node `op(outlet, other)` consuming `outlet` at `inlet`: (the op, the other
/// input).
pub(super) fn binary_with(model: &TypedModel, inlet: InletId) -> Option<(&TypedBinOp, OutletId)> {
    let node = model.node(inlet.node);
    let bin = node.op_as::<TypedBinOp>()?;
    (bin.1.is_none() && node.inputs.len() == 2).then(|| (bin, node.inputs[1 - inlet.slot]))
}

/// Whether the seven trailing inputs of a tract integer product (an EinSum or Conv with
/// `q_params`: bias, a0, a_scale, b0, b_scale, c0, c_scale) are what `python/quantize.py`
/// writes: the bias and every zero point 0, every scale 1 (its scales are the Mul after
/// the product's Cast). Each a constant whose every element is that value.
pub(super) fn plain_quant_params(model: &TypedModel, trailing: &[OutletId]) -> bool {
    const WANT: [f32; 7] = [0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0];
    trailing.len() == WANT.len()
        && trailing.iter().zip(WANT).all(|(o, want)| {
            model
                .outlet_fact(*o)
                .ok()
                .and_then(|f| f.konst.clone())
                .and_then(|k| k.cast_to::<f32>().ok().map(|t| t.into_owned()))
                .is_some_and(|t| {
                    t.try_as_plain_ram()
                        .ok()
                        .and_then(|p| {
                            p.as_slice::<f32>()
                                .ok()
                                .map(|s| s.iter().all(|e| *e == want))
                        })
                        .unwrap_or(false)
                })
        })
}

/// `node` as the quantization of an integer product's input: a `QuantizeLinearI8` with
/// zero point 0 of one f32 input. Returns that input and tract's multiplier of it (1/sx);
/// an error for a multiplier that is not finite and positive.
pub(super) fn quantized_input(
    model: &TypedModel,
    node: &TypedNode,
) -> TractResult<Option<(OutletId, f32)>> {
    use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;
    use tract_onnx::tract_core::ops::quant::QuantizeLinearI8;
    let Some(q) = node
        .op_as::<ElementWiseOp>()
        .and_then(|e| e.0.downcast_ref::<QuantizeLinearI8>())
    else {
        return Ok(None);
    };
    if q.zero_point != 0
        || node.inputs.len() != 1
        || model.outlet_fact(node.inputs[0])?.datum_type != f32::datum_type()
    {
        return Ok(None);
    }
    if !(q.scale.is_finite() && q.scale > 0.0) {
        tract_onnx::tract_core::internal::bail!(
            "quantization {:?}: its scale (1/{}) is not finite and positive",
            node.name,
            q.scale
        );
    }
    Ok(Some((node.inputs[0], q.scale)))
}

/// Whether `einsum` is a 1×1 convolution's product, `x[N, I, …] · W[O, I] → [N, O, …]`:
/// W's axis 0 is the output's channel axis 1, W's axis 1 is contracted with x's channel
/// axis 1, every other axis of x goes to the same place in the output. Axes in none of the
/// three slots (an integer product's quantization parameters) are ignored.
pub(super) fn pointwise_axes(einsum: &EinSum, x_slot: usize, w_slot: usize) -> bool {
    einsum.axes.iter_all_axes().all(|axis| {
        match (
            pos(axis, InOut::In(x_slot)),
            pos(axis, InOut::In(w_slot)),
            pos(axis, InOut::Out(0)),
        ) {
            (Ok(None), Ok(Some(0)), Ok(Some(1))) => true,
            (Ok(Some(1)), Ok(Some(1)), Ok(None)) => true,
            (Ok(Some(a)), Ok(None), Ok(Some(b))) => a == b && a != 1,
            (Ok(None), Ok(None), Ok(None)) => true,
            _ => false,
        }
    })
}

/// The single consumer of `outlet` (and it is not a model output).
pub(super) fn sole_consumer(model: &TypedModel, outlet: OutletId) -> Option<InletId> {
    let succ = model.outlet_successors(outlet);
    (succ.len() == 1 && !model.outputs.contains(&outlet)).then(|| succ[0])
}

/// Position of `axis` in slot `io` when it occurs exactly once there (None when absent;
/// Err(()) when repeated).
pub(super) fn pos(axis: &Axis, io: InOut) -> Result<Option<usize>, ()> {
    let p = match io {
        InOut::In(i) => &axis.inputs[i],
        InOut::Out(o) => &axis.outputs[o],
    };
    match p.len() {
        0 => Ok(None),
        1 => Ok(Some(p[0])),
        _ => Err(()),
    }
}

pub(super) fn concrete(model: &TypedModel, outlet: OutletId) -> TractResult<Option<TVec<usize>>> {
    let fact = model.outlet_fact(outlet)?;
    if fact.datum_type != f32::datum_type() {
        return Ok(None);
    }
    Ok(fact
        .shape
        .as_concrete()
        .map(|s| s.iter().copied().collect()))
}

fn match_attention(model: &TypedModel, sm_id: usize) -> TractResult<Option<Found>> {
    let sm_node = model.node(sm_id);
    let Some(sm) = sm_node.op_as::<Softmax>() else {
        return Ok(None);
    };
    if sm.axes.len() != 1 || sm.kind != SoftmaxKind::Softmax || sm.quant_output_dt.is_some() {
        return Ok(None);
    }
    let key_axis = sm.axes[0];
    let scores = sm_node.inputs[0];
    let Some(s_shape) = concrete(model, scores)? else {
        return Ok(None);
    };
    // Softmax → EinSum(p, v).
    let Some(pv_inlet) = sole_consumer(model, OutletId::new(sm_id, 0)) else {
        return Ok(None);
    };
    let pv_node = model.node(pv_inlet.node);
    let Some(pv) = plain_einsum(pv_node) else {
        return Ok(None);
    };
    let p_slot = pv_inlet.slot;
    let v_slot = 1 - p_slot;
    // [Add(scores, bias) →] Softmax.
    if sole_consumer(model, scores) != Some(InletId::new(sm_id, 0)) {
        return Ok(None);
    }
    let pre = model.node(scores.node);
    let (qk_outlet, bias) = if plain_einsum(pre).is_some() {
        (scores, None)
    } else if let Some(add) = pre.op_as::<TypedBinOp>() {
        if !add.0.is::<Add>() || add.1.is_some() || pre.inputs.len() != 2 {
            return Ok(None);
        }
        let is_qk = |o: OutletId| {
            plain_einsum(model.node(o.node)).is_some()
                && sole_consumer(model, o).is_some_and(|i| i.node == pre.id)
        };
        if is_qk(pre.inputs[0]) {
            (pre.inputs[0], Some(pre.inputs[1]))
        } else if is_qk(pre.inputs[1]) {
            (pre.inputs[1], Some(pre.inputs[0]))
        } else {
            return Ok(None);
        }
    } else {
        return Ok(None);
    };
    let qk_node = model.node(qk_outlet.node);
    let qk = plain_einsum(qk_node).expect("checked");
    if concrete(model, qk_outlet)?.as_deref() != Some(&s_shape[..]) {
        return Ok(None);
    }
    let rank = s_shape.len();

    // Roles of the score axes, from the QK EinSum: the key axis is the softmax axis; the
    // input holding it is k, the other q.
    let Some(key) = qk
        .axes
        .iter_all_axes()
        .find(|a| a.outputs[0][..] == [key_axis])
    else {
        return Ok(None);
    };
    let k_slot = match (key.inputs[0].len(), key.inputs[1].len()) {
        (0, 1) => 1,
        (1, 0) => 0,
        _ => return Ok(None),
    };
    let q_slot = 1 - k_slot;
    let q_shape = concrete(model, qk_node.inputs[q_slot])?;
    let k_shape = concrete(model, qk_node.inputs[k_slot])?;
    let (Some(q_shape), Some(k_shape)) = (q_shape, k_shape) else {
        return Ok(None);
    };
    let (mut lq, mut d) = (None, None);
    let mut q_roles: TVec<Option<Role>> = tvec![None; q_shape.len()];
    let mut k_roles: TVec<Option<Role>> = tvec![None; k_shape.len()];
    let mut s_roles: TVec<Option<Role>> = tvec![None; rank];
    // (position in scores, in q, in k) of each batch axis.
    let mut batch_axes: TVec<(usize, usize, usize)> = tvec![];
    for axis in qk.axes.iter_all_axes() {
        let (Ok(pq), Ok(pk), Ok(ps)) = (
            pos(axis, InOut::In(q_slot)),
            pos(axis, InOut::In(k_slot)),
            pos(axis, InOut::Out(0)),
        ) else {
            return Ok(None);
        };
        // A size-1 axis missing from q, k or the scores (a one-camera network's camera
        // axis, dropped or added on one side by tract's declutter) is a Unit; one that all
        // three have stays a batch axis.
        let sizes = [
            pq.map(|p| q_shape[p]),
            pk.map(|p| k_shape[p]),
            ps.map(|p| s_shape[p]),
        ];
        if sizes.iter().any(Option::is_none)
            && sizes.iter().flatten().all(|&n| n == 1)
            && ps != Some(key_axis)
        {
            if let Some(p) = pq {
                q_roles[p] = Some(Role::Unit);
            }
            if let Some(p) = pk {
                k_roles[p] = Some(Role::Unit);
            }
            if let Some(p) = ps {
                s_roles[p] = Some(Role::Unit);
            }
            continue;
        }
        match (pq, pk, ps) {
            (Some(pq), Some(pk), Some(ps)) => batch_axes.push((ps, pq, pk)),
            (Some(pq), None, Some(ps)) if lq.is_none() => {
                lq = Some(s_shape[ps]);
                q_roles[pq] = Some(Role::Query);
                s_roles[ps] = Some(Role::Query);
            }
            (None, Some(pk), Some(ps)) if ps == key_axis => {
                k_roles[pk] = Some(Role::Key);
                s_roles[ps] = Some(Role::Key);
            }
            (Some(pq), Some(pk), None) if d.is_none() && q_shape[pq] == k_shape[pk] => {
                d = Some(q_shape[pq]);
                q_roles[pq] = Some(Role::Dim);
                k_roles[pk] = Some(Role::Dim);
            }
            _ => return Ok(None),
        }
    }
    let (Some(lq), Some(d)) = (lq, d) else {
        return Ok(None);
    };
    if batch_axes.len() > MAX_BATCH_AXES {
        return Ok(None);
    }
    batch_axes.sort();
    let mut batch: TVec<usize> = tvec![];
    for (i, &(ps, pq, pk)) in batch_axes.iter().enumerate() {
        let r = Role::Batch(i as u8);
        batch.push(s_shape[ps]);
        s_roles[ps] = Some(r);
        q_roles[pq] = Some(r);
        k_roles[pk] = Some(r);
    }

    // The PV EinSum: p's key axis is contracted with v's, its query and batch axes go to
    // the output, and the one axis only v and the output share is the value dim.
    let v_outlet = pv_node.inputs[v_slot];
    let (Some(v_shape), Some(o_shape)) = (
        concrete(model, v_outlet)?,
        concrete(model, OutletId::new(pv_node.id, 0))?,
    ) else {
        return Ok(None);
    };
    let mut v_roles: TVec<Option<Role>> = tvec![None; v_shape.len()];
    let mut o_roles: TVec<Option<Role>> = tvec![None; o_shape.len()];
    let mut dv = None;
    for axis in pv.axes.iter_all_axes() {
        let (Ok(pp), Ok(pv_), Ok(po)) = (
            pos(axis, InOut::In(p_slot)),
            pos(axis, InOut::In(v_slot)),
            pos(axis, InOut::Out(0)),
        ) else {
            return Ok(None);
        };
        let p_role = pp.map(|p| s_roles[p]);
        // Size-1 axes on one side only, as in the QK product.
        let unit_p = matches!(p_role, None | Some(Some(Role::Unit)));
        let sizes = [pv_.map(|p| v_shape[p]), po.map(|p| o_shape[p])];
        if unit_p
            && (pp.is_some() || sizes.iter().any(Option::is_none))
            && sizes.iter().flatten().all(|&n| n == 1)
        {
            if let Some(p) = pv_ {
                v_roles[p] = Some(Role::Unit);
            }
            if let Some(p) = po {
                o_roles[p] = Some(Role::Unit);
            }
            continue;
        }
        match (p_role, pv_, po) {
            (Some(Some(Role::Key)), Some(pv_), None) => v_roles[pv_] = Some(Role::Key),
            (Some(Some(Role::Query)), None, Some(po)) => o_roles[po] = Some(Role::Query),
            (Some(Some(r @ Role::Batch(_))), Some(pv_), Some(po)) => {
                v_roles[pv_] = Some(r);
                o_roles[po] = Some(r);
            }
            (None, Some(pv_), Some(po)) if dv.is_none() => {
                dv = Some(v_shape[pv_]);
                v_roles[pv_] = Some(Role::ValueDim);
                o_roles[po] = Some(Role::ValueDim);
            }
            _ => return Ok(None),
        }
    }
    let Some(dv) = dv else {
        return Ok(None);
    };
    let all = |r: TVec<Option<Role>>| r.into_iter().collect::<Option<TVec<Role>>>();
    let (Some(q_roles), Some(k_roles), Some(v_roles), Some(o_roles), Some(s_roles)) = (
        all(q_roles),
        all(k_roles),
        all(v_roles),
        all(o_roles),
        all(s_roles),
    ) else {
        return Ok(None);
    };
    let op = NexoAttention {
        batch,
        lq,
        lk: s_shape[key_axis],
        d,
        dv,
        q: q_roles,
        k: k_roles,
        v: v_roles,
        bias: bias.map(|_| s_roles),
        out: o_roles,
        scores: Scores::F32,
    };
    let (q, k) = (qk_node.inputs[q_slot], qk_node.inputs[k_slot]);
    let mut facts = tvec![
        model.outlet_fact(q)?,
        model.outlet_fact(k)?,
        model.outlet_fact(v_outlet)?
    ];
    if let Some(b) = bias {
        facts.push(model.outlet_fact(b)?);
    }
    if op.output_facts(&facts).is_err() || op.output_shape()[..] != o_shape[..] {
        return Ok(None);
    }
    Ok(Some(Found {
        q,
        k,
        v: v_outlet,
        bias,
        pv: pv_node.id,
        op,
    }))
}

/// A constant outlet's single f32 value (a constant of one element, any rank): the scalar
/// operand of an element-wise node.
pub(super) fn scalar(model: &TypedModel, o: OutletId) -> Option<f32> {
    let k = model.outlet_fact(o).ok()?.konst.clone()?;
    if k.datum_type() != f32::datum_type() || k.len() != 1 {
        return None;
    }
    k.try_as_plain_ram()
        .ok()?
        .as_slice::<f32>()
        .ok()?
        .first()
        .copied()
}
