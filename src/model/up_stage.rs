//! `NexoUpStage`: one ×2 stage of the depth head — the transposed convolution with the 1×1
//! skip convolutions it adds and its ReLU ([`super::deconv::NexoDeconv`]), then the 1×1
//! convolutions after it ([`super::pointwise::NexoPointwiseConv`]) — as one op that runs
//! the whole chain a band of rows at a time.
//!
//! Why: at the head's last stage (80 × 144 per camera) each of these ops read and wrote a
//! whole 16-channel map of six cameras (4.4 MB) that the next op read again. On Zen 5 the
//! four ops took 2.0–2.3 ms of the frame for ~80 M multiply-adds (~35 GMAC/s), where the
//! 1×1 kernel runs `up2`'s product at ~90 GMAC/s on data in cache. Here a band of output
//! rows goes through every step while it sits in the thread's scratch (a few hundred kB),
//! and only the stage's inputs and its last output touch memory (docs/performance.md,
//! lever 32).
//!
//! Every element gets the operations of the separate ops in the same order (the 1×1
//! kernel forms a pixel the same way whatever its position in a call, the scatter is
//! element-wise): the op is bitwise the chain it replaces.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

use super::deconv::NexoDeconv;
use super::passes::sole_consumer;
use super::pointwise::NexoPointwiseConv;
use crate::kernels::deconv::{scatter, DeconvStep};
use crate::kernels::pointwise::{pointwise, pointwise_strided, PointwiseWeights};
use crate::kernels::workers::par_chunks_with_slots_try;

/// Input rows of the transposed convolution per band (its output has `kh` times as many).
const BAND_ROWS: usize = 4;

/// The stage: `deconv` (whose `Add(j)` steps add `skips[j]` of op input `1 + j`), then
/// `after` in order (none: the sum is the output).
#[derive(Debug, Clone, PartialEq)]
pub struct NexoUpStage {
    pub deconv: NexoDeconv,
    /// The 1×1 convolutions whose outputs the deconvolution adds, their input shapes
    /// `[N, C_j, H·kh, W·kw]`.
    pub skips: TVec<NexoPointwiseConv>,
    pub after: TVec<Arc<PointwiseWeights>>,
}

// Weights and biases are finite model constants (never NaN), so equality is an equivalence.
impl Eq for NexoUpStage {}

/// One thread's band buffers.
#[derive(Debug, Clone)]
pub struct Scratch {
    x: Vec<f32>,
    cols: Vec<f32>,
    skip_in: Vec<f32>,
    skip_out: Vec<Vec<f32>>,
    /// Ping-pong buffers of the chain.
    a: Vec<f32>,
    b: Vec<f32>,
}

impl NexoUpStage {
    pub fn output_shape(&self) -> [usize; 4] {
        let mut s = self.deconv.output_shape();
        if let Some(last) = self.after.last() {
            s[1] = last.outputs();
        }
        s
    }

    /// Band buffers for one thread.
    pub fn scratch(&self) -> Scratch {
        let [_, c, _, w] = self.deconv.input_shape;
        let [kh, kw] = self.deconv.kernel;
        let band = BAND_ROWS * w;
        let out_band = band * kh * kw;
        let widest = self
            .after
            .iter()
            .map(|p| p.outputs())
            .chain([self.deconv.outputs])
            .max()
            .unwrap_or(0);
        Scratch {
            x: vec![0.0; c * band],
            cols: vec![0.0; self.deconv.weights.outputs() * band],
            skip_in: vec![
                0.0;
                self.skips
                    .iter()
                    .map(|s| s.input_shape[1])
                    .max()
                    .unwrap_or(0)
                    * out_band
            ],
            skip_out: self
                .skips
                .iter()
                .map(|_| vec![0.0; self.deconv.outputs * out_band])
                .collect(),
            a: vec![0.0; widest * out_band],
            b: vec![0.0; widest * out_band],
        }
    }

    /// Runs the op with one scratch per thread of the current pool (no allocation besides
    /// the output tensor).
    pub fn run(&self, inputs: &[TValue], slots: &mut [Scratch]) -> TractResult<TVec<TValue>> {
        ensure!(
            inputs.len() == 1 + self.skips.len(),
            "NexoUpStage: {} inputs",
            inputs.len()
        );
        let check = |t: &TValue, shape: &[usize]| {
            ensure!(
                t.datum_type() == f32::datum_type() && t.shape() == shape,
                "NexoUpStage: input {:?} {:?}, expected f32 {:?}",
                t.datum_type(),
                t.shape(),
                shape
            );
            Ok(())
        };
        check(&inputs[0], &self.deconv.input_shape)?;
        for (t, s) in inputs[1..].iter().zip(&self.skips) {
            check(t, &s.input_shape)?;
        }
        let x = inputs[0].try_as_plain_ram()?.as_slice::<f32>()?;
        let mut skips: TVec<&[f32]> = tvec![];
        for t in &inputs[1..] {
            skips.push(t.try_as_plain_ram()?.as_slice::<f32>()?);
        }
        let out_shape = self.output_shape();
        let image_out: usize = out_shape[1..].iter().product();
        let mut output = crate::kernels::output_for_overwrite(&out_shape)?;
        {
            let mut plain = output.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            let all = par_chunks_with_slots_try(out, image_out, slots, &|i, ys, s| {
                self.image(i, x, &skips, ys, s)
            })
            .map_err(|e| format_err!("NexoUpStage: {e}"))?;
            ensure!(all, "NexoUpStage: an image's buffers did not fit");
        }
        Ok(tvec!(output.into_tvalue()))
    }

    /// Image `i`, band after band of input rows.
    fn image(
        &self,
        i: usize,
        x: &[f32],
        skips: &[&[f32]],
        ys: &mut [f32],
        s: &mut Scratch,
    ) -> Result<(), crate::kernels::pointwise::PointwiseError> {
        use crate::kernels::pointwise::PointwiseError as E;
        let [_, c, h, w] = self.deconv.input_shape;
        let [kh, kw] = self.deconv.kernel;
        let (oh, ow) = (h * kh, w * kw);
        let xi = x
            .get(i * c * h * w..(i + 1) * c * h * w)
            .ok_or(E("input"))?;
        for r0 in (0..h).step_by(BAND_ROWS) {
            let br = BAND_ROWS.min(h - r0);
            let (band, out_band) = (br * w, br * w * kh * kw);
            // The band's rows of every input channel, dense.
            let xb = s.x.get_mut(..c * band).ok_or(E("scratch"))?;
            for (ch, dst) in xb.chunks_exact_mut(band).enumerate() {
                dst.copy_from_slice(&xi[ch * h * w + r0 * w..][..band]);
            }
            let cols = s
                .cols
                .get_mut(..self.deconv.weights.outputs() * band)
                .ok_or(E("scratch"))?;
            pointwise(&self.deconv.weights, xb, band, cols)?;
            // The skip convolutions over the band's output rows.
            for ((skip, input), sout) in self.skips.iter().zip(skips).zip(s.skip_out.iter_mut()) {
                let cj = skip.input_shape[1];
                let img = input
                    .get(i * cj * oh * ow..(i + 1) * cj * oh * ow)
                    .ok_or(E("skip"))?;
                let sin = s.skip_in.get_mut(..cj * out_band).ok_or(E("scratch"))?;
                for (ch, dst) in sin.chunks_exact_mut(out_band).enumerate() {
                    dst.copy_from_slice(&img[ch * oh * ow + r0 * kh * ow..][..out_band]);
                }
                let so = sout
                    .get_mut(..skip.weights.outputs() * out_band)
                    .ok_or(E("scratch"))?;
                pointwise(&skip.weights, sin, out_band, so)?;
            }
            let extra: TVec<&[f32]> = s
                .skip_out
                .iter()
                .map(|v| &v[..self.deconv.outputs * out_band])
                .collect();
            let f =
                s.a.get_mut(..self.deconv.outputs * out_band)
                    .ok_or(E("scratch"))?;
            scatter(
                cols,
                &self.deconv.bias,
                [br, w],
                [kh, kw],
                &self.deconv.steps,
                &extra,
                f,
            );
            if self.after.is_empty() {
                // The sum itself is the stage's output: its rows into the image's.
                for (o, band) in f.chunks_exact(out_band).enumerate() {
                    let at = o * oh * ow + r0 * kh * ow;
                    ys.get_mut(at..at + out_band)
                        .ok_or(E("output"))?
                        .copy_from_slice(band);
                }
                continue;
            }
            // The 1×1 chain, the last one into the image's output rows.
            let (mut src, mut dst) = (&mut s.a, &mut s.b);
            let mut ch = self.deconv.outputs;
            let last = self.after.len().saturating_sub(1);
            for (k, p) in self.after.iter().enumerate() {
                let xin = src.get(..ch * out_band).ok_or(E("scratch"))?;
                if k == last {
                    let at = r0 * kh * ow;
                    let o = ys.get_mut(at..).ok_or(E("output"))?;
                    pointwise_strided(p, xin, out_band, o, oh * ow)?;
                } else {
                    let o = dst.get_mut(..p.outputs() * out_band).ok_or(E("scratch"))?;
                    pointwise(p, xin, out_band, o)?;
                    std::mem::swap(&mut src, &mut dst);
                }
                ch = p.outputs();
            }
        }
        Ok(())
    }
}

impl Op for NexoUpStage {
    fn name(&self) -> StaticName {
        "NexoUpStage".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let mut lines = self.deconv.info()?;
        lines.push(format!(
            "{} skip 1×1 convolutions, then {} 1×1 convolutions, {BAND_ROWS} input rows a band",
            self.skips.len(),
            self.after.len()
        ));
        Ok(lines)
    }

    op_as_typed_op!();
}

impl TypedOp for NexoUpStage {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(
            inputs.len() == 1 + self.skips.len(),
            "{} inputs",
            inputs.len()
        );
        super::pointwise::check_single_input(&inputs[..1], &self.deconv.input_shape)?;
        for (f, s) in inputs[1..].iter().zip(&self.skips) {
            super::pointwise::check_single_input(&[f], &s.input_shape)?;
        }
        Ok(tvec!(f32::fact(self.output_shape())))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let [n, c, h, w] = self.deconv.input_shape;
        let [kh, kw] = self.deconv.kernel;
        let px = n * h * w * kh * kw;
        let mut fma = n * h * w * c * self.deconv.weights.outputs();
        for s in &self.skips {
            fma += px * s.weights.inputs() * s.weights.outputs();
        }
        for p in &self.after {
            fma += px * p.inputs() * p.outputs();
        }
        Ok(tvec!((Cost::FMA(f32::datum_type()), fma.into())))
    }

    as_op!();
}

impl super::thread_scratch::ThreadScratch for NexoUpStage {
    type Scratch = Scratch;

    fn thread_scratch(&self) -> Scratch {
        NexoUpStage::scratch(self)
    }

    fn run_with(&self, inputs: &[TValue], scratch: &mut [Scratch]) -> TractResult<TVec<TValue>> {
        self.run(inputs, scratch)
    }
}

impl EvalOp for NexoUpStage {
    op_out_of_plan!();

    /// Out of a plan (constant folding, tests): scratch for this one call.
    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        super::thread_scratch::eval_once(self, &inputs)
    }

    fn state(&self, _ctx: &EvalContext) -> TractResult<Option<Box<dyn OpState>>> {
        super::thread_scratch::state(self)
    }
}

/// Replaces each [`NexoDeconv`] whose every `Add` step adds the output of a
/// [`NexoPointwiseConv`] that feeds only it — with the chain of `NexoPointwiseConv` after
/// it (each the sole consumer of the one before; possibly none) — by one [`NexoUpStage`]
/// reading the deconvolution's input and the skips' inputs, when there is a skip or a
/// chain to keep in cache. Returns the number replaced.
pub fn fused_up_stage(model: &mut TypedModel) -> TractResult<usize> {
    let mut fused = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some(deconv) = node.op_as::<NexoDeconv>() else {
            continue;
        };
        // Each Add(j) reads node input 1 + j: a 1×1 convolution's output used here alone.
        let mut skips: TVec<NexoPointwiseConv> = tvec![];
        let mut skip_inputs: TVec<OutletId> = tvec![];
        let adds = deconv
            .steps
            .iter()
            .filter(|s| matches!(s, DeconvStep::Add(_)))
            .count();
        for j in 0..adds {
            let src = node.inputs[1 + j];
            let producer = model.node(src.node);
            match producer.op_as::<NexoPointwiseConv>() {
                Some(p)
                    if sole_consumer(model, src).is_some()
                        && p.output_shape()[..] == deconv.output_shape()[..] =>
                {
                    skips.push(p.clone());
                    skip_inputs.push(producer.inputs[0]);
                }
                _ => break,
            }
        }
        if skips.len() != adds {
            continue;
        }
        // The 1×1 chain after it.
        let mut after: TVec<Arc<PointwiseWeights>> = tvec![];
        let mut out = OutletId::new(id, 0);
        let mut channels = deconv.outputs;
        while let Some(inlet) = sole_consumer(model, out) {
            let next = model.node(inlet.node);
            let Some(p) = next.op_as::<NexoPointwiseConv>() else {
                break;
            };
            if p.weights.inputs() != channels || p.input_shape[2..] != deconv.output_shape()[2..] {
                break;
            }
            channels = p.weights.outputs();
            after.push(p.weights.clone());
            out = OutletId::new(next.id, 0);
        }
        // Something to keep in cache: a skip's output, or the sum the chain reads.
        if (after.is_empty() && skips.is_empty()) || model.outputs.contains(&OutletId::new(id, 0)) {
            continue;
        }
        let op = NexoUpStage {
            deconv: deconv.clone(),
            skips,
            after,
        };
        let mut patch = TypedModelPatch::default();
        let mut inputs = tvec![patch.tap_model(model, node.inputs[0])?];
        for s in skip_inputs {
            inputs.push(patch.tap_model(model, s)?);
        }
        let name = format!("{}.nexo_up_stage", model.node(out.node).name);
        let wired = patch.wire_node(name, op, &inputs)?;
        patch.shunt_outside(model, out, wired[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok(fused)
}
