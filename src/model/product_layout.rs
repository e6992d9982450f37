//! Weight products that write the weight's axis in the middle of their output, rewritten as
//! the plain product (that axis last) followed by moving it into place.
//!
//! The depth head's 1×1 convolutions read channels-last tokens and write channels-first
//! maps (`[V, H, W, C] → [V, C', H, W]`), and their per-channel bias is an Add on the
//! channels-first map — a broadcast over the two spatial axes that tract runs as a generic
//! loop (0.40 ms per tap for its 6 × 64 × 10 × 18 values in `nexo bench --profile
//! --profile-nodes`, AMD EPYC Zen 4).
//! With the weight's axis last, the product is one `NexoLinear` takes, and the bias Add,
//! moved in front of the axis move, becomes its epilogue. The values are the same bit for
//! bit: the products are unchanged, and an Add of one value per element commutes with
//! moving axes.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::math::Add;

use super::passes::{binary_with, plain_einsum, sole_consumer};

/// Rewrites, in a **decluttered** model, each f32 EinSum of one constant input whose output
/// is `rows…, n, rows…` (the constant's axis `n` not last, the other input's leading axes
/// in their order, its trailing axes contracted) into the EinSum writing `rows…, n`, an Add
/// of a per-`n` constant that followed it (moved before), and `AxisOp::Move` of `n` back to
/// its place. Returns the number of products rewritten.
pub fn plain_products(model: &mut TypedModel) -> TractResult<usize> {
    let mut rewritten = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some(einsum) = plain_einsum(node) else {
            continue;
        };
        let is_const = |slot: usize| -> TractResult<bool> {
            Ok(model.outlet_fact(node.inputs[slot])?.konst.is_some())
        };
        let x_slot = match (is_const(0)?, is_const(1)?) {
            (false, true) => 0,
            (true, false) => 1,
            _ => continue,
        };
        let (ins, outs) = einsum.axes.to_strs();
        let x: Vec<char> = ins[x_slot].chars().collect();
        let out: Vec<char> = outs[0].chars().collect();
        let only_out: Vec<usize> = (0..out.len()).filter(|&i| !x.contains(&out[i])).collect();
        let [p] = only_out[..] else {
            continue;
        };
        let rank = out.len();
        if p + 1 == rank {
            continue;
        }
        let mut plain: Vec<char> = out.iter().copied().filter(|&c| c != out[p]).collect();
        let rows = plain.len();
        // The rows are x's leading axes in x's order, and x's other axes are contracted:
        // the plain product is then the one `NexoLinear` matches.
        if x.len() <= rows || x[..rows] != plain[..] || x[rows..].iter().any(|c| out.contains(c)) {
            continue;
        }
        // And the weight holds only contracted axes and `n`.
        if ins[1 - x_slot]
            .chars()
            .any(|c| c != out[p] && (!x.contains(&c) || out.contains(&c)))
        {
            continue;
        }
        plain.push(out[p]);
        let Some(y_shape) = model
            .outlet_fact(OutletId::new(id, 0))?
            .shape
            .as_concrete()
            .map(|s| s.to_vec())
        else {
            continue;
        };
        let n = y_shape[p];
        let plain_out: String = plain.iter().collect();
        let axes = AxesMapping::from_strs(&ins, &[plain_out])?;
        let op = EinSum {
            axes,
            ..einsum.clone()
        };
        let bias = per_channel_add(model, OutletId::new(id, 0), rank, p, n)?;

        let mut patch = TypedModelPatch::default();
        let taps = patch.taps(model, &node.inputs)?;
        let mut y = patch.wire_node(format!("{}.channels_last", node.name), op, &taps)?[0];
        let mut end = OutletId::new(id, 0);
        if let Some(b) = bias {
            let mut shape = vec![1usize; rank];
            shape[rank - 1] = n;
            let konst = patch.add_const(
                format!("{}.channels_last", b.name),
                tensor1(&b.values).into_shape(&shape)?,
            )?;
            let inputs = if b.slot == 0 { [y, konst] } else { [konst, y] };
            y = patch.wire_node(&b.name, b.op, &inputs)?[0];
            end = OutletId::new(b.node, 0);
        }
        let moved = patch.wire_node(
            format!("{}.channels_back", node.name),
            AxisOp::Move(rank - 1, p),
            &[y],
        )?[0];
        patch.shunt_outside(model, end, moved)?;
        patch.apply(model)?;
        rewritten += 1;
    }
    Ok(rewritten)
}

/// The Add consuming `outlet` alone (outlet in slot `slot`) with a constant f32 of one
/// value per position of axis `p` (shape `[1…, n, 1…]`, right-aligned to `rank` axes).
struct ChannelAdd {
    node: usize,
    name: String,
    op: TypedBinOp,
    slot: usize,
    values: Vec<f32>,
}

fn per_channel_add(
    model: &TypedModel,
    outlet: OutletId,
    rank: usize,
    p: usize,
    n: usize,
) -> TractResult<Option<ChannelAdd>> {
    let Some(inlet) = sole_consumer(model, outlet) else {
        return Ok(None);
    };
    let next = model.node(inlet.node);
    let Some((bin, other)) = binary_with(model, inlet) else {
        return Ok(None);
    };
    if !bin.0.is::<Add>() {
        return Ok(None);
    }
    let Some(k) = model.outlet_fact(other)?.konst.clone() else {
        return Ok(None);
    };
    if k.datum_type() != f32::datum_type() || k.rank() > rank {
        return Ok(None);
    }
    // Right-aligned, as broadcasting reads it.
    let mut shape = vec![1usize; rank - k.rank()];
    shape.extend_from_slice(k.shape());
    if (0..rank).any(|a| shape[a] != if a == p { n } else { 1 }) {
        return Ok(None);
    }
    // The sum keeps the product's shape (the bias adds no axis).
    if model.outlet_fact(OutletId::new(next.id, 0))?.shape != model.outlet_fact(outlet)?.shape {
        return Ok(None);
    }
    Ok(Some(ChannelAdd {
        node: next.id,
        name: next.name.clone(),
        op: bin.clone(),
        slot: inlet.slot,
        values: k.try_as_plain_ram()?.as_slice::<f32>()?.to_vec(),
    }))
}
