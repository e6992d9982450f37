//! `NexoLayerNorm`: a layer norm with its affine Mul and Add (ONNX `LayerNormalization` as
//! tract declutters it) whose output goes elsewhere than into linear layers — SMA's
//! `norm_x` (read by the anchor sampling and a projection) and the depth head's four tap
//! norms (read through a transpose) — as one op on the worker pool
//! ([`crate::kernels::linear::layer_norm`]: eight rows at a time in SIMD lanes, tract's
//! bits). tract ran them as its `LayerNorm` (one row at a time, the sum a chain of dependent
//! adds on AVX2 hosts) and two broadcasting passes, serially: ~1.4 ms per frame on Zen 3.
//! Norms that feed only linear layers go into those layers' prologue instead
//! ([`super::linear::fused_layer_norm`], which runs first).

use tract_onnx::prelude::*;

use crate::kernels::linear::{layer_norm, LayerNorm};
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::math::{Add, Mul};
use tract_onnx::tract_core::ops::nn::LayerNorm as TractLayerNorm;

/// A layer norm over the last axis of an f32 tensor of `shape`.
#[derive(Debug, Clone, PartialEq)]
pub struct NexoLayerNorm {
    pub shape: TVec<usize>,
    pub norm: LayerNorm,
}

// Gamma, beta and eps are finite model constants (never NaN), so equality is an equivalence.
impl Eq for NexoLayerNorm {}

impl NexoLayerNorm {
    fn k(&self) -> usize {
        self.shape.last().copied().unwrap_or(0)
    }

    /// Runs the op (no allocation besides the output tensor).
    pub fn run(&self, input: &TValue) -> TractResult<TVec<TValue>> {
        ensure!(
            input.datum_type() == f32::datum_type() && input.shape() == &self.shape[..],
            "NexoLayerNorm: input {:?} {:?}, expected f32 {:?}",
            input.datum_type(),
            input.shape(),
            self.shape
        );
        let x = input.try_as_plain_ram()?.as_slice::<f32>()?;
        let mut output = crate::kernels::output_for_overwrite(&self.shape)?;
        {
            let mut plain = output.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            layer_norm(&self.norm, x, self.k(), out)
                .map_err(|e| format_err!("NexoLayerNorm: {e}"))?;
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl Op for NexoLayerNorm {
    fn name(&self) -> StaticName {
        "NexoLayerNorm".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{:?}, eps {}, gamma {}, beta {}",
            self.shape,
            self.norm.eps,
            self.norm.gamma.is_some(),
            self.norm.beta.is_some()
        )])
    }

    op_as_typed_op!();
}

impl TypedOp for NexoLayerNorm {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        super::pointwise::check_single_input(inputs, &self.shape)?;
        Ok(tvec!(f32::fact(&*self.shape)))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let n: usize = self.shape.iter().product();
        Ok(tvec!((Cost::FMA(f32::datum_type()), (4 * n).into())))
    }

    as_op!();
}

impl EvalOp for NexoLayerNorm {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        ensure!(inputs.len() == 1, "{} inputs", inputs.len());
        self.run(&inputs[0])
    }
}

/// Replaces each chain `LayerNorm(last axis) [→ Mul(γ)] [→ Add(β)]` of a **decluttered**
/// model (γ and β constants over the normalized axis) by [`NexoLayerNorm`]. Returns the
/// number replaced.
pub fn fused_standalone_layer_norm(model: &mut TypedModel) -> TractResult<usize> {
    let mut fused = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        if node.op_as::<TractLayerNorm>().is_none() || node.outputs.len() != 1 {
            continue;
        }
        let Some(shape) = super::passes::concrete(model, OutletId::new(id, 0))? else {
            continue;
        };
        let (rank, k) = (shape.len(), shape.last().copied().unwrap_or(0));
        // Forward over the affine Mul and Add, each the only consumer of what it reads.
        let mut end = OutletId::new(id, 0);
        for _ in 0..2 {
            let Some(next) = super::passes::sole_consumer(model, end) else {
                break;
            };
            let next = next.node;
            let n = model.node(next);
            let affine = n
                .op_as::<TypedBinOp>()
                .is_some_and(|b| b.1.is_none() && (b.0.is::<Mul>() || b.0.is::<Add>()))
                && n.inputs.len() == 2
                && n.inputs.iter().any(|i| {
                    *i != end && super::linear::per_last_axis(model, *i, rank, k).is_some()
                });
            if !affine {
                break;
            }
            end = OutletId::new(next, 0);
        }
        let Some(chain) = super::linear::match_norm(model, end, k)? else {
            continue;
        };
        let op = NexoLayerNorm {
            shape: shape.iter().copied().collect(),
            norm: chain.norm,
        };
        crate::kernels::linear::prepare().map_err(|e| format_err!("{e}"))?;
        let mut patch = TypedModelPatch::default();
        let x = patch.tap_model(model, chain.input)?;
        let name = format!("{}.nexo_layer_norm", model.node(end.node).name);
        let wired = patch.wire_node(name, op, &[x])?;
        patch.shunt_outside(model, end, wired[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok(fused)
}
