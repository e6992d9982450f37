//! `NexoConvInt8`: the quantized convolution `python/quantize.py` writes for the encoder's
//! stems — `QuantizeLinear(x) → ConvInteger(·, W int8) → Cast(f32) → Mul(sx·sw) → Add(b)`,
//! as tract declutters it (a 1×1 one as an integer EinSum) — as one tract op. Each image
//! is unfolded one band of output rows at a time into u8 quads — a 1×1 band packed from
//! the image in place; else from the image quantized once into bytes, where the kernels
//! have the fused unfold (AVX-512, AVX2), else by [`crate::kernels::unfold::unfold_rows`]
//! (as [`super::conv::NexoConv`] does) and quantizing the band while it is in the L2 cache
//! — and the integer kernel
//! ([`crate::kernels::conv_int8`]) multiplies it and writes the rescaled, biased output.
//! No int8 tensor in memory, no standalone quantization, Cast, Mul or Add node: tract ran
//! them as four passes over the stems' maps (14 ms of a frame on Zen 5, `QuantizeLinearI8`
//! alone 5.7 ms), beside its im2col and matmul.
//!
//! Rounding: the sums are exact integers and the epilogue tract's two f32 roundings, so the
//! op gives tract's bits (the whole int8 network is compared with and without it).
//!
//! Where the CPU has no SIMD integer kernel for it, the pass puts the f32
//! [`super::conv::NexoConv`] on the same weights (`w · sw`, the activations unquantized) in
//! its place, as the linear layers do: never the portable integer loop, which would be
//! slower than the f32 network (`int8_convs` counts only the integer ones).

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cast::Cast;
use tract_onnx::tract_core::ops::cnn::conv::KernelFormat;
use tract_onnx::tract_core::ops::cnn::Conv;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::math::{Add, Mul};
use tract_onnx::tract_core::ops::nn::DataFormat;

use super::conv::NexoConv;
use super::passes::{
    binary_with, concrete, plain_quant_params, pointwise_axes, quantized_input, sole_consumer,
};
use crate::kernels::conv_int8::{
    fused_unfold, pack, pack_rows, product, quantize_plane, unfold_pack, ConvQuantWeights,
};
use crate::kernels::linear_int8::Int8Path;
use crate::kernels::pointwise::PointwiseWeights;
use crate::kernels::unfold::{unfold_rows, Window};
use crate::kernels::workers::par_chunks_with_slots_try;

/// `[N, C, H, W]` f32 → `[N, O, OH, OW]` f32 through int8.
#[derive(Debug, Clone, PartialEq)]
pub struct NexoConvInt8 {
    pub batch: usize,
    pub channels: usize,
    pub window: Window,
    pub weights: Arc<ConvQuantWeights>,
}

// The weights are finite model constants (checked at construction), so equality is an
// equivalence.
impl Eq for NexoConvInt8 {}

/// One thread's scratch: the quantized image (where the kernels unfold from it), the
/// unfolded band (where they do not) and the band's quads.
#[derive(Debug, Clone)]
pub struct Scratch {
    plane: Vec<u8>,
    cols: Vec<f32>,
    quads: Vec<u32>,
}

impl NexoConvInt8 {
    fn input_shape(&self) -> [usize; 4] {
        let [h, w] = self.window.input;
        [self.batch, self.channels, h, w]
    }

    pub fn output_shape(&self) -> [usize; 4] {
        let [oh, ow] = self.window.output;
        [self.batch, self.weights.outputs(), oh, ow]
    }

    fn band_rows(&self) -> usize {
        super::conv::band_rows(&self.window)
    }

    /// A 1×1 window without stride or padding: the band is packed from the image in place,
    /// nothing unfolded.
    fn pointwise(&self) -> bool {
        let w = &self.window;
        w.kernel == [1, 1] && w.stride == [1, 1] && w.pad == [0, 0] && w.output == w.input
    }

    fn scratch(&self) -> Scratch {
        let n = self.band_rows() * self.window.output[1];
        let pointwise = self.pointwise();
        let fused = !pointwise && fused_unfold(&self.window);
        let [h, w] = self.window.input;
        let unfolded = !pointwise && !fused;
        Scratch {
            plane: vec![0; if fused { self.channels * h * w } else { 0 }],
            cols: vec![
                0.0;
                if unfolded {
                    self.weights.inputs() * n
                } else {
                    0
                }
            ],
            quads: vec![0; self.weights.groups() * n],
        }
    }

    /// Runs the op with one scratch per thread of the current worker pool, one task per
    /// image (no allocation besides the output tensor).
    pub fn run(&self, input: &TValue, scratch: &mut [Scratch]) -> TractResult<TVec<TValue>> {
        ensure!(
            input.datum_type() == f32::datum_type() && input.shape() == self.input_shape(),
            "NexoConvInt8: input {:?} {:?}, expected f32 {:?}",
            input.datum_type(),
            input.shape(),
            self.input_shape()
        );
        let want = self.scratch();
        ensure!(
            scratch.iter().all(|s| s.plane.len() == want.plane.len()
                && s.cols.len() == want.cols.len()
                && s.quads.len() == want.quads.len()),
            "NexoConvInt8: scratch of another size"
        );
        let x = input.try_as_plain_ram()?.as_slice::<f32>()?;
        let [h, w] = self.window.input;
        let [oh, ow] = self.window.output;
        let (c, p, o) = (self.channels, self.window.pixels(), self.weights.outputs());
        let (band, groups) = (self.band_rows(), self.weights.groups());
        let path = Int8Path::detect();
        let pointwise = self.pointwise();
        let fused = !pointwise && fused_unfold(&self.window);
        let mut output = crate::kernels::output_for_overwrite(&self.output_shape())?;
        {
            let mut plain = output.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            let all = par_chunks_with_slots_try(out, o * p, scratch, &|i, ys, s| {
                let xs = &x[i * c * h * w..(i + 1) * c * h * w];
                if fused && quantize_plane(&self.weights, xs, &mut s.plane).is_err() {
                    return Err(());
                }
                for oy in (0..oh).step_by(band) {
                    let rows = oy..(oy + band).min(oh);
                    let n = rows.len() * ow;
                    let quads = &mut s.quads[..groups * n];
                    // A 1×1 band in place; else from the quantized plane where the
                    // kernels have it, else unfold, then quantize.
                    let packed = if pointwise {
                        pack_rows(&self.weights, &xs[oy * ow..], n, p, quads).is_ok()
                    } else if fused {
                        unfold_pack(&self.weights, &s.plane, c, &self.window, rows, quads)
                            .is_ok_and(|ran| ran)
                    } else {
                        let cols = &mut s.cols[..c * self.window.taps() * n];
                        unfold_rows(xs, c, &self.window, rows, cols).is_ok()
                            && pack(&self.weights, cols, n, quads).is_ok()
                    };
                    let ok = packed
                        && product(&self.weights, path, quads, n, &mut ys[oy * ow..], p).is_ok();
                    if !ok {
                        return Err(());
                    }
                }
                Ok(())
            })
            .map_err(|e| format_err!("NexoConvInt8: {e}"))?;
            ensure!(all, "NexoConvInt8: an image's buffers did not fit");
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl Op for NexoConvInt8 {
    fn name(&self) -> StaticName {
        "NexoConvInt8".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let w = &self.window;
        Ok(vec![format!(
            "{} → {} channels, kernel {:?}, stride {:?}, pad {:?}, {:?} → {:?}, {} kernel",
            self.channels,
            self.weights.outputs(),
            w.kernel,
            w.stride,
            w.pad,
            w.input,
            w.output,
            self.weights.path_for(Int8Path::detect()).name()
        )])
    }

    op_as_typed_op!();
}

impl TypedOp for NexoConvInt8 {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        super::pointwise::check_single_input(inputs, &self.input_shape())?;
        Ok(tvec!(f32::fact(self.output_shape())))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let macs =
            self.batch * self.weights.outputs() * self.weights.inputs() * self.window.pixels();
        Ok(tvec!((Cost::FMA(i32::datum_type()), macs.into())))
    }

    as_op!();
}

impl super::thread_scratch::ThreadScratch for NexoConvInt8 {
    type Scratch = Scratch;

    fn thread_scratch(&self) -> Scratch {
        NexoConvInt8::scratch(self)
    }

    fn run_with(&self, inputs: &[TValue], scratch: &mut [Scratch]) -> TractResult<TVec<TValue>> {
        ensure!(inputs.len() == 1, "{} inputs", inputs.len());
        self.run(&inputs[0], scratch)
    }
}

impl EvalOp for NexoConvInt8 {
    op_out_of_plan!();

    /// Out of a plan (constant folding, tests): scratch for this one call.
    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        super::thread_scratch::eval_once(self, &inputs)
    }

    fn state(&self, _ctx: &EvalContext) -> TractResult<Option<Box<dyn OpState>>> {
        super::thread_scratch::state(self)
    }
}

/// The quantized convolution found at an integer `Conv` node: its f32 input (before the
/// quantization), the op, and the outlet it replaces (the bias Add, or the Mul).
pub(super) struct Found {
    pub x: OutletId,
    pub batch: usize,
    pub channels: usize,
    pub window: Window,
    /// Padding after the image, per axis (the window's `pad` is the one before).
    pub pad_after: [usize; 2],
    pub weights: ConvQuantWeights,
    pub end: OutletId,
}

/// A constant of O values along axis 1 of an NCHW tensor (`[1, O, 1, 1]`, `[O, 1, 1]`).
fn per_channel(model: &TypedModel, outlet: OutletId, o: usize) -> Option<Vec<f32>> {
    let k = model.outlet_fact(outlet).ok()?.konst.clone()?;
    let shape = k.shape();
    let ok = k.len() == o
        && k.datum_type() == f32::datum_type()
        && (shape == [1, o, 1, 1] || shape == [o, 1, 1]);
    ok.then(|| {
        k.try_as_plain_ram()
            .ok()?
            .as_slice::<f32>()
            .ok()
            .map(|s| s.to_vec())
    })?
}

/// The integer product at a node: an integer `Conv`, or the `EinSum` tract declutters a
/// 1×1 one into (`NIHW,OI->NOHW`, no padding, stride 1). Its f32 input before the
/// quantization and tract's multiplier of it, the input's shape, the window, the padding
/// after the image and the int8 weights (OIHW).
struct Source {
    x: OutletId,
    x_scale: f32,
    shape: [usize; 4],
    window: Window,
    pad_after: [usize; 2],
    weights: Arc<Tensor>,
}

fn conv_source(model: &TypedModel, node: &TypedNode) -> TractResult<Option<Source>> {
    let Some(conv) = node.op_as::<Conv>() else {
        return Ok(None);
    };
    let spec = &conv.pool_spec;
    if conv.q_params != Some(i32::datum_type())
        || conv.group != 1
        || conv.kernel_fmt != KernelFormat::OIHW
        || spec.data_format != DataFormat::NCHW
        || spec.kernel_shape.len() != 2
        || spec.dilations().iter().any(|&d| d != 1)
        || node.inputs.len() != 9
    {
        return Ok(None);
    }
    if !plain_quant_params(model, &node.inputs[2..]) {
        return Ok(None);
    }
    // x → QuantizeLinearI8 (zero point 0) → this Conv.
    let Some((x, x_scale)) = quantized_input(model, model.node(node.inputs[0].node))? else {
        return Ok(None);
    };
    let Some(xs) = concrete(model, x)? else {
        return Ok(None);
    };
    let Some(w) = model.outlet_fact(node.inputs[1])?.konst.clone() else {
        return Ok(None);
    };
    let [n, c, h, wd] = xs[..] else {
        return Ok(None);
    };
    let (kh, kw) = (spec.kernel_shape[0], spec.kernel_shape[1]);
    let o = spec.output_channels;
    if w.datum_type() != i8::datum_type() || w.shape() != [o, c, kh, kw] || spec.input_channels != c
    {
        return Ok(None);
    }
    let pads = spec.computed_padding(&[h, wd]);
    Ok(Some(Source {
        x,
        x_scale,
        shape: [n, c, h, wd],
        window: Window {
            kernel: [kh, kw],
            stride: [spec.stride(0), spec.stride(1)],
            pad: [pads[0].pad_before, pads[1].pad_before],
            input: [h, wd],
            output: [pads[0].convoluted, pads[1].convoluted],
        },
        pad_after: [pads[0].pad_after, pads[1].pad_after],
        weights: w,
    }))
}

fn pointwise_source(model: &TypedModel, node: &TypedNode) -> TractResult<Option<Source>> {
    let Some(einsum) = node.op_as::<EinSum>() else {
        return Ok(None);
    };
    if einsum.q_params != Some(i32::datum_type())
        || node.inputs.len() != 9
        || einsum.axes.output_count() != 1
        || !plain_quant_params(model, &node.inputs[2..])
    {
        return Ok(None);
    }
    let Some((x, x_scale)) = quantized_input(model, model.node(node.inputs[0].node))? else {
        return Ok(None);
    };
    let Some(w) = model.outlet_fact(node.inputs[1])?.konst.clone() else {
        return Ok(None);
    };
    let (Some(xs), Some(&[o, i])) = (concrete(model, x)?, Some(w.shape())) else {
        return Ok(None);
    };
    let [n, c, h, wd] = xs[..] else {
        return Ok(None);
    };
    if w.datum_type() != i8::datum_type() || i != c {
        return Ok(None);
    }
    // x `[N, I, H, W]` · W `[O, I]` (the trailing inputs are the quantization parameters,
    // constants checked above).
    if !pointwise_axes(einsum, 0, 1) {
        return Ok(None);
    }
    let weights = w
        .clone()
        .into_tensor()
        .into_shape(&[o, c, 1, 1])?
        .into_arc_tensor();
    Ok(Some(Source {
        x,
        x_scale,
        shape: [n, c, h, wd],
        window: Window {
            kernel: [1, 1],
            stride: [1, 1],
            pad: [0, 0],
            input: [h, wd],
            output: [h, wd],
        },
        pad_after: [0, 0],
        weights,
    }))
}

pub(super) fn match_int8_conv(model: &TypedModel, id: usize) -> TractResult<Option<Found>> {
    let node = model.node(id);
    let source = match conv_source(model, node)? {
        Some(s) => s,
        None => match pointwise_source(model, node)? {
            Some(s) => s,
            None => return Ok(None),
        },
    };
    let Source {
        x,
        x_scale,
        shape: [n, c, _, _],
        window,
        pad_after,
        weights: w,
    } = source;
    let [o, _, kh, kw] = w.shape() else {
        return Ok(None);
    };
    let (o, kh, kw) = (*o, *kh, *kw);
    // → Cast(f32) → Mul(per channel) [→ Add(per channel)].
    let Some(cast) = sole_consumer(model, OutletId::new(id, 0)) else {
        return Ok(None);
    };
    if model
        .node(cast.node)
        .op_as::<Cast>()
        .is_none_or(|c| c.to != f32::datum_type())
    {
        return Ok(None);
    }
    let Some(mul) = sole_consumer(model, OutletId::new(cast.node, 0)) else {
        return Ok(None);
    };
    let Some((bin, other)) = binary_with(model, mul) else {
        return Ok(None);
    };
    if !bin.0.is::<Mul>() {
        return Ok(None);
    }
    let Some(scale) = per_channel(model, other, o) else {
        return Ok(None);
    };
    if let Some(bad) = scale.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
        bail!(
            "rescale {:?}: a scale ({bad}) is not finite and positive",
            model.node(mul.node).name
        );
    }
    let mut end = OutletId::new(mul.node, 0);
    let mut bias = vec![0f32; o];
    if let Some(add) = sole_consumer(model, end) {
        if let Some((bin, other)) = binary_with(model, add) {
            if bin.0.is::<Add>() {
                if let Some(b) = per_channel(model, other, o) {
                    bias = b;
                    end = OutletId::new(add.node, 0);
                }
            }
        }
    }
    if concrete(model, end)?.as_deref() != Some(&[n, o, window.output[0], window.output[1]][..]) {
        return Ok(None);
    }
    let wv = w.try_as_plain_ram()?;
    let weights =
        ConvQuantWeights::new(o, c * kh * kw, wv.as_slice::<i8>()?, x_scale, &scale, &bias)
            .map_err(|e| format_err!("convolution {:?}: {e}", node.name))?;
    Ok(Some(Found {
        x,
        batch: n,
        channels: c,
        window,
        pad_after,
        weights,
        end,
    }))
}

/// Replaces each quantized convolution of a **decluttered** model (the pattern above:
/// 2-D, NCHW / OIHW, one group, no dilation, constant int8 weights, every zero point 0) by
/// [`NexoConvInt8`] — or, where the CPU has no SIMD integer kernel for its weights, by the
/// f32 [`NexoConv`] on the same weights. Returns (replaced, of them on integer kernels).
/// Bad scales are errors (the load turns them into contract errors naming the node).
pub fn fused_conv_int8(model: &mut TypedModel) -> TractResult<(usize, usize)> {
    let (mut fused, mut integer) = (0, 0);
    let path = Int8Path::detect();
    for id in model.eval_order()? {
        let Some(f) = match_int8_conv(model, id)? else {
            continue;
        };
        let name = model.node(id).name.clone();
        let fast = f.weights.path_for(path).is_fast();
        let op: Box<dyn TypedOp> = if fast {
            Box::new(NexoConvInt8 {
                batch: f.batch,
                channels: f.channels,
                window: f.window,
                weights: Arc::new(f.weights),
            })
        } else {
            let (o, k) = (f.weights.outputs(), f.weights.inputs());
            let w: Vec<f32> = (0..o * k)
                .map(|i| f.weights.dequantized(i / k, i % k))
                .collect();
            let Ok(pw) = PointwiseWeights::new(&w, o, k, Some(f.weights.bias())) else {
                continue;
            };
            Box::new(NexoConv {
                batch: f.batch,
                channels: f.channels,
                window: f.window,
                weights: Arc::new(pw),
            })
        };
        let mut patch = TypedModelPatch::default();
        let x = patch.tap_model(model, f.x)?;
        let suffix = if fast { "nexo_conv_int8" } else { "nexo_conv" };
        let out = patch.wire_node(format!("{name}.{suffix}"), op, &[x])?;
        patch.shunt_outside(model, f.end, out[0])?;
        patch.apply(model)?;
        fused += 1;
        integer += fast as usize;
    }
    Ok((fused, integer))
}

/// The quantized convolutions of `model` on integer kernels: [`NexoConvInt8`] nodes, and
/// patch embeddings ([`super::patch_embed::NexoPatchEmbed`]) with int8 weights.
pub fn int8_convs(model: &TypedModel) -> usize {
    use crate::kernels::linear::Weights;
    model
        .nodes()
        .iter()
        .filter(|n| {
            n.op_is::<NexoConvInt8>()
                || n.op_as::<super::patch_embed::NexoPatchEmbed>()
                    .is_some_and(|p| matches!(*p.weights, Weights::Int8(_)))
        })
        .count()
}
