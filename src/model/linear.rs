//! `NexoLinear`: every constant-weight matrix product of the network, with what surrounds
//! it, as one tract op over [`crate::kernels::linear`].
//!
//! tract declutters an ONNX `MatMul(x, W) → Add(b)` into `EinSum(x, W)` plus a broadcasting
//! Add, and plans the EinSum as a packing pass over x and a matmul. Around it the graph
//! has the layer norm that feeds it (`LayerNorm → Mul(γ) → Add(β)`) and the GELU, scale or
//! residual Add that follow. [`fused_linear`] replaces the EinSum and the chain after it by
//! this op; [`fused_layer_norm`] then moves a layer norm whose every consumer is a
//! `NexoLinear` into their prologue. Both keep tract's arithmetic (see the kernel module):
//! the plan's output is bitwise equal to tract's own. The ONNX file is unchanged.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;
use tract_onnx::tract_core::ops::math::{Add, Mul};
use tract_onnx::tract_core::ops::nn::{GeluExact, LayerNorm as TractLayerNorm};

use super::passes::{
    binary_with, concrete, plain_einsum, plain_quant_params, pos, quantized_input, sole_consumer,
};
use crate::kernels::linear::{
    linear, LayerNorm, Linear, LinearWeights, Step, Weights, MAX_NORM_LEN,
};
use crate::kernels::linear_int8::{Int8Path, QuantWeights};

/// `x[rows…, k…] → y[rows…, n]` (the contracted axes are x's trailing ones), then the steps;
/// a second input when a step is a residual add.
#[derive(Debug, Clone, PartialEq)]
pub struct NexoLinear {
    pub input_shape: TVec<usize>,
    pub output_shape: TVec<usize>,
    /// Product of the leading (row) axes of x.
    pub rows: usize,
    pub weights: Arc<Weights>,
    pub norm: Option<LayerNorm>,
    pub steps: TVec<Step>,
}

// Weights, scales and epsilons are finite model constants (never NaN), so equality is an
// equivalence.
impl Eq for NexoLinear {}

impl NexoLinear {
    fn has_residual(&self) -> bool {
        self.steps.contains(&Step::Residual)
    }

    /// Runs the op (no allocation besides the output tensor).
    pub fn run(&self, inputs: &[TValue]) -> TractResult<TVec<TValue>> {
        let want = 1 + self.has_residual() as usize;
        ensure!(
            inputs.len() == want,
            "NexoLinear: {} inputs, expected {want}",
            inputs.len()
        );
        let x = &inputs[0];
        ensure!(
            x.datum_type() == f32::datum_type() && x.shape() == &self.input_shape[..],
            "NexoLinear: input {:?} {:?}, expected f32 {:?}",
            x.datum_type(),
            x.shape(),
            self.input_shape
        );
        let x = x.try_as_plain_ram()?.as_slice::<f32>()?;
        let residual = match inputs.get(1) {
            Some(r) => {
                ensure!(
                    r.datum_type() == f32::datum_type() && r.shape() == &self.output_shape[..],
                    "NexoLinear: residual {:?} {:?}, expected f32 {:?}",
                    r.datum_type(),
                    r.shape(),
                    self.output_shape
                );
                Some(r.try_as_plain_ram()?.as_slice::<f32>()?)
            }
            None => None,
        };
        let mut output = crate::kernels::output_for_overwrite(&self.output_shape)?;
        {
            let mut plain = output.try_as_plain_ram_mut()?;
            let layer = Linear {
                weights: &self.weights,
                norm: self.norm.as_ref(),
                steps: &self.steps,
            };
            linear(&layer, x, residual, self.rows, plain.as_slice_mut::<f32>()?)
                .map_err(|e| format_err!("NexoLinear: {e}"))?;
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl Op for NexoLinear {
    fn name(&self) -> StaticName {
        "NexoLinear".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{} rows, {} → {}{}{}, then {:?}",
            self.rows,
            self.weights.k(),
            self.weights.n(),
            if self.weights.has_bias() {
                " + bias"
            } else {
                ""
            },
            if self.norm.is_some() {
                ", layer norm first"
            } else {
                ""
            },
            self.steps
        )])
    }

    op_as_typed_op!();
}

impl TypedOp for NexoLinear {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let want = 1 + self.has_residual() as usize;
        ensure!(
            inputs.len() == want,
            "{} inputs, expected {want}",
            inputs.len()
        );
        let check = |fact: &TypedFact, shape: &[usize]| -> TractResult<()> {
            ensure!(fact.datum_type == f32::datum_type(), "not f32: {fact:?}");
            let got = fact
                .shape
                .as_concrete()
                .with_context(|| format!("symbolic shape {fact:?}"))?;
            ensure!(got == shape, "shape {got:?}, expected {shape:?}");
            Ok(())
        };
        check(inputs[0], &self.input_shape)?;
        if let Some(r) = inputs.get(1) {
            check(r, &self.output_shape)?;
        }
        Ok(tvec!(f32::fact(self.output_shape.clone())))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let fma = self.rows * self.weights.k() * self.weights.n();
        Ok(tvec!((Cost::FMA(f32::datum_type()), fma.into())))
    }

    as_op!();
}

impl EvalOp for NexoLinear {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        self.run(&inputs)
    }
}

/// A constant-weight EinSum as a row-major product: x's leading axes are rows, its trailing
/// axes are contracted with W, W's one other axis is the output's last.
struct Product<T> {
    x: OutletId,
    input_shape: TVec<usize>,
    output_shape: TVec<usize>,
    rows: usize,
    k: usize,
    n: usize,
    /// W's values as `w(k, n)`, with k flattened in x's (row-major) order.
    w: Vec<T>,
}

/// The integer product `python/quantize.py` writes, as tract declutters it:
/// `QuantizeLinearI8(x) → EinSum(…, W i8) (I32 out) → Cast(f32) → Mul(s[n])` with every
/// zero point 0 and the EinSum's own scales 1. Returns the product (x the f32 input of the
/// quantization), tract's multiplier of x, the per-column rescale and the Mul's outlet —
/// or a contract error for a quantization whose scales are not finite and positive.
struct Quantized {
    product: Product<i8>,
    x_scale: f32,
    scale: Vec<f32>,
    end: OutletId,
}

/// A quantized EinSum: `q_params` I32, the 9 inputs of an ONNX MatMulInteger (a, b, bias,
/// a0, a_scale, b0, b_scale, c0, c_scale) with the seven trailing ones constant 0 / 1.
fn integer_einsum<'m>(model: &'m TypedModel, node: &'m TypedNode) -> Option<&'m EinSum> {
    let e = node.op_as::<EinSum>()?;
    let trailing_ok = node.inputs.len() == 9 && plain_quant_params(model, &node.inputs[2..]);
    (e.q_params == Some(i32::datum_type()) && e.axes.output_count() == 1 && trailing_ok)
        .then_some(e)
}

fn match_quantized(model: &TypedModel, id: usize) -> TractResult<Option<Quantized>> {
    use tract_onnx::tract_core::ops::cast::Cast;
    let node = model.node(id);
    if integer_einsum(model, node).is_none() {
        return Ok(None);
    }
    // x → QuantizeLinearI8 (zero point 0) [→ reshapes] → this EinSum's input 0. A reshape
    // keeps the row-major order, and quantization is element-wise: the op reads x as it
    // is, rows × K.
    let mut src = node.inputs[0];
    let qnode = loop {
        let n = model.node(src.node);
        match n.op_as::<AxisOp>() {
            Some(AxisOp::Reshape(..) | AxisOp::Add(_) | AxisOp::Rm(_)) if n.inputs.len() == 1 => {
                src = n.inputs[0]
            }
            _ => break n,
        }
    };
    let Some((x, x_scale)) = quantized_input(model, qnode)? else {
        return Ok(None);
    };
    let Some(mut product) = match_product::<i8>(model, id, |_| Some(()))? else {
        return Ok(None);
    };
    product.x = x;
    match concrete(model, product.x)? {
        Some(s) if s.iter().product::<usize>() == product.rows * product.k => {
            product.input_shape = s
        }
        _ => return Ok(None),
    }
    // → Cast(f32) → Mul(per-column constant).
    let Some(cast) = sole_consumer(model, OutletId::new(id, 0)) else {
        return Ok(None);
    };
    let cast_node = model.node(cast.node);
    if cast_node
        .op_as::<Cast>()
        .is_none_or(|c| c.to != f32::datum_type())
    {
        return Ok(None);
    }
    let Some(mul) = sole_consumer(model, OutletId::new(cast.node, 0)) else {
        return Ok(None);
    };
    let rank = product.output_shape.len();
    let Some((bin, other)) = binary_with(model, mul) else {
        return Ok(None);
    };
    if !bin.0.is::<Mul>() {
        return Ok(None);
    }
    let Some(scale) = per_last_axis(model, other, rank, product.n) else {
        return Ok(None);
    };
    if let Some(bad) = scale.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
        bail!(
            "rescale {:?}: a scale ({bad}) is not finite and positive",
            model.node(mul.node).name
        );
    }
    Ok(Some(Quantized {
        product,
        x_scale,
        scale,
        end: OutletId::new(mul.node, 0),
    }))
}

fn match_product<T: Datum + Copy>(
    model: &TypedModel,
    id: usize,
    einsum_of: impl Fn(&TypedNode) -> Option<()>,
) -> TractResult<Option<Product<T>>> {
    let node = model.node(id);
    let Some(einsum) = node.op_as::<EinSum>() else {
        return Ok(None);
    };
    if einsum_of(node).is_none() {
        return Ok(None);
    }
    let konst = |slot: usize| -> TractResult<Option<Arc<Tensor>>> {
        let fact = model.outlet_fact(node.inputs[slot])?;
        Ok(fact
            .konst
            .clone()
            .filter(|k| k.datum_type() == T::datum_type()))
    };
    let (w_slot, w) = match (konst(0)?, konst(1)?) {
        (None, Some(w)) => (1, w),
        (Some(w), None) => (0, w),
        _ => return Ok(None),
    };
    let x_slot = 1 - w_slot;
    // (Of any datum type: the integer product reads i8 and writes i32.)
    let shape = |o: OutletId| -> TractResult<Option<TVec<usize>>> {
        let fact = model.outlet_fact(o)?;
        Ok(fact
            .shape
            .as_concrete()
            .map(|s| s.iter().copied().collect()))
    };
    let (Some(x_shape), Some(y_shape)) =
        (shape(node.inputs[x_slot])?, shape(OutletId::new(id, 0))?)
    else {
        return Ok(None);
    };
    let (rx, ry, rw) = (x_shape.len(), y_shape.len(), w.rank());
    if rw < 2 || rx < 2 || ry < 1 {
        return Ok(None);
    }
    let contracted = rw - 1;
    if rx <= contracted {
        return Ok(None);
    }
    let lead = rx - contracted;
    // Axis roles. Contracted: x position lead + i ↔ W position wpos[i]; the output axis: W
    // position w_n ↔ the last output position; rows: x position a ↔ output position c, in
    // the same order on both sides. An axis of size 1 may be on one side only: tract's
    // declutter drops or adds the camera axis of a one-camera network that way
    // (`amk,kn->mn`, `mk,kn->amn`); it changes nothing in the dense rows × K → rows × N
    // layout the op reads and writes.
    let mut w_of_x = vec![usize::MAX; contracted];
    let mut w_n = None;
    let mut rows_xy: TVec<(usize, usize)> = tvec!();
    for axis in einsum.axes.iter_all_axes() {
        let (Ok(px), Ok(pw), Ok(py)) = (
            pos(axis, InOut::In(x_slot)),
            pos(axis, InOut::In(w_slot)),
            pos(axis, InOut::Out(0)),
        ) else {
            return Ok(None);
        };
        match (px, pw, py) {
            (Some(a), Some(b), None) if a >= lead => w_of_x[a - lead] = b,
            (None, Some(b), Some(c)) if c == ry - 1 && w_n.is_none() => w_n = Some(b),
            (Some(a), None, Some(c)) if a < lead && c < ry - 1 => rows_xy.push((a, c)),
            (Some(a), None, None) if a < lead && x_shape[a] == 1 => {}
            (None, None, Some(c)) if c < ry - 1 && y_shape[c] == 1 => {}
            _ => return Ok(None),
        }
    }
    let Some(w_n) = w_n else {
        return Ok(None);
    };
    if w_of_x.contains(&usize::MAX) {
        return Ok(None);
    }
    let n = w.shape()[w_n];
    rows_xy.sort_unstable();
    let in_order = rows_xy.windows(2).all(|p| p[0].1 < p[1].1);
    let rows_match = rows_xy.iter().all(|&(a, c)| x_shape[a] == y_shape[c]);
    let y_rows: usize = y_shape[..ry - 1].iter().product();
    let x_rows: usize = x_shape[..lead].iter().product();
    if y_shape[ry - 1] != n || !in_order || !rows_match || x_rows != y_rows {
        return Ok(None);
    }
    for (i, &b) in w_of_x.iter().enumerate() {
        if w.shape()[b] != x_shape[lead + i] {
            return Ok(None);
        }
    }
    let k: usize = x_shape[lead..].iter().product();
    let rows: usize = x_shape[..lead].iter().product();
    // W as a dense K × N matrix in x's order of the contracted axes.
    let w_plain = w.try_as_plain_ram()?;
    let wv = w_plain.as_slice::<T>()?;
    let strides: TVec<usize> = (0..rw)
        .map(|a| w.shape()[a + 1..].iter().product())
        .collect();
    let mut dense = vec![wv[0]; k * n];
    for kk in 0..k {
        let mut rem = kk;
        let mut off = 0;
        for i in (0..contracted).rev() {
            let d = x_shape[lead + i];
            off += (rem % d) * strides[w_of_x[i]];
            rem /= d;
        }
        for nn in 0..n {
            dense[kk * n + nn] = wv[off + nn * strides[w_n]];
        }
    }
    Ok(Some(Product {
        x: node.inputs[x_slot],
        input_shape: x_shape,
        output_shape: y_shape,
        rows,
        k,
        n,
        w: dense,
    }))
}

/// The values of a constant f32 tensor that broadcasts along the last of `rank` axes only
/// (shape `[1, …, 1, len]` or shorter), when it has `len` values.
pub(super) fn per_last_axis(
    model: &TypedModel,
    o: OutletId,
    rank: usize,
    len: usize,
) -> Option<Vec<f32>> {
    let k = model.outlet_fact(o).ok()?.konst.clone()?;
    let s = k.shape();
    let ok = k.datum_type() == f32::datum_type()
        && s.len() <= rank
        && s.last() == Some(&len)
        && s[..s.len() - 1].iter().all(|&d| d == 1);
    ok.then(|| {
        k.try_as_plain_ram()
            .ok()?
            .as_slice::<f32>()
            .ok()
            .map(<[f32]>::to_vec)
    })?
}

/// Replaces each constant-weight `EinSum` of a **decluttered** model — with the chain of
/// sole consumers that follows it: a bias Add (first only), Mul by a scalar, GELU, one
/// residual Add of a same-shape tensor — by [`NexoLinear`]. Returns the number of nodes
/// fused.
pub fn fused_linear(model: &mut TypedModel) -> TractResult<usize> {
    let mut fused = 0;
    let int8 = Int8Path::detect();
    for id in model.eval_order()? {
        // An f32 product, or the integer product of a quantized one (its chain then starts
        // after the rescale).
        let (p, start, quant) =
            if let Some(p) = match_product::<f32>(model, id, |n| plain_einsum(n).map(|_| ()))? {
                let start = OutletId::new(id, 0);
                (p, start, None)
            } else if let Some(q) = match_quantized(model, id)? {
                let Quantized {
                    product,
                    x_scale,
                    scale,
                    end,
                } = q;
                let Product {
                    x,
                    input_shape,
                    output_shape,
                    rows,
                    k,
                    n,
                    w,
                } = product;
                let p = Product {
                    x,
                    input_shape,
                    output_shape,
                    rows,
                    k,
                    n,
                    w: Vec::new(),
                };
                (p, end, Some((w, x_scale, scale)))
            } else {
                continue;
            };
        let rank = p.output_shape.len();
        let mut out = start;
        let (mut bias, mut steps, mut residual) = (None, TVec::<Step>::new(), None);
        while let Some(inlet) = sole_consumer(model, out) {
            let next = model.node(inlet.node);
            if concrete(model, OutletId::new(next.id, 0))?.as_deref() != Some(&p.output_shape[..]) {
                break;
            }
            if let Some((bin, other)) = binary_with(model, inlet) {
                let other_fact = model.outlet_fact(other)?;
                if bin.0.is::<Add>() {
                    let per_channel = per_last_axis(model, other, rank, p.n);
                    if let Some(b) = per_channel
                        .as_ref()
                        .filter(|_| bias.is_none() && steps.is_empty())
                    {
                        bias = Some(b.clone());
                    } else if let Some(b) = per_channel {
                        // A bias after another step (a residual sum of partial products):
                        // added where the graph adds it.
                        steps.push(Step::Bias(b.into()));
                    } else if residual.is_none()
                        && other_fact.konst.is_none()
                        && concrete(model, other)?.as_deref() == Some(&p.output_shape[..])
                    {
                        residual = Some(other);
                        steps.push(Step::Residual);
                    } else {
                        break;
                    }
                } else if bin.0.is::<Mul>() {
                    match super::passes::scalar(model, other) {
                        Some(s) => steps.push(Step::Scale(s)),
                        None => break,
                    }
                } else {
                    break;
                }
            } else if next
                .op_as::<ElementWiseOp>()
                .is_some_and(|e| e.0.is::<GeluExact>() && e.1.is_none())
            {
                steps.push(Step::Gelu);
            } else {
                break;
            }
            out = OutletId::new(next.id, 0);
        }
        let packing = |e| format_err!("packing {}: {e}", model.node(id).name);
        let (k, n) = (p.k, p.n);
        let weights = match quant {
            None => {
                Weights::F32(LinearWeights::from_kn(&p.w, k, n, bias.as_deref()).map_err(packing)?)
            }
            // The integer kernels where the CPU has SIMD ones; elsewhere the f32 kernels on
            // the same weights (`w · sw`, reported as `int8_kernel: none`) rather than a
            // scalar integer loop several times slower than f32.
            Some((w, x_scale, scale)) if int8.is_fast() => Weights::Int8(
                QuantWeights::new(
                    k,
                    n,
                    |kk, nn| w[kk * n + nn],
                    x_scale,
                    &scale,
                    bias.as_deref(),
                )
                .map_err(packing)?,
            ),
            Some((w, x_scale, scale)) => Weights::F32(
                LinearWeights::new(
                    k,
                    n,
                    |kk, nn| w[kk * n + nn] as f32 * (scale[nn] * x_scale),
                    bias.as_deref(),
                )
                .map_err(packing)?,
            ),
        };
        let op = NexoLinear {
            input_shape: p.input_shape,
            output_shape: p.output_shape,
            rows: p.rows,
            weights: Arc::new(weights),
            norm: None,
            steps,
        };
        let mut patch = TypedModelPatch::default();
        let mut inputs = tvec![patch.tap_model(model, p.x)?];
        if let Some(r) = residual {
            inputs.push(patch.tap_model(model, r)?);
        }
        let name = format!("{}.nexo_linear", model.node(out.node).name);
        let wired = patch.wire_node(name, op, &inputs)?;
        patch.shunt_outside(model, out, wired[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok(fused)
}

/// The `NexoLinear` nodes of `model` that run on integer kernels.
pub fn int8_linears(model: &TypedModel) -> usize {
    linears(model)
        .filter(|o| matches!(*o.weights, Weights::Int8(_)))
        .count()
}

/// Every linear layer of `model`: the `NexoLinear` nodes and the layers of each
/// [`super::linear_group::NexoLinearGroup`].
pub fn linears(model: &TypedModel) -> impl Iterator<Item = &NexoLinear> {
    model
        .nodes()
        .iter()
        .filter_map(|n| n.op_as::<NexoLinear>())
        .chain(super::linear_group::group_parts(model))
}

/// Of [`int8_linears`], those whose weights all fit 7 bits (AVX2 multiplies u8 activations
/// against them: `python/quantize.py --weight-bits 7`).
pub fn int8_narrow_linears(model: &TypedModel) -> usize {
    linears(model)
        .filter(|o| matches!(&*o.weights, Weights::Int8(w) if w.is_narrow()))
        .count()
}

/// A layer norm chain `LayerNorm(last axis) [→ Mul(γ)] [→ Add(β)]` ending at `end`.
pub(super) struct NormChain {
    pub(super) input: OutletId,
    pub(super) norm: LayerNorm,
}

pub(super) fn match_norm(
    model: &TypedModel,
    end: OutletId,
    k: usize,
) -> TractResult<Option<NormChain>> {
    let mut at = end;
    let (mut gamma, mut beta) = (None, None);
    // Walk back over the affine part, each node consumed only by the next.
    for _ in 0..2 {
        let node = model.node(at.node);
        let Some(bin) = node.op_as::<TypedBinOp>() else {
            break;
        };
        if bin.1.is_some() || node.inputs.len() != 2 {
            return Ok(None);
        }
        let rank = model.outlet_fact(at)?.rank();
        let (vals, other) = match (
            per_last_axis(model, node.inputs[1], rank, k),
            per_last_axis(model, node.inputs[0], rank, k),
        ) {
            (Some(v), None) => (v, node.inputs[0]),
            (None, Some(v)) => (v, node.inputs[1]),
            _ => return Ok(None),
        };
        if bin.0.is::<Add>() && beta.is_none() && gamma.is_none() {
            beta = Some(vals);
        } else if bin.0.is::<Mul>() && gamma.is_none() {
            gamma = Some(vals);
        } else {
            return Ok(None);
        }
        // Inside the chain each output feeds only the next node; the layer norm's own output
        // may feed others too (it stays for them).
        if model.node(other.node).op_as::<TractLayerNorm>().is_none()
            && sole_consumer(model, other).is_none()
        {
            return Ok(None);
        }
        at = other;
    }
    let node = model.node(at.node);
    let Some(ln) = node.op_as::<TractLayerNorm>() else {
        return Ok(None);
    };
    let rank = model.outlet_fact(at)?.rank();
    if node.inputs.len() != 1 || ln.axis + 1 != rank || ln.eps.len() != 1 {
        return Ok(None);
    }
    let Some(shape) = concrete(model, node.inputs[0])? else {
        return Ok(None);
    };
    if shape.last() != Some(&k) || k > MAX_NORM_LEN {
        return Ok(None);
    }
    Ok(Some(NormChain {
        input: node.inputs[0],
        norm: LayerNorm {
            eps: ln.eps.cast_to_scalar::<f32>()?,
            gamma,
            beta,
        },
    }))
}

/// Moves each layer norm (with its affine Mul and Add) whose every consumer is a
/// [`NexoLinear`] without a prologue, reading it over its whole last axis, into those ops'
/// prologue; they then read the norm's input. The norm's nodes stay only if something else
/// uses them. Returns the number of `NexoLinear` nodes given a prologue.
pub fn fused_layer_norm(model: &mut TypedModel) -> TractResult<usize> {
    let mut fused = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some(op) = node.op_as::<NexoLinear>() else {
            continue;
        };
        if op.norm.is_some() || op.input_shape.len() < 2 {
            continue;
        }
        let x = node.inputs[0];
        let k = op.weights.k();
        // The contracted axes must be exactly the normalized one.
        if op.input_shape.last() != Some(&k) || model.outputs.contains(&x) {
            continue;
        }
        let all_linear = model.outlet_successors(x).iter().all(|s| {
            s.slot == 0
                && model
                    .node(s.node)
                    .op_as::<NexoLinear>()
                    .is_some_and(|o| o.norm.is_none() && o.input_shape.last() == Some(&k))
        });
        if !all_linear {
            continue;
        }
        let Some(chain) = match_norm(model, x, k)? else {
            continue;
        };
        let mut new = op.clone();
        new.norm = Some(chain.norm);
        let mut patch = TypedModelPatch::default();
        let mut inputs = tvec![patch.tap_model(model, chain.input)?];
        if let Some(r) = node.inputs.get(1) {
            inputs.push(patch.tap_model(model, *r)?);
        }
        let wired = patch.wire_node(format!("{}.nexo_norm", node.name), new, &inputs)?;
        patch.shunt_outside(model, OutletId::new(id, 0), wired[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok(fused)
}

/// A linear layer as tract declutters an ONNX one: `EinSum("amk,kn->amn")` of x `[a, m, k]`
/// and constant W `[k, n]` (row-major `weights`), then the chain of `steps` (a bias Add
/// first when `bias` is given; `Residual` adds a second input `r`), optionally after
/// `LayerNorm → Mul(γ) → Add(β)`. What [`fused_linear`] and [`fused_layer_norm`] match, and
/// the reference the op is tested and benchmarked against.
pub fn reference_subgraph(
    shape: &[usize],
    weights: &[f32],
    bias: Option<&[f32]>,
    norm: Option<&LayerNorm>,
    steps: &[Step],
) -> TractResult<TypedModel> {
    use tract_onnx::tract_core::ops::einsum::EinSum;
    use tract_onnx::tract_core::ops::math::{add, mul};
    ensure!(shape.len() == 3, "shape {shape:?}: [a, m, k]");
    let k = shape[2];
    ensure!(
        weights.len().is_multiple_of(k),
        "{} weights for k = {k}",
        weights.len()
    );
    let n = weights.len() / k;
    let mut m = TypedModel::default();
    let mut x = m.add_source("x", f32::fact(shape))?;
    if let Some(norm) = norm {
        let eps = tensor0(norm.eps).into_arc_tensor();
        x = m.wire_node("ln", TractLayerNorm { axis: 2, eps }, &[x])?[0];
        if let Some(g) = &norm.gamma {
            let g = m.add_const("gamma", Tensor::from_shape(&[1, 1, k], g)?)?;
            x = m.wire_node("ln.gamma", mul(), &[x, g])?[0];
        }
        if let Some(b) = &norm.beta {
            let b = m.add_const("beta", Tensor::from_shape(&[1, 1, k], b)?)?;
            x = m.wire_node("ln.beta", add(), &[x, b])?[0];
        }
    }
    let w = m.add_const("w", Tensor::from_shape(&[k, n], weights)?)?;
    let op = EinSum::new("amk,kn->amn".parse()?, f32::datum_type());
    let mut y = m.wire_node("linear", op, &[x, w])?[0];
    if let Some(b) = bias {
        let b = m.add_const("bias", Tensor::from_shape(&[1, 1, n], b)?)?;
        y = m.wire_node("linear.bias", add(), &[y, b])?[0];
    }
    for (i, step) in steps.iter().enumerate() {
        y = match step {
            Step::Bias(b) => {
                let b = m.add_const(format!("bias{i}"), Tensor::from_shape(&[1, 1, n], b)?)?;
                m.wire_node(format!("step{i}"), add(), &[y, b])?[0]
            }
            Step::Scale(s) => {
                let s = m.add_const(format!("scale{i}"), tensor3(&[[[*s]]]))?;
                m.wire_node(format!("step{i}"), mul(), &[y, s])?[0]
            }
            Step::Gelu => m.wire_node(
                format!("step{i}"),
                ElementWiseOp(Box::new(GeluExact {}), None),
                &[y],
            )?[0],
            Step::Residual => {
                let r = m.add_source("r", f32::fact([shape[0], shape[1], n]))?;
                m.wire_node(format!("step{i}"), add(), &[r, y])?[0]
            }
        };
    }
    m.select_output_outlets(&[y])?;
    Ok(m)
}
