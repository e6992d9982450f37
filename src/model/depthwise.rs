//! `NexoDepthwise`: a depthwise 2-D convolution (as many groups as channels, one kh × kw
//! filter per channel) as one tract op, each (image, channel) plane a task of nexo's
//! worker pool ([`crate::kernels::depthwise`]). tract plans the depth head's two 3×3
//! depthwise convolutions as its `DepthWiseConv`, which on x86 walks each plane's zones
//! with a scalar loop on the caller's thread (1.0–1.1 ms of a frame on one thread of a
//! Zen 3, outside the pool). The sums are tract's bit for bit (the bias first, the valid
//! taps' products in kernel order, no fused multiply-add), so the ONNX file and the depth
//! are unchanged.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

use crate::kernels::depthwise::depthwise_plane;
use crate::kernels::unfold::Window;
use crate::kernels::workers::par_chunks_mut;

/// `[N, C, H, W]` → `[N, C, OH, OW]`.
#[derive(Debug, Clone, PartialEq)]
pub struct NexoDepthwise {
    pub batch: usize,
    pub channels: usize,
    pub window: Window,
    /// C × kh × kw, row-major (the `[C, 1, kh, kw]` weight tensor's layout).
    pub weights: Arc<Vec<f32>>,
    /// C values.
    pub bias: Arc<Vec<f32>>,
}

// Weights and bias are finite model constants (never NaN), so equality is an equivalence.
impl Eq for NexoDepthwise {}

impl NexoDepthwise {
    fn input_shape(&self) -> [usize; 4] {
        let [h, w] = self.window.input;
        [self.batch, self.channels, h, w]
    }

    pub fn output_shape(&self) -> [usize; 4] {
        let [oh, ow] = self.window.output;
        [self.batch, self.channels, oh, ow]
    }

    /// Runs the op (no allocation besides the output tensor).
    pub fn run(&self, input: &TValue) -> TractResult<TVec<TValue>> {
        ensure!(
            input.datum_type() == f32::datum_type() && input.shape() == self.input_shape(),
            "NexoDepthwise: input {:?} {:?}, expected f32 {:?}",
            input.datum_type(),
            input.shape(),
            self.input_shape()
        );
        let x = input.try_as_plain_ram()?.as_slice::<f32>()?;
        let win = &self.window;
        let (taps, plane_in, plane_out) = (win.taps(), win.input[0] * win.input[1], win.pixels());
        ensure!(
            self.weights.len() == self.channels * taps && self.bias.len() == self.channels,
            "NexoDepthwise: {} weights and {} biases for {} channels of {taps} taps",
            self.weights.len(),
            self.bias.len(),
            self.channels
        );
        ensure!(
            win.stride.iter().all(|&s| s > 0),
            "NexoDepthwise: stride {:?}",
            win.stride
        );
        let channels = self.channels.max(1);
        let mut output = crate::kernels::output_for_overwrite(&self.output_shape())?;
        {
            let mut plain = output.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            par_chunks_mut(out, plane_out, &|i, ys| {
                let c = i % channels;
                depthwise_plane(
                    &x[i * plane_in..(i + 1) * plane_in],
                    &self.weights[c * taps..(c + 1) * taps],
                    self.bias[c],
                    win,
                    ys,
                )
            })
            .map_err(|e| format_err!("NexoDepthwise: {e}"))?;
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl Op for NexoDepthwise {
    fn name(&self) -> StaticName {
        "NexoDepthwise".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let w = &self.window;
        Ok(vec![format!(
            "{} channels, kernel {:?}, stride {:?}, pad {:?}, {:?} → {:?}",
            self.channels, w.kernel, w.stride, w.pad, w.input, w.output
        )])
    }

    op_as_typed_op!();
}

impl TypedOp for NexoDepthwise {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        super::pointwise::check_single_input(inputs, &self.input_shape())?;
        Ok(tvec!(f32::fact(self.output_shape())))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let fma = self.batch * self.channels * self.window.taps() * self.window.pixels();
        Ok(tvec!((Cost::FMA(f32::datum_type()), fma.into())))
    }

    as_op!();
}

impl EvalOp for NexoDepthwise {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        ensure!(inputs.len() == 1, "{} inputs", inputs.len());
        self.run(&inputs[0])
    }
}

/// Replaces each f32 `Conv` of a **decluttered** model that is 2-D, NCHW, OIHW, with as
/// many groups as input and output channels, without dilation, with constant weights and
/// bias and concrete shapes, by [`NexoDepthwise`]. Returns the number replaced.
pub fn fused_depthwise(model: &mut TypedModel) -> TractResult<usize> {
    // On aarch64 the op is not tract's bits: the aarch64 check (tests/conv.rs under qemu)
    // finds its output and tract's `DepthWiseConv` apart, though both add the bias and then
    // the taps' products in the same order here and on x86-64, where they agree bit for
    // bit. Until the difference is found, tract keeps these convolutions on aarch64.
    if cfg!(target_arch = "aarch64") {
        return Ok(0);
    }
    let mut fused = 0;
    for id in model.eval_order()? {
        let Some(conv) = super::conv::match_plain_conv(model, id)? else {
            continue;
        };
        // The padding after the image needs no field: the kernel skips every tap outside
        // the input, and the output size (tract's, padding included) is the window's.
        if conv.group == 1 || conv.group != conv.channels {
            continue;
        }
        let op = NexoDepthwise {
            batch: conv.batch,
            channels: conv.channels,
            window: conv.window,
            weights: Arc::new(conv.weights.try_as_plain_ram()?.as_slice::<f32>()?.to_vec()),
            bias: Arc::new(conv.bias.try_as_plain_ram()?.as_slice::<f32>()?.to_vec()),
        };
        let node = model.node(id);
        let mut patch = TypedModelPatch::default();
        let x = patch.tap_model(model, node.inputs[0])?;
        let name = format!("{}.nexo_depthwise", node.name);
        let out = patch.wire_node(name, op, &[x])?;
        patch.shunt_outside(model, OutletId::new(id, 0), out[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok(fused)
}

/// One depthwise tract `Conv` (NCHW input `x`, weights `[C, 1, kh, kw]`, C biases, the
/// given stride and padding before/after as (rows, cols, rows, cols)): what a decluttered
/// ONNX `Conv` with `group = C` is, what [`fused_depthwise`] matches, and the reference
/// the op is tested and benchmarked against.
pub fn reference_subgraph(
    x: [usize; 4],
    weights: &Tensor,
    bias: &[f32],
    stride: [usize; 2],
    pad: [usize; 4],
) -> TractResult<TypedModel> {
    ensure!(
        weights.rank() == 4 && weights.shape()[1] == 1 && weights.shape()[0] == x[1],
        "weights {:?} are not [C, 1, kh, kw] for {} channels",
        weights.shape(),
        x[1]
    );
    super::conv::grouped_reference_subgraph(x, weights, bias, stride, pad, x[1])
}
