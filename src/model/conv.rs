//! `NexoConv`: a 2-D convolution with overlapping windows (kernel larger than its stride)
//! as one tract op: each image is unfolded into a plain (C·kh·kw) × pixels matrix in the
//! op's scratch ([`crate::kernels::unfold::unfold`]) and multiplied by the O × (C·kh·kw)
//! weights with the 1×1 kernel, bias included. tract ran the network's `stem2` (3×3,
//! stride 2, 16 → 32 channels) as `Im2col` into its matmul's packed layout, then the
//! matmul: 8.5 ms of a ~90 ms network, 5.9 of them in `Im2col` (`docs/performance.md`,
//! lever 2e). The ONNX file is unchanged.
//!
//! Rounding: each output is the fused multiply-adds of its window in (c, ky, kx) order from
//! zero, then the bias — what tract's im2col + matmul does, so for windows tract runs that
//! way (an unfolded depth above [`TRACT_DIRECT_MAX_DEPTH`], like `stem2`) the op is tract's
//! bit for bit. Shallower windows on wide rows (`stem1`: 3 × 3×3 = 27) tract runs as its
//! direct convolution, which starts from the bias and rounds the last points of each run
//! with a separate multiply and add; there the op differs from tract by that rounding
//! (tested against tract within 1e-6 of the terms' magnitude, and the same bits whatever
//! the thread count).

use tract_onnx::prelude::*;

use crate::kernels::workers::par_chunks_with_slots_try;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::conv::KernelFormat;
use tract_onnx::tract_core::ops::cnn::Conv;
use tract_onnx::tract_core::ops::nn::DataFormat;

use crate::kernels::pointwise::{pointwise_strided, PointwiseWeights};
use crate::kernels::unfold::{unfold_rows, Window};

/// The smallest unfolded depth (C·kh·kw) the pass takes by default: `stem1`'s 27 (3
/// channels × 3×3), which the unfold and the 1×1 kernel run in 1.7 ms against 2.9–3.6 ms
/// for tract's direct convolution (Zen 3, one thread) and on every thread of the pool.
pub const MIN_DEPTH: usize = 27;

/// The deepest window tract runs as its direct convolution (tract-core's
/// `MAX_DIRECT_SPATIAL_K`); deeper ones it runs as im2col + matmul, which [`NexoConv`]
/// reproduces bit for bit. `fused_conv_from(model, TRACT_DIRECT_MAX_DEPTH + 1)` takes
/// only those.
pub const TRACT_DIRECT_MAX_DEPTH: usize = 64;

/// Output pixels per band of the unfolded matrix (see [`NexoConv::band_rows`]).
const BAND_PIXELS: usize = 256;

/// Output rows per band of about [`BAND_PIXELS`] output pixels for a window (what
/// [`NexoConv`] and the int8 convolution both unfold at a time).
pub(super) fn band_rows(window: &Window) -> usize {
    let [oh, ow] = window.output;
    (BAND_PIXELS / ow.max(1)).clamp(1, oh.max(1))
}

/// `[N, C, H, W]` → `[N, O, OH, OW]`.
#[derive(Debug, Clone, PartialEq)]
pub struct NexoConv {
    pub batch: usize,
    pub channels: usize,
    pub window: Window,
    pub weights: Arc<PointwiseWeights>,
}

// The weights are finite model constants (never NaN), so equality is an equivalence.
impl Eq for NexoConv {}

impl NexoConv {
    fn input_shape(&self) -> [usize; 4] {
        let [h, w] = self.window.input;
        [self.batch, self.channels, h, w]
    }

    /// The output shape.
    pub fn output_shape(&self) -> [usize; 4] {
        let [oh, ow] = self.window.output;
        [self.batch, self.weights.outputs(), oh, ow]
    }

    /// Output rows per band: the unfolded matrix is built and multiplied one band of
    /// about [`BAND_PIXELS`] output pixels at a time, so that it is read back from the L2
    /// cache (and from few pages) instead of memory.
    pub fn band_rows(&self) -> usize {
        band_rows(&self.window)
    }

    /// Floats of the unfolded matrix of one band.
    pub fn scratch_len(&self) -> usize {
        self.channels * self.window.taps() * self.band_rows() * self.window.output[1]
    }

    /// Runs the op with `cols` as the unfolded matrix (no allocation besides the output).
    /// Runs the op with one unfolded-matrix scratch per thread of the current worker pool,
    /// one task per image (no allocation besides the output tensor).
    pub fn run(&self, input: &TValue, cols: &mut [Vec<f32>]) -> TractResult<TVec<TValue>> {
        ensure!(
            input.datum_type() == f32::datum_type() && input.shape() == self.input_shape(),
            "NexoConv: input {:?} {:?}, expected f32 {:?}",
            input.datum_type(),
            input.shape(),
            self.input_shape()
        );
        ensure!(
            cols.iter().all(|c| c.len() == self.scratch_len()),
            "NexoConv: scratch of another size than {} floats",
            self.scratch_len()
        );
        let x = input.try_as_plain_ram()?.as_slice::<f32>()?;
        let [h, w] = self.window.input;
        let [oh, ow] = self.window.output;
        let (c, p, o) = (self.channels, self.window.pixels(), self.weights.outputs());
        let band = self.band_rows();
        let mut output = crate::kernels::output_for_overwrite(&self.output_shape())?;
        {
            let mut plain = output.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            let all = par_chunks_with_slots_try(out, o * p, cols, &|i, ys, cols| {
                let xs = &x[i * c * h * w..(i + 1) * c * h * w];
                for oy in (0..oh).step_by(band) {
                    let rows = oy..(oy + band).min(oh);
                    let n = rows.len() * ow;
                    let cols = &mut cols[..c * self.window.taps() * n];
                    unfold_rows(xs, c, &self.window, rows, cols).and_then(|_| {
                        pointwise_strided(&self.weights, cols, n, &mut ys[oy * ow..], p)
                    })?;
                }
                Ok::<(), crate::kernels::pointwise::PointwiseError>(())
            })
            .map_err(|e| format_err!("NexoConv: {e}"))?;
            ensure!(all, "NexoConv: an image's buffers did not fit");
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl Op for NexoConv {
    fn name(&self) -> StaticName {
        "NexoConv".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let w = &self.window;
        Ok(vec![format!(
            "{} → {} channels, kernel {:?}, stride {:?}, pad {:?}, {:?} → {:?}",
            self.channels,
            self.weights.outputs(),
            w.kernel,
            w.stride,
            w.pad,
            w.input,
            w.output
        )])
    }

    op_as_typed_op!();
}

impl TypedOp for NexoConv {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        super::pointwise::check_single_input(inputs, &self.input_shape())?;
        Ok(tvec!(f32::fact(self.output_shape())))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let fma =
            self.batch * self.weights.outputs() * self.weights.inputs() * self.window.pixels();
        Ok(tvec!((Cost::FMA(f32::datum_type()), fma.into())))
    }

    as_op!();
}

impl super::thread_scratch::ThreadScratch for NexoConv {
    type Scratch = Vec<f32>;

    fn thread_scratch(&self) -> Vec<f32> {
        vec![0.0; self.scratch_len()]
    }

    fn run_with(&self, inputs: &[TValue], scratch: &mut [Vec<f32>]) -> TractResult<TVec<TValue>> {
        ensure!(inputs.len() == 1, "{} inputs", inputs.len());
        self.run(&inputs[0], scratch)
    }
}

impl EvalOp for NexoConv {
    op_out_of_plan!();

    /// Out of a plan (constant folding, tests): scratch for this one call.
    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        super::thread_scratch::eval_once(self, &inputs)
    }

    fn state(&self, _ctx: &EvalContext) -> TractResult<Option<Box<dyn OpState>>> {
        super::thread_scratch::state(self)
    }
}

/// Replaces each f32 `Conv` of a **decluttered** model that is 2-D, NCHW, OIHW, of one
/// group, without dilation, with constant weights and bias, overlapping windows and an
/// unfolded depth of at least [`MIN_DEPTH`] by [`NexoConv`]. Returns the number replaced.
pub fn fused_conv(model: &mut TypedModel) -> TractResult<usize> {
    fused_conv_from(model, MIN_DEPTH)
}

/// [`fused_conv`] with another smallest unfolded depth.
pub fn fused_conv_from(model: &mut TypedModel, min_depth: usize) -> TractResult<usize> {
    let mut fused = 0;
    for id in model.eval_order()? {
        let Some(op) = match_conv(model, id, min_depth)? else {
            continue;
        };
        let node = model.node(id);
        let mut patch = TypedModelPatch::default();
        let x = patch.tap_model(model, node.inputs[0])?;
        let name = format!("{}.nexo_conv", node.name);
        let out = patch.wire_node(name, op, &[x])?;
        patch.shunt_outside(model, OutletId::new(id, 0), out[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok(fused)
}

/// A plain convolution as the convolution passes take it: f32, 2-D, NCHW / OIHW, no
/// dilation, constant weights and bias, concrete shapes; one group, or (the depthwise
/// pass's) as many groups as channels.
pub(super) struct PlainConv {
    pub batch: usize,
    pub channels: usize,
    pub outputs: usize,
    /// 1, or `channels` (a depthwise convolution: one filter per channel).
    pub group: usize,
    pub window: Window,
    /// Padding after the image, per axis (the window's `pad` is the one before).
    pub pad_after: [usize; 2],
    /// O × (C/group·kh·kw), row major (the OIHW tensor's layout), and O values.
    pub weights: Arc<Tensor>,
    pub bias: Arc<Tensor>,
}

pub(super) fn match_plain_conv(model: &TypedModel, id: usize) -> TractResult<Option<PlainConv>> {
    let node = model.node(id);
    let Some(conv) = node.op_as::<Conv>() else {
        return Ok(None);
    };
    let spec = &conv.pool_spec;
    if conv.q_params.is_some()
        || conv.kernel_fmt != KernelFormat::OIHW
        || spec.data_format != DataFormat::NCHW
        || spec.kernel_shape.len() != 2
        || spec.dilations().iter().any(|&d| d != 1)
        || node.inputs.len() != 3
    {
        return Ok(None);
    }
    let Some(x) = super::passes::concrete(model, node.inputs[0])? else {
        return Ok(None);
    };
    let (w, b) = (
        model.outlet_fact(node.inputs[1])?.konst.clone(),
        model.outlet_fact(node.inputs[2])?.konst.clone(),
    );
    let (Some(w), Some(b)) = (w, b) else {
        return Ok(None);
    };
    let [n, c, h, wd] = x[..] else {
        return Ok(None);
    };
    let (kh, kw) = (spec.kernel_shape[0], spec.kernel_shape[1]);
    let o = spec.output_channels;
    let group = conv.group;
    if !(group == 1 || (group == c && o == c))
        || w.datum_type() != f32::datum_type()
        || w.shape() != [o, c / group, kh, kw]
        || b.datum_type() != f32::datum_type()
        || b.len() != o
        || spec.input_channels != c
    {
        return Ok(None);
    }
    let pads = spec.computed_padding(&[h, wd]);
    let window = Window {
        kernel: [kh, kw],
        stride: [spec.stride(0), spec.stride(1)],
        pad: [pads[0].pad_before, pads[1].pad_before],
        input: [h, wd],
        output: [pads[0].convoluted, pads[1].convoluted],
    };
    let Some(y) = super::passes::concrete(model, OutletId::new(id, 0))? else {
        return Ok(None);
    };
    if y[..] != [n, o, window.output[0], window.output[1]] {
        return Ok(None);
    }
    Ok(Some(PlainConv {
        batch: n,
        channels: c,
        outputs: o,
        group,
        window,
        pad_after: [pads[0].pad_after, pads[1].pad_after],
        weights: w,
        bias: b,
    }))
}

fn match_conv(model: &TypedModel, id: usize, min_depth: usize) -> TractResult<Option<NexoConv>> {
    let Some(conv) = match_plain_conv(model, id)?.filter(|c| c.group == 1) else {
        return Ok(None);
    };
    let w = &conv.window;
    let depth = conv.channels * w.taps();
    if (w.kernel[0] <= w.stride[0] && w.kernel[1] <= w.stride[1]) || depth < min_depth {
        return Ok(None);
    }
    let w_plain = conv.weights.try_as_plain_ram()?;
    let b_plain = conv.bias.try_as_plain_ram()?;
    let Ok(weights) = PointwiseWeights::new(
        w_plain.as_slice::<f32>()?,
        conv.outputs,
        depth,
        Some(b_plain.as_slice::<f32>()?),
    ) else {
        return Ok(None);
    };
    Ok(Some(NexoConv {
        batch: conv.batch,
        channels: conv.channels,
        window: conv.window,
        weights: Arc::new(weights),
    }))
}

/// One tract `Conv` (NCHW input `x`, OIHW weights, bias of O values, the given stride and
/// padding before/after as (rows, cols, rows, cols)): what a decluttered ONNX Conv is, what
/// [`fused_conv`] matches, and the reference the op is tested and benchmarked against.
pub fn reference_subgraph(
    x: [usize; 4],
    weights: &Tensor,
    bias: &[f32],
    stride: [usize; 2],
    pad: [usize; 4],
) -> TractResult<TypedModel> {
    grouped_reference_subgraph(x, weights, bias, stride, pad, 1)
}

/// [`reference_subgraph`] with `group` groups: weights `[O, C/group, kh, kw]` (a
/// depthwise convolution is `group` = C = O).
pub fn grouped_reference_subgraph(
    x: [usize; 4],
    weights: &Tensor,
    bias: &[f32],
    stride: [usize; 2],
    pad: [usize; 4],
    group: usize,
) -> TractResult<TypedModel> {
    use tract_onnx::tract_core::ops::cnn::{PaddingSpec, PoolSpec};
    let &[o, cg, kh, kw] = weights.shape() else {
        bail!("weights {:?} are not OIHW", weights.shape());
    };
    ensure!(
        group > 0 && cg * group == x[1] && o % group == 0 && bias.len() == o,
        "weights {:?}, bias {}, {group} groups",
        weights.shape(),
        bias.len()
    );
    let mut m = TypedModel::default();
    let src = m.add_source("x", f32::fact(x))?;
    let w = m.add_const("w", weights.clone())?;
    let b = m.add_const("b", Tensor::from_shape(&[o], bias)?)?;
    let op = Conv {
        pool_spec: PoolSpec {
            data_format: DataFormat::NCHW,
            kernel_shape: tvec![kh, kw],
            padding: PaddingSpec::Explicit(tvec![pad[0], pad[1]], tvec![pad[2], pad[3]]),
            dilations: None,
            strides: Some(tvec![stride[0], stride[1]]),
            input_channels: x[1],
            output_channels: o,
        },
        kernel_fmt: KernelFormat::OIHW,
        group,
        q_params: None,
    };
    let y = m.wire_node("conv", op, &[src, w, b])?;
    m.select_output_outlets(&y)?;
    Ok(m)
}
