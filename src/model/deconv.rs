//! `NexoDeconv`: a transposed convolution whose kernel equals its stride (the depth head's
//! four ×2 upsamplings), with the skip additions and ReLU after it, as one tract op.
//!
//! tract plans such a `Deconv` as a packing pass, a matmul into a `[N, O·kh·kw, H·W]`
//! column tensor and a `DeconvSum` that scatters it onto the bias; the Adds and the ReLU
//! that follow are further passes over the upsampled (4× larger) tensor. Here each image is
//! the 1×1 kernel ([`crate::kernels::pointwise`]) into per-thread scratch and one scatter
//! that adds the bias, the skips and the ReLU while writing ([`crate::kernels::deconv`]);
//! images are the tasks of the worker pool. Same arithmetic as tract's: bitwise equal.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::cnn::{Deconv, KernelFormat};
use tract_onnx::tract_core::ops::math::{Add, Max};
use tract_onnx::tract_core::ops::nn::DataFormat;

use super::passes::{concrete, sole_consumer};
use crate::kernels::deconv::{scatter, DeconvStep};
use crate::kernels::pointwise::{pointwise, PointwiseWeights};
use crate::kernels::workers::par_chunks_with_slots_try;

/// `x[N, C, H, W] → y[N, O, H·kh, W·kw]`, then the steps (each `Add` reads one more input).
#[derive(Debug, Clone, PartialEq)]
pub struct NexoDeconv {
    pub input_shape: [usize; 4],
    pub kernel: [usize; 2],
    pub outputs: usize,
    /// `O·kh·kw × C`, row `(o·kh + a)·kw + b`.
    pub weights: Arc<PointwiseWeights>,
    pub bias: Arc<Vec<f32>>,
    pub steps: TVec<DeconvStep>,
}

// Weights and bias are finite model constants (never NaN), so equality is an equivalence.
impl Eq for NexoDeconv {}

impl NexoDeconv {
    pub fn output_shape(&self) -> [usize; 4] {
        let [n, _, h, w] = self.input_shape;
        [n, self.outputs, h * self.kernel[0], w * self.kernel[1]]
    }

    fn extra_inputs(&self) -> usize {
        self.steps
            .iter()
            .filter(|s| matches!(s, DeconvStep::Add(_)))
            .count()
    }

    /// Floats of one image's column scratch.
    pub fn scratch_len(&self) -> usize {
        let [_, _, h, w] = self.input_shape;
        self.weights.outputs() * h * w
    }

    /// Runs the op with one scratch per thread of the current pool (no allocation besides
    /// the output tensor).
    pub fn run(&self, inputs: &[TValue], cols: &mut [Vec<f32>]) -> TractResult<TVec<TValue>> {
        ensure!(
            inputs.len() == 1 + self.extra_inputs(),
            "NexoDeconv: {} inputs",
            inputs.len()
        );
        ensure!(
            inputs[0].datum_type() == f32::datum_type() && inputs[0].shape() == self.input_shape,
            "NexoDeconv: input {:?} {:?}, expected f32 {:?}",
            inputs[0].datum_type(),
            inputs[0].shape(),
            self.input_shape
        );
        let out_shape = self.output_shape();
        for e in &inputs[1..] {
            ensure!(
                e.datum_type() == f32::datum_type() && e.shape() == out_shape,
                "NexoDeconv: extra input {:?}, expected {:?}",
                e.shape(),
                out_shape
            );
        }
        ensure!(
            cols.iter().all(|c| c.len() == self.scratch_len()),
            "NexoDeconv: scratch of another size than {}",
            self.scratch_len()
        );
        let x = inputs[0].try_as_plain_ram()?.as_slice::<f32>()?;
        let mut extras: TVec<&[f32]> = tvec![];
        for e in &inputs[1..] {
            extras.push(e.try_as_plain_ram()?.as_slice::<f32>()?);
        }
        let [_, c, h, w] = self.input_shape;
        let image_out: usize = out_shape[1..].iter().product();
        let mut output = crate::kernels::output_for_overwrite(&out_shape)?;
        {
            let mut plain = output.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            let all = par_chunks_with_slots_try(out, image_out, cols, &|i, ys, cols| {
                let xs = &x[i * c * h * w..(i + 1) * c * h * w];
                pointwise(&self.weights, xs, h * w, cols)?;
                let ex: TVec<&[f32]> = extras
                    .iter()
                    .map(|e| &e[i * image_out..(i + 1) * image_out])
                    .collect();
                scatter(cols, &self.bias, [h, w], self.kernel, &self.steps, &ex, ys);
                Ok::<(), crate::kernels::pointwise::PointwiseError>(())
            })
            .map_err(|e| format_err!("NexoDeconv: {e}"))?;
            ensure!(all, "NexoDeconv: an image's buffers did not fit");
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

/// Most `Add` steps an op takes (the head has at most two).
const MAX_ADDS: usize = 4;

impl Op for NexoDeconv {
    fn name(&self) -> StaticName {
        "NexoDeconv".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{} → {} channels, kernel = stride {:?}, {:?} → {:?}, then {:?}",
            self.input_shape[1],
            self.outputs,
            self.kernel,
            &self.input_shape[2..],
            &self.output_shape()[2..],
            self.steps
        )])
    }

    op_as_typed_op!();
}

impl TypedOp for NexoDeconv {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(
            inputs.len() == 1 + self.extra_inputs(),
            "{} inputs",
            inputs.len()
        );
        super::pointwise::check_single_input(&inputs[..1], &self.input_shape)?;
        for e in &inputs[1..] {
            super::pointwise::check_single_input(&[e], &self.output_shape())?;
        }
        Ok(tvec!(f32::fact(self.output_shape())))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let [n, c, h, w] = self.input_shape;
        let fma = n * h * w * c * self.weights.outputs();
        Ok(tvec!((Cost::FMA(f32::datum_type()), fma.into())))
    }

    as_op!();
}

impl super::thread_scratch::ThreadScratch for NexoDeconv {
    type Scratch = Vec<f32>;

    fn thread_scratch(&self) -> Vec<f32> {
        vec![0.0; self.scratch_len()]
    }

    fn run_with(&self, inputs: &[TValue], scratch: &mut [Vec<f32>]) -> TractResult<TVec<TValue>> {
        self.run(inputs, scratch)
    }
}

impl EvalOp for NexoDeconv {
    op_out_of_plan!();

    /// Out of a plan (constant folding, tests): scratch for this one call.
    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        super::thread_scratch::eval_once(self, &inputs)
    }

    fn state(&self, _ctx: &EvalContext) -> TractResult<Option<Box<dyn OpState>>> {
        super::thread_scratch::state(self)
    }
}

/// Replaces each f32 `Deconv` of a **decluttered** model that is 2-D, NCHW, of one group,
/// with a kernel equal to its stride (no dilation, padding or adjustment) and constant
/// weights and bias — with the chain of sole consumers after it: Adds of same-shape tensors
/// and `Max(·, 0)` — by [`NexoDeconv`]. Returns the number replaced.
pub fn fused_deconv(model: &mut TypedModel) -> TractResult<usize> {
    let mut fused = 0;
    for id in model.eval_order()? {
        let Some(op) = match_deconv(model, id)? else {
            continue;
        };
        let node = model.node(id);
        let shape = op.output_shape();
        let mut op = op;
        let mut out = OutletId::new(id, 0);
        let mut extra = tvec![];
        while let Some(inlet) = sole_consumer(model, out) {
            let next = model.node(inlet.node);
            let Some(bin) = next.op_as::<TypedBinOp>() else {
                break;
            };
            if bin.1.is_some() || next.inputs.len() != 2 {
                break;
            }
            let other = next.inputs[1 - inlet.slot];
            if concrete(model, OutletId::new(next.id, 0))?.as_deref() != Some(&shape[..]) {
                break;
            }
            let fact = model.outlet_fact(other)?;
            if bin.0.is::<Add>()
                && fact.konst.is_none()
                && concrete(model, other)?.as_deref() == Some(&shape[..])
                && extra.len() < MAX_ADDS
            {
                op.steps.push(DeconvStep::Add(extra.len()));
                extra.push(other);
            } else if bin.0.is::<Max>()
                && fact
                    .konst
                    .as_ref()
                    .is_some_and(|k| k.len() == 1 && k.cast_to_scalar::<f32>().ok() == Some(0.0))
            {
                op.steps.push(DeconvStep::Relu);
            } else {
                break;
            }
            out = OutletId::new(next.id, 0);
        }
        let mut patch = TypedModelPatch::default();
        let mut inputs = tvec![patch.tap_model(model, node.inputs[0])?];
        for e in extra {
            inputs.push(patch.tap_model(model, e)?);
        }
        let name = format!("{}.nexo_deconv", model.node(out.node).name);
        let wired = patch.wire_node(name, op, &inputs)?;
        patch.shunt_outside(model, out, wired[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok(fused)
}

/// A `Deconv` node both transposed-convolution passes can take: 2-D, NCHW, one group, OIHW
/// weights, no dilation or adjustment, a concrete input, f32 constant weights and bias
/// (OIHW: tract-onnx regroups ONNX's [C_in, C_out, kh, kw] weights to [C_out, C_in, kh, kw],
/// checked here against the spec's channels). Each pass adds its own conditions.
pub(super) struct DeconvNode<'a> {
    pub deconv: &'a Deconv,
    pub input: [usize; 4],
    pub weights: Arc<Tensor>,
    pub bias: Arc<Tensor>,
}

pub(super) fn deconv_node(model: &TypedModel, id: usize) -> TractResult<Option<DeconvNode<'_>>> {
    let node = model.node(id);
    let Some(deconv) = node.op_as::<Deconv>() else {
        return Ok(None);
    };
    let spec = &deconv.pool_spec;
    if deconv.group != 1
        || deconv.kernel_format != KernelFormat::OIHW
        || spec.data_format != DataFormat::NCHW
        || spec.kernel_shape.len() != 2
        || node.inputs.len() != 3
        || deconv.adjustments.iter().any(|&a| a != 0)
        || spec.dilations().iter().any(|&d| d != 1)
    {
        return Ok(None);
    }
    let Some(&[n, c, h, w]) = concrete(model, node.inputs[0])?.as_deref() else {
        return Ok(None);
    };
    let (wk, b) = (
        model.outlet_fact(node.inputs[1])?.konst.clone(),
        model.outlet_fact(node.inputs[2])?.konst.clone(),
    );
    let (Some(weights), Some(bias)) = (wk, b) else {
        return Ok(None);
    };
    let (o, kh, kw) = (
        spec.output_channels,
        spec.kernel_shape[0],
        spec.kernel_shape[1],
    );
    if spec.input_channels != c
        || weights.datum_type() != f32::datum_type()
        || weights.shape() != [o, c, kh, kw]
        || bias.datum_type() != f32::datum_type()
        || bias.len() != o
    {
        return Ok(None);
    }
    Ok(Some(DeconvNode {
        deconv,
        input: [n, c, h, w],
        weights,
        bias,
    }))
}

fn match_deconv(model: &TypedModel, id: usize) -> TractResult<Option<NexoDeconv>> {
    let Some(DeconvNode {
        deconv,
        input: [n, c, h, w],
        weights: wk,
        bias: b,
    }) = deconv_node(model, id)?
    else {
        return Ok(None);
    };
    let node = model.node(id);
    let spec = &deconv.pool_spec;
    if (0..2)
        .any(|a| spec.kernel_shape[a] != spec.strides()[a] || !spec.padding.valid_dim(a, false))
    {
        return Ok(None);
    }
    let (kh, kw) = (spec.kernel_shape[0], spec.kernel_shape[1]);
    let o = spec.output_channels;
    let op = NexoDeconv {
        input_shape: [n, c, h, w],
        kernel: [kh, kw],
        outputs: o,
        weights: Arc::new(
            PointwiseWeights::new(
                &{
                    let wv = wk.try_as_plain_ram()?;
                    let wv = wv.as_slice::<f32>()?;
                    // Row (o·kh + a)·kw + b, column c.
                    let mut m = vec![0f32; o * kh * kw * c];
                    for ci in 0..c {
                        for oo in 0..o {
                            for t in 0..kh * kw {
                                m[(oo * kh * kw + t) * c + ci] = wv[(oo * c + ci) * kh * kw + t];
                            }
                        }
                    }
                    m
                },
                o * kh * kw,
                c,
                None,
            )
            .map_err(|e| format_err!("packing {}: {e}", node.name))?,
        ),
        bias: Arc::new(
            b.cast_to::<f32>()?
                .try_as_plain_ram()?
                .as_slice::<f32>()?
                .to_vec(),
        ),
        steps: tvec![],
    };
    if concrete(model, OutletId::new(id, 0))?.as_deref() != Some(&op.output_shape()[..]) {
        return Ok(None);
    }
    Ok(Some(op))
}

/// A transposed convolution as tract loads an ONNX `ConvTranspose` with kernel = stride:
/// `Deconv(x[N, C, H, W], W[O, C, kh, kw], b[O])`, then `Add(·, skip)` and `Max(·, 0)` for
/// `skip` and `relu`. What [`fused_deconv`] matches, and the reference it is tested
/// against.
pub fn reference_subgraph(
    x: [usize; 4],
    weights: &Tensor,
    bias: &[f32],
    skip: bool,
    relu: bool,
) -> TractResult<TypedModel> {
    use tract_onnx::tract_core::ops::cnn::{PaddingSpec, PoolSpec};
    use tract_onnx::tract_core::ops::math::{add, max};
    let s = weights.shape();
    ensure!(
        s.len() == 4 && s[1] == x[1],
        "weights {s:?} for input {x:?}"
    );
    let (o, kh, kw) = (s[0], s[2], s[3]);
    let spec = PoolSpec::new(
        DataFormat::NCHW,
        tvec![kh, kw],
        PaddingSpec::Valid,
        None,
        Some(tvec![kh, kw]),
        x[1],
        o,
    );
    let mut m = TypedModel::default();
    let input = m.add_source("x", f32::fact(x))?;
    let w = m.add_const("w", weights.clone())?;
    let b = m.add_const("b", Tensor::from_shape(&[o], bias)?)?;
    let op = Deconv::new(spec, KernelFormat::OIHW, tvec![0, 0], 1);
    let mut y = m.wire_node("deconv", op, &[input, w, b])?[0];
    let out = [x[0], o, x[2] * kh, x[3] * kw];
    if skip {
        let sk = m.add_source("skip", f32::fact(out))?;
        y = m.wire_node("add_skip", add(), &[y, sk])?[0];
    }
    if relu {
        let z = m.add_const("zero", tensor4(&[[[[0f32]]]]))?;
        y = m.wire_node("relu", max(), &[y, z])?[0];
    }
    m.select_output_outlets(&[y])?;
    Ok(m)
}
