//! `NexoPatchEmbed`: the patch embedding — a convolution whose windows do not overlap
//! (4×4, stride 4, 32 → 64 channels), reshaped and transposed to token rows — as one tract
//! op: each image is unfolded into token rows ([`crate::kernels::unfold::unfold_tokens`])
//! and multiplied by the weights with nexo's linear kernel, which writes the tokens
//! channels-last directly. tract ran it as `Im2col` into its matmul's packed layout, the
//! matmul and a `MoveAxis` to tokens, serially (~2 ms per frame on Zen 3, one thread).
//!
//! Rounding: each output is the fused multiply-adds of its window in (c, ky, kx) order from
//! zero, then the bias — tract's im2col + matmul, so the op is tract's bit for bit where
//! tract runs the convolution that way (tested on random windows and on the whole network).
//! That is every window but a shallow one (depth ≤ 64) with a stride of at most 2 along
//! rows of 128 outputs or more, which tract runs as its direct convolution; there the op
//! differs by rounding, as `NexoConv` does on `stem1`.

use tract_onnx::prelude::*;

use crate::kernels::linear::{linear, Linear, LinearWeights, Weights};
use crate::kernels::unfold::{unfold_tokens, Window};
use crate::kernels::workers::par_chunks_try_mut;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::change_axes::AxisOp;

/// `[N, C, H, W]` → `[N, OH·OW, O]`.
#[derive(Debug, Clone, PartialEq)]
pub struct NexoPatchEmbed {
    pub batch: usize,
    pub channels: usize,
    pub window: Window,
    pub weights: Arc<Weights>,
}

// The weights are finite model constants (never NaN), so equality is an equivalence.
impl Eq for NexoPatchEmbed {}

impl NexoPatchEmbed {
    fn input_shape(&self) -> [usize; 4] {
        let [h, w] = self.window.input;
        [self.batch, self.channels, h, w]
    }

    /// The output shape.
    pub fn output_shape(&self) -> [usize; 3] {
        [self.batch, self.window.pixels(), self.weights.n()]
    }

    /// Floats of the token rows of all images.
    pub fn scratch_len(&self) -> usize {
        self.batch * self.window.pixels() * self.weights.k()
    }

    /// Runs the op with `rows` as the token rows' scratch: the images are unfolded one task
    /// each, then the rows multiplied in the linear kernel's row blocks, both on the
    /// current worker pool (no allocation besides the output).
    pub fn run(&self, input: &TValue, rows: &mut [f32]) -> TractResult<TVec<TValue>> {
        ensure!(
            input.datum_type() == f32::datum_type() && input.shape() == self.input_shape(),
            "NexoPatchEmbed: input {:?} {:?}, expected f32 {:?}",
            input.datum_type(),
            input.shape(),
            self.input_shape()
        );
        ensure!(
            rows.len() == self.scratch_len(),
            "NexoPatchEmbed: scratch of {} floats, expected {}",
            rows.len(),
            self.scratch_len()
        );
        let x = input.try_as_plain_ram()?.as_slice::<f32>()?;
        let [h, w] = self.window.input;
        let (c, p, k) = (self.channels, self.window.pixels(), self.weights.k());
        let all = par_chunks_try_mut(rows, p * k, &|i, image_rows| {
            let xs = &x[i * c * h * w..(i + 1) * c * h * w];
            unfold_tokens(xs, c, &self.window, image_rows)
        })
        .map_err(|e| format_err!("NexoPatchEmbed: {e}"))?;
        ensure!(all, "NexoPatchEmbed: an image's buffers did not fit");
        let mut output = crate::kernels::output_for_overwrite(&self.output_shape())?;
        {
            let mut plain = output.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            let layer = Linear {
                weights: &self.weights,
                norm: None,
                steps: &[],
            };
            linear(&layer, rows, None, self.batch * p, out)
                .map_err(|e| format_err!("NexoPatchEmbed: {e}"))?;
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl Op for NexoPatchEmbed {
    fn name(&self) -> StaticName {
        "NexoPatchEmbed".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let w = &self.window;
        Ok(vec![format!(
            "{} → {} channels, kernel {:?}, stride {:?}, {:?} → {} tokens",
            self.channels,
            self.weights.n(),
            w.kernel,
            w.stride,
            w.input,
            w.pixels()
        )])
    }

    op_as_typed_op!();
}

impl TypedOp for NexoPatchEmbed {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        super::pointwise::check_single_input(inputs, &self.input_shape())?;
        Ok(tvec!(f32::fact(self.output_shape())))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let fma = self.batch * self.window.pixels() * self.weights.k() * self.weights.n();
        Ok(tvec!((Cost::FMA(f32::datum_type()), fma.into())))
    }

    as_op!();
}

/// The op's token-row scratch, reserved when tract spawns the state.
#[derive(Debug, Clone)]
pub struct NexoPatchEmbedState {
    rows: Vec<f32>,
}

impl OpState for NexoPatchEmbedState {
    fn eval(
        &mut self,
        _ctx: &EvalContext,
        op: &dyn Op,
        inputs: TVec<TValue>,
    ) -> TractResult<TVec<TValue>> {
        let op = op
            .downcast_ref::<NexoPatchEmbed>()
            .context("NexoPatchEmbedState with another op")?;
        ensure!(inputs.len() == 1, "{} inputs", inputs.len());
        op.run(&inputs[0], &mut self.rows)
    }

    fn reset_lanes(&mut self, _lanes: &[LaneId]) -> TractResult<()> {
        // Scratch only: nothing is carried from one turn to the next.
        Ok(())
    }
}

impl EvalOp for NexoPatchEmbed {
    op_out_of_plan!();

    /// Out of a plan (constant folding, tests): scratch for this one call.
    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        ensure!(inputs.len() == 1, "{} inputs", inputs.len());
        self.run(&inputs[0], &mut vec![0.0; self.scratch_len()])
    }

    fn state(&self, _ctx: &EvalContext) -> TractResult<Option<Box<dyn OpState>>> {
        Ok(Some(Box::new(NexoPatchEmbedState {
            rows: vec![0.0; self.scratch_len()],
        })))
    }
}

/// Replaces, in a **decluttered** model, each f32 2-D NCHW/OIHW `Conv` of one group without
/// dilation or padding, with constant weights and bias and windows that do not overlap,
/// whose output goes only through a reshape to `[N, O, OH·OW]` and a swap of the last two
/// axes, by [`NexoPatchEmbed`]. Returns the number replaced.
pub fn fused_patch_embed(model: &mut TypedModel) -> TractResult<usize> {
    let mut fused = 0;
    for id in model.eval_order()? {
        let Some((op, x, out)) = match_patch_embed(model, id)? else {
            continue;
        };
        crate::kernels::linear::prepare().map_err(|e| format_err!("{e}"))?;
        let node = model.node(id);
        let mut patch = TypedModelPatch::default();
        let x = patch.tap_model(model, x)?;
        let name = format!("{}.nexo_patch_embed", node.name);
        let wired = patch.wire_node(name, op, &[x])?;
        patch.shunt_outside(model, out, wired[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok(fused)
}

/// The convolution a patch embedding starts with: tract's f32 one, or the quantized one
/// of an int8 network (`QuantizeLinear → ConvInteger → Cast → Mul → Add`, what
/// [`super::conv_int8`] matches), as (f32 input, batch, channels, outputs, window, padding
/// after, weights, the convolution's last outlet).
struct PatchConv {
    x: OutletId,
    batch: usize,
    channels: usize,
    outputs: usize,
    window: Window,
    pad_after: [usize; 2],
    weights: Weights,
    end: OutletId,
}

fn match_patch_conv(model: &TypedModel, id: usize) -> TractResult<Option<PatchConv>> {
    if let Some(conv) = super::conv::match_plain_conv(model, id)?.filter(|c| c.group == 1) {
        let [kh, kw] = conv.window.kernel;
        let (w_plain, b_plain) = (
            conv.weights.try_as_plain_ram()?,
            conv.bias.try_as_plain_ram()?,
        );
        let (ws, bs) = (w_plain.as_slice::<f32>()?, b_plain.as_slice::<f32>()?);
        let depth = conv.channels * kh * kw;
        // K × N with K in the OIHW weights' (c, ky, kx) order, the token rows' column order.
        let Ok(weights) =
            LinearWeights::new(depth, conv.outputs, |k, j| ws[j * depth + k], Some(bs))
        else {
            return Ok(None);
        };
        return Ok(Some(PatchConv {
            x: model.node(id).inputs[0],
            batch: conv.batch,
            channels: conv.channels,
            outputs: conv.outputs,
            window: conv.window,
            pad_after: conv.pad_after,
            weights: Weights::F32(weights),
            end: OutletId::new(id, 0),
        }));
    }
    let Some(f) = super::conv_int8::match_int8_conv(model, id)? else {
        return Ok(None);
    };
    let (o, depth) = (f.weights.outputs(), f.weights.inputs());
    // The same integers, scales and bias in the linear layer's K × N form: its integer
    // kernels quantize the token rows with the same x_scale, so the bits are the same.
    // Where the CPU has no SIMD integer path, the f32 weights `w · sw`, as the linear
    // layers take them.
    let weights = if crate::kernels::linear_int8::Int8Path::detect().is_fast() {
        let Ok(q) = crate::kernels::linear_int8::QuantWeights::new(
            depth,
            o,
            |k, j| f.weights.w(j, k),
            f.weights.x_scale(),
            f.weights.scale(),
            Some(f.weights.bias()),
        ) else {
            return Ok(None);
        };
        Weights::Int8(q)
    } else {
        let Ok(w) = LinearWeights::new(
            depth,
            o,
            |k, j| f.weights.dequantized(j, k),
            Some(f.weights.bias()),
        ) else {
            return Ok(None);
        };
        Weights::F32(w)
    };
    Ok(Some(PatchConv {
        x: f.x,
        batch: f.batch,
        channels: f.channels,
        outputs: o,
        window: f.window,
        pad_after: f.pad_after,
        weights,
        end: f.end,
    }))
}

fn match_patch_embed(
    model: &TypedModel,
    id: usize,
) -> TractResult<Option<(NexoPatchEmbed, OutletId, OutletId)>> {
    let Some(conv) = match_patch_conv(model, id)? else {
        return Ok(None);
    };
    let window = conv.window;
    let ([kh, kw], [sh, sw]) = (window.kernel, window.stride);
    let (n, c, o) = (conv.batch, conv.channels, conv.outputs);
    if kh > sh || kw > sw || window.pad != [0, 0] || conv.pad_after != [0, 0] {
        return Ok(None);
    }
    let p = window.pixels();
    // The reshape to [N, O, P], then the swap to [N, P, O], each the only consumer.
    let sole = |outlet: OutletId| super::passes::sole_consumer(model, outlet);
    let Some(reshape) = sole(conv.end).map(|i| i.node) else {
        return Ok(None);
    };
    let sole = |node: usize| super::passes::sole_consumer(model, OutletId::new(node, 0));
    let Some(moved) = sole(reshape).map(|i| i.node) else {
        return Ok(None);
    };
    let is_reshape = matches!(
        model.node(reshape).op_as::<AxisOp>(),
        Some(AxisOp::Reshape(..))
    );
    let is_swap = matches!(
        model.node(moved).op_as::<AxisOp>(),
        Some(AxisOp::Move(1, 2) | AxisOp::Move(2, 1))
    );
    // (The convolution's own output shape was checked by the shared matcher.)
    let (Some(r), Some(m)) = (
        super::passes::concrete(model, OutletId::new(reshape, 0))?,
        super::passes::concrete(model, OutletId::new(moved, 0))?,
    ) else {
        return Ok(None);
    };
    if !is_reshape || !is_swap || r[..] != [n, o, p] || m[..] != [n, p, o] {
        return Ok(None);
    }
    let op = NexoPatchEmbed {
        batch: n,
        channels: c,
        window,
        weights: Arc::new(conv.weights),
    };
    Ok(Some((op, conv.x, OutletId::new(moved, 0))))
}
