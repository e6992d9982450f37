//! `NexoPointwiseConv`: a 1×1 convolution (with its bias) as one tract op over
//! [`crate::kernels::pointwise`]. tract declutters an ONNX 1×1 `Conv` into
//! `EinSum(x, W) "NIHW,OI->NOHW"` followed by `Add(·, bias[1,O,1,1])`, and then plans that
//! EinSum with the pixels as the matmul's packed side: an NCHW→NHWC move, a packing pass,
//! the matmul, a move back, and the broadcasting Add — five nodes and five passes over the
//! activations (see `docs/performance.md`, lever 2c). [`fused_pointwise`] replaces the
//! EinSum and its bias Add by this op, which reads x in place and writes the result once.
//! The ONNX file is unchanged.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::math::Add;

use super::passes::{concrete, plain_einsum, pointwise_axes, sole_consumer};
use crate::kernels::pointwise::{pointwise, PointwiseWeights};
use crate::kernels::workers::par_chunks_try_mut;

/// `[N, I, spatial…]` → `[N, O, spatial…]`.
#[derive(Debug, Clone, PartialEq)]
pub struct NexoPointwiseConv {
    /// The input shape (rank ≥ 3, channels on axis 1).
    pub input_shape: TVec<usize>,
    pub weights: Arc<PointwiseWeights>,
}

// The weights are finite model constants (never NaN), so equality is an equivalence.
impl Eq for NexoPointwiseConv {}

impl NexoPointwiseConv {
    /// The output shape.
    pub fn output_shape(&self) -> TVec<usize> {
        let mut s = self.input_shape.clone();
        s[1] = self.weights.outputs();
        s
    }

    fn pixels(&self) -> usize {
        self.input_shape[2..].iter().product()
    }

    /// Runs the op (no allocation besides the output tensor).
    pub fn run(&self, input: &TValue) -> TractResult<TVec<TValue>> {
        ensure!(
            input.datum_type() == f32::datum_type() && input.shape() == &self.input_shape[..],
            "NexoPointwiseConv: input {:?} {:?}, expected f32 {:?}",
            input.datum_type(),
            input.shape(),
            self.input_shape
        );
        let x = input.try_as_plain_ram()?.as_slice::<f32>()?;
        let (i, o, p) = (self.weights.inputs(), self.weights.outputs(), self.pixels());
        let mut output = crate::kernels::output_for_overwrite(&self.output_shape())?;
        {
            let mut plain = output.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            // One task per image on the worker pool.
            let all = par_chunks_try_mut(out, o * p, &|n, ys| {
                pointwise(&self.weights, &x[n * i * p..(n + 1) * i * p], p, ys)
            })
            .map_err(|e| format_err!("NexoPointwiseConv: {e}"))?;
            ensure!(all, "NexoPointwiseConv: an image's buffers did not fit");
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl Op for NexoPointwiseConv {
    fn name(&self) -> StaticName {
        "NexoPointwiseConv".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{} → {} channels over {:?}",
            self.weights.inputs(),
            self.weights.outputs(),
            &self.input_shape[2..]
        )])
    }

    op_as_typed_op!();
}

/// Checks that the convolution ops' one input is f32 of exactly `shape`.
pub(super) fn check_single_input(inputs: &[&TypedFact], shape: &[usize]) -> TractResult<()> {
    ensure!(inputs.len() == 1, "{} inputs", inputs.len());
    let fact = inputs[0];
    ensure!(fact.datum_type == f32::datum_type(), "not f32: {fact:?}");
    let got = fact
        .shape
        .as_concrete()
        .with_context(|| format!("symbolic shape {fact:?}"))?;
    ensure!(got == shape, "shape {got:?}, expected {shape:?}");
    Ok(())
}

impl TypedOp for NexoPointwiseConv {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        check_single_input(inputs, &self.input_shape)?;
        Ok(tvec!(f32::fact(self.output_shape())))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let fma =
            self.input_shape[0] * self.pixels() * self.weights.inputs() * self.weights.outputs();
        Ok(tvec!((Cost::FMA(f32::datum_type()), fma.into())))
    }

    as_op!();
}

impl EvalOp for NexoPointwiseConv {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        ensure!(inputs.len() == 1, "{} inputs", inputs.len());
        self.run(&inputs[0])
    }
}

/// A matched 1×1 convolution: the EinSum, its input, and the bias Add it feeds (if any).
struct Found {
    x: OutletId,
    /// The outlet the op replaces: the bias Add's output, or the EinSum's.
    out: OutletId,
    op: NexoPointwiseConv,
}

/// Replaces each `EinSum(x[N,I,…], W[O,I]) → [N,O,…]` with a constant `W` of a
/// **decluttered** model — with the following `Add` of a constant per-channel bias when the
/// EinSum's only consumer is one — by [`NexoPointwiseConv`]. Returns the number of nodes
/// fused.
pub fn fused_pointwise(model: &mut TypedModel) -> TractResult<usize> {
    let mut fused = 0;
    for id in model.eval_order()? {
        let Some(found) = match_pointwise(model, id)? else {
            continue;
        };
        let mut patch = TypedModelPatch::default();
        let x = patch.tap_model(model, found.x)?;
        let name = format!("{}.nexo_pointwise", model.node(found.out.node).name);
        let out = patch.wire_node(name, found.op, &[x])?;
        patch.shunt_outside(model, found.out, out[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok(fused)
}

fn match_pointwise(model: &TypedModel, id: usize) -> TractResult<Option<Found>> {
    let node = model.node(id);
    let Some(einsum) = plain_einsum(node) else {
        return Ok(None);
    };
    // Which input is the constant O × I weight matrix.
    let konst = |slot: usize| -> TractResult<Option<Arc<Tensor>>> {
        let fact = model.outlet_fact(node.inputs[slot])?;
        Ok(fact
            .konst
            .clone()
            .filter(|k| k.rank() == 2 && k.datum_type() == f32::datum_type()))
    };
    let (w_slot, w) = match (konst(0)?, konst(1)?) {
        (None, Some(w)) => (1, w),
        (Some(w), None) => (0, w),
        _ => return Ok(None),
    };
    let x_slot = 1 - w_slot;
    let (Some(x_shape), Some(y_shape)) = (
        concrete(model, node.inputs[x_slot])?,
        concrete(model, OutletId::new(id, 0))?,
    ) else {
        return Ok(None);
    };
    let rank = x_shape.len();
    if rank < 3 || y_shape.len() != rank {
        return Ok(None);
    }
    let (o, i) = (w.shape()[0], w.shape()[1]);
    if !pointwise_axes(einsum, x_slot, w_slot) {
        return Ok(None);
    }
    if x_shape[1] != i || y_shape[1] != o {
        return Ok(None);
    }
    let w_plain = w.try_as_plain_ram()?;
    let w_values = w_plain.as_slice::<f32>()?;
    // The bias: a following Add of a constant [1, O, 1, …] (after broadcasting to rank).
    let mut out = OutletId::new(id, 0);
    let mut bias = None;
    if let Some(inlet) = sole_consumer(model, out) {
        let add = model.node(inlet.node);
        let is_add = add
            .op_as::<TypedBinOp>()
            .is_some_and(|b| b.0.is::<Add>() && b.1.is_none());
        if is_add && add.inputs.len() == 2 {
            let other = model.outlet_fact(add.inputs[1 - inlet.slot])?;
            let per_channel = |k: &Tensor| {
                let s = k.shape();
                s.len() <= rank
                    && (0..rank).all(|a| {
                        let d = (a + s.len()).checked_sub(rank).map_or(1, |j| s[j]);
                        d == if a == 1 { o } else { 1 }
                    })
            };
            if let Some(k) = other
                .konst
                .as_ref()
                .filter(|k| k.datum_type() == f32::datum_type() && k.len() == o && per_channel(k))
            {
                if concrete(model, OutletId::new(add.id, 0))?.as_deref() == Some(&y_shape[..]) {
                    bias = Some(k.try_as_plain_ram()?.as_slice::<f32>()?.to_vec());
                    out = OutletId::new(add.id, 0);
                }
            }
        }
    }
    let Ok(weights) = PointwiseWeights::new(w_values, o, i, bias.as_deref()) else {
        return Ok(None);
    };
    Ok(Some(Found {
        x: node.inputs[x_slot],
        out,
        op: NexoPointwiseConv {
            input_shape: x_shape,
            weights: Arc::new(weights),
        },
    }))
}

/// A 1×1 convolution as tract declutters an ONNX one: `EinSum(x, W)` with x `[N, I, …]`
/// (rank 3 or 4) and constant W `[O, I]` (row-major `weights`), then, with `bias` given,
/// `Add(·, bias[1, O, 1, …])`. What [`fused_pointwise`] matches, and the reference the op is
/// tested and benchmarked against.
pub fn reference_subgraph(
    shape: &[usize],
    weights: &[f32],
    bias: Option<&[f32]>,
) -> TractResult<TypedModel> {
    use tract_onnx::tract_core::ops::einsum::EinSum;
    use tract_onnx::tract_core::ops::math::add;
    let rank = shape.len();
    ensure!((3..=4).contains(&rank), "rank {rank}");
    let i = shape[1];
    ensure!(
        weights.len().is_multiple_of(i),
        "{} weights for {i} inputs",
        weights.len()
    );
    let o = weights.len() / i;
    let letters = ["NIL", "NIHW"][rank - 3];
    let expr = format!("{letters},OI->{}", letters.replace('I', "O"));
    let mut m = TypedModel::default();
    let x = m.add_source("x", f32::fact(shape))?;
    let w = m.add_const("w", Tensor::from_shape(&[o, i], weights)?)?;
    let op = EinSum::new(expr.parse()?, f32::datum_type());
    let mut y = m.wire_node("conv.einsum", op, &[x, w])?;
    if let Some(b) = bias {
        let mut bshape = vec![1; rank];
        bshape[1] = o;
        let b = m.add_const("bias", Tensor::from_shape(&bshape, b)?)?;
        y = m.wire_node("conv", add(), &[y[0], b])?;
    }
    m.select_output_outlets(&y)?;
    Ok(m)
}

/// Moves each ReLU (`Max(·, 0)`) that is the only consumer of a [`NexoPointwiseConv`], a
/// [`super::conv::NexoConv`] or a [`super::conv_int8::NexoConvInt8`] into that op (after its bias, as the node did: the same bits,
/// without another pass over the tensor). Runs after the convolution passes of a
/// **decluttered** model; returns the number of ReLUs taken.
pub fn fused_relu(model: &mut TypedModel) -> TractResult<usize> {
    use tract_onnx::tract_core::ops::math::Max;
    let mut fused = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let relu_weights =
            |w: &PointwiseWeights| (!w.relu()).then(|| Arc::new(w.clone().with_relu()));
        let op: Box<dyn TypedOp> = if let Some(op) = node.op_as::<NexoPointwiseConv>() {
            let Some(weights) = relu_weights(&op.weights) else {
                continue;
            };
            Box::new(NexoPointwiseConv {
                weights,
                ..op.clone()
            })
        } else if let Some(op) = node.op_as::<super::conv_int8::NexoConvInt8>() {
            if op.weights.relu() {
                continue;
            }
            Box::new(super::conv_int8::NexoConvInt8 {
                weights: Arc::new((*op.weights).clone().with_relu()),
                ..op.clone()
            })
        } else if let Some(op) = node.op_as::<super::conv::NexoConv>() {
            let Some(weights) = relu_weights(&op.weights) else {
                continue;
            };
            Box::new(super::conv::NexoConv {
                weights,
                ..op.clone()
            })
        } else {
            continue;
        };
        let y = OutletId::new(id, 0);
        let Some(next) = sole_consumer(model, y) else {
            continue;
        };
        let max = model.node(next.node);
        let is_relu = max
            .op_as::<TypedBinOp>()
            .is_some_and(|b| b.0.is::<Max>() && b.1.is_none())
            && max.inputs.len() == 2
            && model
                .outlet_fact(max.inputs[1 - next.slot])?
                .konst
                .as_ref()
                .is_some_and(|k| k.len() == 1 && k.cast_to_scalar::<f32>().ok() == Some(0.0))
            && concrete(model, OutletId::new(next.node, 0))? == concrete(model, y)?;
        if !is_relu {
            continue;
        }
        let mut patch = TypedModelPatch::default();
        let x = patch.tap_model(model, node.inputs[0])?;
        let name = format!("{}.relu", node.name);
        let wired = patch.wire_node(name, op, &[x])?;
        patch.shunt_outside(model, OutletId::new(next.node, 0), wired[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok(fused)
}
