//! `NexoTentSample`: SMA's bilinear sampling of the normalized token map at the anchors as
//! one tract op ([`crate::kernels::tent_sample`]). The exported graph builds the tent
//! weights of every (anchor, token) pair from `anchors` alone — a [V, A, N] tensor through
//! a dozen element-wise nodes — and multiplies them with the tokens as a dense matrix
//! product; at most four of each anchor's N weights are non-zero. On Zen 3 that chain and
//! the two products (one per SMA block) took ~2 ms of a ~64 ms frame, on one thread.
//!
//! [`fused_tent_sample`] finds each such product and swaps the op in only after it has
//! reproduced tract's own subgraph **bit for bit** on random anchors and tokens, so a
//! model whose sampling differs is left as it is.

use tract_onnx::prelude::*;

use crate::kernels::tent_sample::{tent_sample, TentGrid};
use crate::kernels::workers::par_chunks_try_mut;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::einsum::EinSum;

/// `[V, A, 3]` anchors and `[V, N, C]` tokens → `[V, A, C]`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct NexoTentSample {
    pub cameras: usize,
    pub anchors: usize,
    pub channels: usize,
    pub cols: usize,
    pub rows: usize,
}

impl NexoTentSample {
    fn grid(&self) -> TentGrid {
        TentGrid {
            cols: self.cols,
            rows: self.rows,
        }
    }

    fn tokens(&self) -> usize {
        self.cols * self.rows
    }

    /// The output shape.
    pub fn output_shape(&self) -> [usize; 3] {
        [self.cameras, self.anchors, self.channels]
    }

    fn input_shapes(&self) -> [[usize; 3]; 2] {
        [
            [self.cameras, self.anchors, 3],
            [self.cameras, self.tokens(), self.channels],
        ]
    }

    /// Runs the op, one task per camera on the current worker pool (no allocation besides
    /// the output tensor).
    pub fn run(&self, inputs: &[TValue]) -> TractResult<TVec<TValue>> {
        ensure!(inputs.len() == 2, "{} inputs", inputs.len());
        for (t, want) in inputs.iter().zip(self.input_shapes()) {
            ensure!(
                t.datum_type() == f32::datum_type() && t.shape() == want,
                "NexoTentSample: input {:?} {:?}, expected f32 {want:?}",
                t.datum_type(),
                t.shape()
            );
        }
        let anchors = inputs[0].try_as_plain_ram()?.as_slice::<f32>()?;
        let x = inputs[1].try_as_plain_ram()?.as_slice::<f32>()?;
        let (a, n, c) = (self.anchors, self.tokens(), self.channels);
        let mut output = crate::kernels::output_for_overwrite(&self.output_shape())?;
        {
            let mut plain = output.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            let all = par_chunks_try_mut(out, a * c, &|v, ys| {
                tent_sample(
                    self.grid(),
                    &anchors[v * a * 3..(v + 1) * a * 3],
                    &x[v * n * c..(v + 1) * n * c],
                    c,
                    ys,
                )
            })
            .map_err(|e| format_err!("NexoTentSample: {e}"))?;
            ensure!(all, "NexoTentSample: a camera's buffers did not fit");
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl Op for NexoTentSample {
    fn name(&self) -> StaticName {
        "NexoTentSample".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{} anchors on {}×{} tokens of {} channels, {} cameras",
            self.anchors, self.cols, self.rows, self.channels, self.cameras
        )])
    }

    op_as_typed_op!();
}

impl TypedOp for NexoTentSample {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 2, "{} inputs", inputs.len());
        for (fact, want) in inputs.iter().zip(self.input_shapes()) {
            ensure!(fact.datum_type == f32::datum_type(), "not f32: {fact:?}");
            ensure!(
                fact.shape.as_concrete() == Some(&want[..]),
                "shape {:?}, expected {want:?}",
                fact.shape
            );
        }
        Ok(tvec!(f32::fact(self.output_shape())))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let fma = 4 * self.cameras * self.anchors * self.channels;
        Ok(tvec!((Cost::FMA(f32::datum_type()), fma.into())))
    }

    as_op!();
}

impl EvalOp for NexoTentSample {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        self.run(&inputs)
    }
}

/// Replaces, in a **decluttered** network with an `anchors` input of shape [V, A, 3], each
/// matrix product of a [V, A, N] tensor computed from the anchors and constants alone with
/// a [V, N, C] tensor (N = `cols × rows` tokens) by [`NexoTentSample`], where the op gives
/// that product's bits on random anchors and tokens. Returns the number replaced and the
/// number found but left because their bits differed.
pub fn fused_tent_sample(
    model: &mut TypedModel,
    cols: usize,
    rows: usize,
) -> TractResult<(usize, usize)> {
    let Some(anchors) = model
        .inputs
        .iter()
        .copied()
        .find(|o| model.node(o.node).name == "anchors")
    else {
        return Ok((0, 0));
    };
    let Some(&[v, a, 3]) = model.outlet_fact(anchors)?.shape.as_concrete() else {
        return Ok((0, 0));
    };
    let (mut fused, mut left) = (0, 0);
    for id in model.eval_order()? {
        let Some(op) = match_sample(model, id, anchors, [v, a], [cols, rows])? else {
            continue;
        };
        if !same_bits_as_tract(model, id, anchors, &op)? {
            left += 1;
            continue;
        }
        let node = model.node(id);
        let name = format!("{}.nexo_tent_sample", node.name);
        let mut patch = TypedModelPatch::default();
        let taps = [
            patch.tap_model(model, anchors)?,
            patch.tap_model(model, node.inputs[1])?,
        ];
        let out = patch.wire_node(name, op, &taps)?;
        patch.shunt_outside(model, OutletId::new(id, 0), out[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok((fused, left))
}

fn match_sample(
    model: &TypedModel,
    id: usize,
    anchors: OutletId,
    [v, a]: [usize; 2],
    [cols, rows]: [usize; 2],
) -> TractResult<Option<NexoTentSample>> {
    let node = model.node(id);
    if !node.op_is::<EinSum>() || node.inputs.len() != 2 || node.outputs.len() != 1 {
        return Ok(None);
    }
    let n = cols * rows;
    let shape = |o: OutletId| -> TractResult<Option<Vec<usize>>> {
        let fact = model.outlet_fact(o)?;
        Ok((fact.datum_type == f32::datum_type())
            .then(|| fact.shape.as_concrete().map(<[usize]>::to_vec))
            .flatten())
    };
    let (Some(w), Some(x), Some(y)) = (
        shape(node.inputs[0])?,
        shape(node.inputs[1])?,
        shape(OutletId::new(id, 0))?,
    ) else {
        return Ok(None);
    };
    let c = x.last().copied().unwrap_or(0);
    if w != [v, a, n] || x != [v, n, c] || y != [v, a, c] || c == 0 {
        return Ok(None);
    }
    if !super::passes::computed_from(model, &[anchors])?[node.inputs[0].node] {
        return Ok(None);
    }
    Ok(Some(NexoTentSample {
        cameras: v,
        anchors: a,
        channels: c,
        cols,
        rows,
    }))
}

/// Whether the op gives the product at `id` bit for bit, on random anchors (inside,
/// outside and on the edges of the image, on token centres) and random tokens.
fn same_bits_as_tract(
    model: &TypedModel,
    id: usize,
    anchors: OutletId,
    op: &NexoTentSample,
) -> TractResult<bool> {
    let mut sub = model.clone();
    let [anchors_shape, x_shape] = op.input_shapes();
    let x = sub.add_source("nexo_tent_sample.tokens", f32::fact(x_shape))?;
    sub.add_edge(x, InletId::new(id, 1))?;
    sub.inputs = vec![anchors, x];
    sub.outputs = vec![OutletId::new(id, 0)];
    let plan = SimplePlan::new(sub)?;
    let mut rng = crate::rng::Rng::new(0x7E47);
    let (cols, rows) = (op.cols as f64, op.rows as f64);
    let anchor_values: Vec<f32> = (0..op.cameras * op.anchors)
        .flat_map(|i| {
            let (u, v) = match i % 8 {
                // On a token centre, on the edge between two, at the image's borders.
                0 => ((rng.range(0.0, cols).floor() + 0.5) / cols, rng.f64()),
                1 => (rng.f64(), rng.range(0.0, rows).floor() / rows),
                2 => (0.0, 1.0),
                3 => (rng.range(-0.5, 0.0), rng.range(1.0, 1.5)),
                _ => (rng.f64(), rng.f64()),
            };
            [u as f32, v as f32, rng.range(0.05, 100.0) as f32]
        })
        .collect();
    let tokens: Vec<f32> = (0..x_shape.iter().product::<usize>())
        .map(|_| rng.range(-4.0, 4.0) as f32)
        .collect();
    let inputs = tvec![
        Tensor::from_shape(&anchors_shape, &anchor_values)?.into_tvalue(),
        Tensor::from_shape(&x_shape, &tokens)?.into_tvalue(),
    ];
    let want = plan.run(inputs.clone())?;
    let got = op.run(&inputs)?;
    let (want, got) = (want[0].try_as_plain_ram()?, got[0].try_as_plain_ram()?);
    let (want, got) = (want.as_slice::<f32>()?, got.as_slice::<f32>()?);
    Ok(want.len() == got.len()
        && want
            .iter()
            .zip(got)
            .all(|(w, g)| w.to_bits() == g.to_bits()))
}
