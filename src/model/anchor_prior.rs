//! `NexoAnchorPrior`: the depth head's dense anchor prior as one tract op. It replaces the
//! subgraph the exported model computes from `anchors` and `anchor_mask` alone (distance
//! logits `[V, Q, A]`, softmax, matmul with the log depths, max, exp, concat, reshape; see
//! `python/nexo_model/model.py`, `AnchorPrior`) by [`crate::kernels::anchor_prior`].
//! [`super::passes::fused_anchor_prior`] finds it and swaps it only after the op has
//! reproduced tract's own subgraph on random anchors, so a model whose prior differs is left
//! as it is. Scratch comes from the op's state; a run allocates only its output tensor.

use tract_onnx::prelude::*;

use crate::kernels::workers::par_chunks_with_slots_try;
use tract_onnx::tract_core::internal::*;

use crate::kernels::anchor_prior::{anchor_prior, PriorGeometry, PriorScratch};

/// σ of the prior in tokens (`PRIOR_SIGMA` in the model code).
pub(crate) const PRIOR_SIGMA: f32 = 0.3;
/// Logit penalty of an invalid anchor (the same finite bias as SMA's mask).
pub(crate) const MASK_BIAS: f32 = 1e4;
/// Reference depth of the log-depth prior, metres (`log_d0 = ln 10`).
pub(crate) const REFERENCE_DEPTH: f32 = 10.0;

/// `[V, A, 3]` anchors and `[V, A]` mask → `[V, 2, rows, cols]` (prior, closeness).
#[derive(Debug, Clone, PartialEq)]
pub struct NexoAnchorPrior {
    pub cameras: usize,
    pub anchors: usize,
    pub geometry: PriorGeometry,
}

// The geometry's floats are finite constants (never NaN), so equality is an equivalence.
impl Eq for NexoAnchorPrior {}

impl NexoAnchorPrior {
    /// The prior of a network with input `width`×`height`, patch `patch`, clamping depths at
    /// `depth_min`: a 1/4-resolution grid, distances in tokens.
    pub fn for_network(
        cameras: usize,
        anchors: usize,
        width: u32,
        height: u32,
        patch: u32,
        depth_min: f32,
    ) -> NexoAnchorPrior {
        NexoAnchorPrior {
            cameras,
            anchors,
            geometry: PriorGeometry {
                cols: (width / 4) as usize,
                rows: (height / 4) as usize,
                token_cols: (width / patch) as f32,
                token_rows: (height / patch) as f32,
                neg_inv_two_sigma2: -0.5 / (PRIOR_SIGMA * PRIOR_SIGMA),
                mask_bias: MASK_BIAS,
                depth_min,
                log_d0: REFERENCE_DEPTH.ln(),
            },
        }
    }

    /// The output shape.
    pub fn output_shape(&self) -> [usize; 4] {
        [self.cameras, 2, self.geometry.rows, self.geometry.cols]
    }

    fn check_facts(&self, inputs: &[&TypedFact]) -> TractResult<()> {
        ensure!(inputs.len() == 2, "{} inputs", inputs.len());
        let want: [&[usize]; 2] = [
            &[self.cameras, self.anchors, 3],
            &[self.cameras, self.anchors],
        ];
        for (fact, want) in inputs.iter().zip(want) {
            ensure!(fact.datum_type == f32::datum_type(), "not f32: {fact:?}");
            let shape = fact
                .shape
                .as_concrete()
                .with_context(|| format!("symbolic shape {fact:?}"))?;
            ensure!(shape == want, "shape {shape:?}, expected {want:?}");
        }
        Ok(())
    }

    /// Runs the op with `scratch` (no allocation besides the output tensor).
    pub fn run(
        &self,
        inputs: &[TValue],
        scratch: &mut [PriorScratch],
    ) -> TractResult<TVec<TValue>> {
        ensure!(inputs.len() == 2, "{} inputs", inputs.len());
        let anchors = inputs[0].try_as_plain_ram()?.as_slice::<f32>()?;
        let mask = inputs[1].try_as_plain_ram()?.as_slice::<f32>()?;
        let (v, a, q) = (self.cameras, self.anchors, self.geometry.cells());
        ensure!(
            anchors.len() == v * a * 3 && mask.len() == v * a,
            "inputs {:?} and {:?}",
            inputs[0].shape(),
            inputs[1].shape()
        );
        let mut output = Tensor::zero::<f32>(&self.output_shape())?;
        {
            let mut plain = output.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            // One task per camera on the worker pool, each with its thread's scratch.
            let all = par_chunks_with_slots_try(out, 2 * q, scratch, &|c, per_camera, scratch| {
                let (prior, near) = per_camera.split_at_mut(q);
                anchor_prior(
                    &self.geometry,
                    &anchors[c * a * 3..(c + 1) * a * 3],
                    &mask[c * a..(c + 1) * a],
                    scratch,
                    prior,
                    near,
                )
            })
            .map_err(|e| format_err!("NexoAnchorPrior: {e}"))?;
            ensure!(all, "NexoAnchorPrior: a camera's buffers did not fit");
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl Op for NexoAnchorPrior {
    fn name(&self) -> StaticName {
        "NexoAnchorPrior".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let g = &self.geometry;
        Ok(vec![format!(
            "V {}, A {}, grid {}x{}, tokens {}x{}",
            self.cameras, self.anchors, g.cols, g.rows, g.token_cols, g.token_rows
        )])
    }

    op_as_typed_op!();
}

impl TypedOp for NexoAnchorPrior {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        self.check_facts(inputs)?;
        Ok(tvec!(f32::fact(self.output_shape())))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        // Pass 1 is ~4 multiply-adds per (cell, anchor).
        let fma = 4 * self.cameras * self.geometry.cells() * self.anchors;
        Ok(tvec!((Cost::FMA(f32::datum_type()), fma.into())))
    }

    as_op!();
}

impl super::thread_scratch::ThreadScratch for NexoAnchorPrior {
    type Scratch = PriorScratch;

    fn thread_scratch(&self) -> PriorScratch {
        PriorScratch::new(self.anchors)
    }

    fn run_with(
        &self,
        inputs: &[TValue],
        scratch: &mut [PriorScratch],
    ) -> TractResult<TVec<TValue>> {
        self.run(inputs, scratch)
    }
}

impl EvalOp for NexoAnchorPrior {
    op_out_of_plan!();

    /// Out of a plan (constant folding, tests): scratch for this one call.
    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        super::thread_scratch::eval_once(self, &inputs)
    }

    fn state(&self, _ctx: &EvalContext) -> TractResult<Option<Box<dyn OpState>>> {
        super::thread_scratch::state(self)
    }
}

/// Largest difference from tract's own subgraph (relative to max(1, |value|)) at which the
/// pass still swaps in the op: rounding is ~1e-6 here; a prior with other constants (σ,
/// grid, reference depth) differs by > 1e-2.
pub(crate) const VERIFY_TOLERANCE: f32 = 1e-4;

/// Replaces the anchor-prior subgraph of a **decluttered** network by [`NexoAnchorPrior`]:
/// the first node (in evaluation order) that is computed from the `anchors` and
/// `anchor_mask` inputs and constants alone and has the prior's output shape
/// `[V, 2, H/4, W/4]`. Swapped only when the op reproduces that node on random anchors (one
/// camera all masked) within [`VERIFY_TOLERANCE`]; returns the number of nodes replaced
/// (0 or 1) and the measured difference.
pub fn fused_anchor_prior(
    model: &mut TypedModel,
    contract: &super::ModelContract,
) -> TractResult<(usize, Option<f32>)> {
    let input = |name: &str| {
        model
            .inputs
            .iter()
            .copied()
            .find(|o| model.node(o.node).name == name)
    };
    let (Some(anchors), Some(mask)) = (input("anchors"), input("anchor_mask")) else {
        return Ok((0, None));
    };
    let Some(&[v, a, 3]) = model.outlet_fact(anchors)?.shape.as_concrete() else {
        return Ok((0, None));
    };
    let op = NexoAnchorPrior::for_network(
        v,
        a,
        contract.width,
        contract.height,
        contract.patch,
        contract.depth_min,
    );
    let Some(out) = prior_output(model, [anchors, mask], &op.output_shape())? else {
        return Ok((0, None));
    };
    let diff = difference_from_tract(model, [anchors, mask], out, &op)?;
    if diff > VERIFY_TOLERANCE {
        return Ok((0, Some(diff)));
    }
    let name = format!("{}.nexo_anchor_prior", model.node(out.node).name);
    let mut patch = TypedModelPatch::default();
    let taps = [
        patch.tap_model(model, anchors)?,
        patch.tap_model(model, mask)?,
    ];
    let fused = patch.wire_node(name, op, &taps)?;
    patch.shunt_outside(model, out, fused[0])?;
    patch.apply(model)?;
    Ok((1, Some(diff)))
}

/// The first outlet computed from `sources` and constants alone (and from at least one
/// source) with shape `shape`.
fn prior_output(
    model: &TypedModel,
    sources: [OutletId; 2],
    shape: &[usize],
) -> TractResult<Option<OutletId>> {
    let from_sources = super::passes::computed_from(model, &sources)?;
    for id in model.eval_order()? {
        let node = model.node(id);
        if from_sources[id] && node.outputs.len() == 1 && !node.inputs.is_empty() {
            let fact = &node.outputs[0].fact;
            if fact.datum_type == f32::datum_type() && fact.shape.as_concrete() == Some(shape) {
                return Ok(Some(OutletId::new(id, 0)));
            }
        }
    }
    Ok(None)
}

/// Largest |op − tract| / max(1, |tract|) at `out` on random anchors (depths 0.05–100 m,
/// 80 % valid, the first of several cameras all masked).
fn difference_from_tract(
    model: &TypedModel,
    sources: [OutletId; 2],
    out: OutletId,
    op: &NexoAnchorPrior,
) -> TractResult<f32> {
    let mut sub = model.clone();
    sub.inputs = sources.to_vec();
    sub.outputs = vec![out];
    let plan = SimplePlan::new(sub)?;
    let (v, a) = (op.cameras, op.anchors);
    let mut rng = crate::rng::Rng::new(0xA9C4);
    let anchors: Vec<f32> = (0..v * a)
        .flat_map(|_| {
            [
                rng.f64() as f32,
                rng.f64() as f32,
                rng.range(0.05, 100.0) as f32,
            ]
        })
        .collect();
    let mask: Vec<f32> = (0..v * a)
        .map(|i| (!(v > 1 && i < a) && rng.chance(0.8)) as u8 as f32)
        .collect();
    let inputs = tvec![
        Tensor::from_shape(&[v, a, 3], &anchors)?.into_tvalue(),
        Tensor::from_shape(&[v, a], &mask)?.into_tvalue(),
    ];
    let want = plan.run(inputs.clone())?;
    let got = op.run(&inputs, &mut [PriorScratch::new(a)])?;
    let (want, got) = (want[0].try_as_plain_ram()?, got[0].try_as_plain_ram()?);
    let (want, got) = (want.as_slice::<f32>()?, got.as_slice::<f32>()?);
    ensure!(
        want.len() == got.len(),
        "{} vs {} values",
        want.len(),
        got.len()
    );
    Ok(want.iter().zip(got).fold(0f32, |m, (w, g)| {
        let d = (w - g).abs() / w.abs().max(1.0);
        if d.is_nan() {
            f32::INFINITY
        } else {
            m.max(d)
        }
    }))
}
