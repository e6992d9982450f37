//! `NexoPlaneDeconv`: a transposed convolution of one channel into one channel whose taps
//! overlap (the anchor prior's exact ×4 bilinear upsampling, 8×8 at stride 4), as one tract
//! op. tract plans it as a one-channel matmul into `[kh·kw, H·W]` columns and a
//! `DeconvSum` that adds the 64 kernel positions onto the output one after the other
//! (1.2–3.4 ms of a frame on one thread of a Zen 4, outside nexo's worker pool); here each
//! image gathers its output pixels' taps directly ([`crate::kernels::plane_deconv`]), in
//! tract's order: bitwise equal. Images are the tasks of the worker pool.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::{Deconv, KernelFormat};
use tract_onnx::tract_core::ops::nn::DataFormat;

use super::deconv::{deconv_node, DeconvNode};
use super::passes::concrete;
use crate::kernels::plane_deconv::{axis_taps, plane_deconv, Taps};
use crate::kernels::workers::par_chunks_mut;

/// `x[N, 1, H, W] → y[N, 1, OH, OW]`.
#[derive(Debug, Clone, PartialEq)]
pub struct NexoPlaneDeconv {
    pub input_shape: [usize; 4],
    /// `kh × kw`, row-major.
    pub weights: Arc<Vec<f32>>,
    pub kernel: [usize; 2],
    pub bias: f32,
    /// The taps of each output row and column.
    pub rows: Arc<Vec<Taps>>,
    pub cols: Arc<Vec<Taps>>,
}

// Weights and bias are finite model constants (never NaN), so equality is an equivalence.
impl Eq for NexoPlaneDeconv {}

impl NexoPlaneDeconv {
    pub fn output_shape(&self) -> [usize; 4] {
        [self.input_shape[0], 1, self.rows.len(), self.cols.len()]
    }

    /// Runs the op (no allocation besides the output tensor).
    pub fn run(&self, input: &TValue) -> TractResult<TVec<TValue>> {
        ensure!(
            input.datum_type() == f32::datum_type() && input.shape() == self.input_shape,
            "NexoPlaneDeconv: input {:?} {:?}, expected f32 {:?}",
            input.datum_type(),
            input.shape(),
            self.input_shape
        );
        let x = input.try_as_plain_ram()?.as_slice::<f32>()?;
        let [_, _, h, w] = self.input_shape;
        let out_shape = self.output_shape();
        let plane = out_shape[2] * out_shape[3];
        let mut output = crate::kernels::output_for_overwrite(&out_shape)?;
        {
            let mut plain = output.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            par_chunks_mut(out, plane, &|i, ys| {
                plane_deconv(
                    &x[i * h * w..(i + 1) * h * w],
                    w,
                    &self.weights,
                    self.kernel[1],
                    self.bias,
                    &self.rows,
                    &self.cols,
                    ys,
                )
            })
            .map_err(|e| format_err!("NexoPlaneDeconv: {e}"))?;
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl Op for NexoPlaneDeconv {
    fn name(&self) -> StaticName {
        "NexoPlaneDeconv".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "kernel {:?}, {:?} → {:?}",
            self.kernel,
            &self.input_shape[2..],
            &self.output_shape()[2..]
        )])
    }

    op_as_typed_op!();
}

impl TypedOp for NexoPlaneDeconv {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        super::pointwise::check_single_input(inputs, &self.input_shape)?;
        Ok(tvec!(f32::fact(self.output_shape())))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let taps = |t: &[Taps]| t.iter().map(|t| t.len as usize).sum::<usize>();
        let fma = self.input_shape[0] * taps(&self.rows) * taps(&self.cols);
        Ok(tvec!((Cost::FMA(f32::datum_type()), fma.into())))
    }

    as_op!();
}

impl EvalOp for NexoPlaneDeconv {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        ensure!(inputs.len() == 1, "{} inputs", inputs.len());
        self.run(&inputs[0])
    }
}

/// Replaces each f32 `Deconv` of a **decluttered** model that is 2-D, NCHW, of one group,
/// one input and one output channel, without dilation or adjustment, with constant weights
/// and bias, whose taps overlap (a kernel longer than its stride on some axis: the ones
/// [`super::deconv::fused_deconv`] leaves) and at most 4 taps
/// per output pixel and axis — by [`NexoPlaneDeconv`]. Returns the number replaced.
pub fn fused_plane_deconv(model: &mut TypedModel) -> TractResult<usize> {
    let mut fused = 0;
    for id in model.eval_order()? {
        let Some(op) = match_plane_deconv(model, id)? else {
            continue;
        };
        let node = model.node(id);
        let mut patch = TypedModelPatch::default();
        let x = patch.tap_model(model, node.inputs[0])?;
        let name = format!("{}.nexo_plane_deconv", node.name);
        let wired = patch.wire_node(name, op, &[x])?;
        patch.shunt_outside(model, OutletId::new(id, 0), wired[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok(fused)
}

fn match_plane_deconv(model: &TypedModel, id: usize) -> TractResult<Option<NexoPlaneDeconv>> {
    let Some(DeconvNode {
        deconv,
        input: [n, c, h, w],
        weights: wk,
        bias: b,
    }) = deconv_node(model, id)?
    else {
        return Ok(None);
    };
    let spec = &deconv.pool_spec;
    let [kh, kw] = [spec.kernel_shape[0], spec.kernel_shape[1]];
    // One channel in and out, taps overlapping on some axis (the others are NexoDeconv's).
    if c != 1
        || spec.output_channels != 1
        || (0..2).all(|a| spec.kernel_shape[a] <= spec.strides()[a])
    {
        return Ok(None);
    }
    let strides = spec.strides();
    let pads = spec.padding.compute_for_deconv(
        &[h, w],
        &spec.kernel_shape,
        &spec.dilations(),
        &strides,
        &deconv.adjustments,
    )?;
    let (Some(rows), Some(cols)) = (
        axis_taps(pads[0].deconvoluted, h, kh, strides[0], pads[0].pad_before),
        axis_taps(pads[1].deconvoluted, w, kw, strides[1], pads[1].pad_before),
    ) else {
        return Ok(None);
    };
    let op = NexoPlaneDeconv {
        input_shape: [n, 1, h, w],
        weights: Arc::new(wk.try_as_plain_ram()?.as_slice::<f32>()?.to_vec()),
        kernel: [kh, kw],
        bias: b.cast_to_scalar::<f32>()?,
        rows: Arc::new(rows),
        cols: Arc::new(cols),
    };
    if concrete(model, OutletId::new(id, 0))?.as_deref() != Some(&op.output_shape()[..]) {
        return Ok(None);
    }
    Ok(Some(op))
}

/// A one-channel transposed convolution as tract loads an ONNX `ConvTranspose`:
/// `Deconv(x[N, 1, H, W], W[1, 1, kh, kw], b[1])` with `stride` and explicit symmetric
/// `pad`. What [`fused_plane_deconv`] matches, and the reference it is tested against.
pub fn reference_subgraph(
    x: [usize; 4],
    weights: &Tensor,
    bias: f32,
    stride: [usize; 2],
    pad: [usize; 2],
) -> TractResult<TypedModel> {
    use tract_onnx::tract_core::ops::cnn::{PaddingSpec, PoolSpec};
    let s = weights.shape();
    ensure!(s.len() == 4 && s[0] == 1 && s[1] == 1, "weights {s:?}");
    let spec = PoolSpec::new(
        DataFormat::NCHW,
        tvec![s[2], s[3]],
        PaddingSpec::Explicit(tvec![pad[0], pad[1]], tvec![pad[0], pad[1]]),
        None,
        Some(tvec![stride[0], stride[1]]),
        1,
        1,
    );
    let mut m = TypedModel::default();
    let input = m.add_source("x", f32::fact(x))?;
    let w = m.add_const("w", weights.clone())?;
    let b = m.add_const("b", tensor1(&[bias]))?;
    let op = Deconv::new(spec, KernelFormat::OIHW, tvec![0, 0], 1);
    let y = m.wire_node("deconv", op, &[input, w, b])?[0];
    m.select_output_outlets(&[y])?;
    Ok(m)
}
