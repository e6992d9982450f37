//! `NexoAttention`: nexo's fused attention operator inside tract. It replaces the
//! `EinSum(q, k) [+ bias] → Softmax(key axis) → EinSum(·, v)` subgraph that tract makes of
//! the model's `MatMul → Softmax → MatMul` (see [`super::passes::fused_attention`]) and runs
//! [`crate::kernels::attention`] on the tensors as they are laid out: every input axis has a
//! role (a batch axis, the query axis, the key axis, the head dim or the value dim), so no
//! transpose is needed around it. The (batch, head) problems, in chunks of query rows, are
//! the tasks of the runtime's worker pool. Scratch comes from the op's state, one per
//! thread, reserved when tract spawns the plan's state (and for more threads on the first
//! run in a larger pool); a run allocates only the output tensor (like every tract op).

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

use crate::kernels::attention::{
    attention_with, AttentionScratch, KernelPath, Mat, MatMut, Scores, ROWS,
};
use crate::kernels::workers::run_with_slots_try;

/// The output buffer's pointer, shared by the tasks of one run (each writes its own rows).
#[derive(Clone, Copy)]
struct SharedOut(*mut f32);
// SAFETY: used only inside `NexoAttention::run`, whose tasks write disjoint elements.
unsafe impl Send for SharedOut {}
// SAFETY: as above.
unsafe impl Sync for SharedOut {}
impl SharedOut {
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// What an axis of one of the op's tensors stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Role {
    /// The i-th batch axis (in the order of the scores tensor).
    Batch(u8),
    /// Lq.
    Query,
    /// Lk.
    Key,
    /// The q·k contraction dim.
    Dim,
    /// The value (output feature) dim.
    ValueDim,
    /// An axis of size 1 that only some of the tensors have: tract's declutter drops or adds
    /// the camera axis of a one-camera network on one side of an EinSum. It addresses
    /// nothing (its stride is never used).
    Unit,
}

/// Most batch axes the op handles (the model has one or two: cameras, heads).
pub(crate) const MAX_BATCH_AXES: usize = 6;

/// `out = softmax(q·kᵀ + bias) · v` with the softmax over the key axis.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct NexoAttention {
    /// Sizes of the batch axes.
    pub batch: TVec<usize>,
    pub lq: usize,
    pub lk: usize,
    pub d: usize,
    pub dv: usize,
    /// Axis roles of q, k, v, the optional bias and the output (size-1 axes broadcast).
    pub q: TVec<Role>,
    pub k: TVec<Role>,
    pub v: TVec<Role>,
    pub bias: Option<TVec<Role>>,
    pub out: TVec<Role>,
    /// How the scores are formed: f32, or integer in an int8 network ([`int8_scores`]).
    pub scores: Scores,
}

impl NexoAttention {
    fn size(&self, role: Role) -> usize {
        match role {
            Role::Batch(i) => self.batch[i as usize],
            Role::Query => self.lq,
            Role::Key => self.lk,
            Role::Dim => self.d,
            Role::ValueDim => self.dv,
            Role::Unit => 1,
        }
    }

    /// The output shape.
    pub fn output_shape(&self) -> TVec<usize> {
        self.out.iter().map(|r| self.size(*r)).collect()
    }

    /// Checks a tensor shape against the roles; returns its stride per role (0 where
    /// absent or broadcast), indexed by [`role_index`].
    fn strides(&self, roles: &[Role], shape: &[usize]) -> TractResult<[usize; MAX_BATCH_AXES + 4]> {
        ensure!(
            roles.len() == shape.len(),
            "rank {} for roles {:?}",
            shape.len(),
            roles
        );
        let mut strides = [0usize; MAX_BATCH_AXES + 4];
        let mut s = 1usize;
        for (role, &dim) in roles.iter().zip(shape).rev() {
            let want = self.size(*role);
            ensure!(
                dim == want || dim == 1,
                "axis {role:?} has {dim} elements, expected {want}"
            );
            // (A Unit axis has one element, checked above: it has no slot.)
            if let (true, Some(i)) = (dim != 1, role_index(*role)) {
                strides[i] = s;
            }
            s *= dim;
        }
        Ok(strides)
    }

    fn check_facts(&self, inputs: &[&TypedFact]) -> TractResult<()> {
        ensure!(
            inputs.len() == 3 + self.bias.is_some() as usize,
            "{} inputs",
            inputs.len()
        );
        ensure!(self.batch.len() <= MAX_BATCH_AXES);
        let mut roles: TVec<&[Role]> = tvec![&self.q[..], &self.k[..], &self.v[..]];
        if let Some(b) = &self.bias {
            roles.push(b);
        }
        for (fact, roles) in inputs.iter().zip(roles) {
            ensure!(fact.datum_type == f32::datum_type(), "not f32: {fact:?}");
            let shape = fact
                .shape
                .as_concrete()
                .with_context(|| format!("symbolic shape {fact:?}"))?;
            self.strides(roles, shape)?;
        }
        Ok(())
    }

    /// Tasks of a run on `threads` threads: every (batch, head) problem in chunks of query
    /// rows, enough of them to share among a few threads, or whole problems on one thread
    /// (each task packs its problem's keys and values again: the two global-attention
    /// nodes, two problems each, would pack them six times). The rows of a chunk start at a
    /// multiple of the kernel's row block and every row is computed on its own, so the
    /// output is the same bits however the rows are chunked.
    pub fn query_chunk(&self, threads: usize) -> usize {
        if threads <= 1 {
            return self.lq.div_ceil(ROWS).max(1) * ROWS;
        }
        const TARGET_TASKS: usize = 12;
        let problems: usize = self.batch.iter().product::<usize>().max(1);
        let chunks = TARGET_TASKS.div_ceil(problems).max(1);
        self.lq.div_ceil(chunks).div_ceil(ROWS).max(1) * ROWS
    }

    /// Runs the op with one scratch per thread of the current worker pool (no allocation
    /// besides the output tensor).
    pub fn run(
        &self,
        inputs: &[TValue],
        scratch: &mut [AttentionScratch],
    ) -> TractResult<TVec<TValue>> {
        ensure!(
            inputs.len() == 3 + self.bias.is_some() as usize,
            "{} inputs",
            inputs.len()
        );
        let views = inputs
            .iter()
            .map(|t| t.try_as_plain_ram().and_then(|v| v.as_slice::<f32>()));
        let mut slices: [&[f32]; 4] = [&[]; 4];
        for (dst, s) in slices.iter_mut().zip(views) {
            *dst = s?;
        }
        let sq = self.strides(&self.q, inputs[0].shape())?;
        let sk = self.strides(&self.k, inputs[1].shape())?;
        let sv = self.strides(&self.v, inputs[2].shape())?;
        let sb = match &self.bias {
            Some(b) => Some(self.strides(b, inputs[3].shape())?),
            None => None,
        };
        let shape = self.output_shape();
        let mut output = crate::kernels::output_for_overwrite(&shape)?;
        let so = self.strides(&self.out, &shape)?;
        {
            let mut plain = output.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            let (out_ptr, out_len) = (SharedOut(out.as_mut_ptr()), out.len());
            let nb: usize = self.batch.iter().product();
            let (q, k, d, e) = (QUERY, KEY, DIM, VALUE_DIM);
            let chunk = self.query_chunk(crate::kernels::workers::current_threads());
            let chunks = self.lq.div_ceil(chunk).max(1);
            let task = |t: usize, scratch: &mut AttentionScratch| {
                let (bi, ci) = (t / chunks, t % chunks);
                let (r0, r1) = (ci * chunk, ((ci + 1) * chunk).min(self.lq));
                // Row-major decomposition of bi over the batch axes.
                let (mut oq, mut ok, mut ov, mut ob, mut oo) = (0, 0, 0, 0, 0);
                let mut rest = bi;
                for (i, &n) in self.batch.iter().enumerate().rev() {
                    let idx = rest % n;
                    rest /= n;
                    oq += idx * sq[i];
                    ok += idx * sk[i];
                    ov += idx * sv[i];
                    oo += idx * so[i];
                    if let Some(sb) = &sb {
                        ob += idx * sb[i];
                    }
                }
                let bias = sb.as_ref().map(|sb| Mat {
                    data: slices[3],
                    offset: ob + r0 * sb[q],
                    rows: r1 - r0,
                    cols: self.lk,
                    row_stride: sb[q],
                    col_stride: sb[k],
                });
                // SAFETY: the output buffer outlives the job; this task writes only the
                // rows r0..r1 of problem bi, which no other task addresses (the strides
                // come from the output's dense shape, so distinct (problem, row, column)
                // are distinct elements), and nothing reads the buffer during the job.
                let mut o = unsafe {
                    MatMut::shared(
                        out_ptr.get(),
                        out_len,
                        oo + r0 * so[q],
                        r1 - r0,
                        self.dv,
                        so[q],
                        so[e],
                    )
                };
                attention_with(
                    KernelPath::detect(),
                    self.scores,
                    Mat {
                        data: slices[0],
                        offset: oq + r0 * sq[q],
                        rows: r1 - r0,
                        cols: self.d,
                        row_stride: sq[q],
                        col_stride: sq[d],
                    },
                    Mat {
                        data: slices[1],
                        offset: ok,
                        rows: self.lk,
                        cols: self.d,
                        row_stride: sk[k],
                        col_stride: sk[d],
                    },
                    Mat {
                        data: slices[2],
                        offset: ov,
                        rows: self.lk,
                        cols: self.dv,
                        row_stride: sv[k],
                        col_stride: sv[e],
                    },
                    bias,
                    &mut o,
                    scratch,
                )
            };
            let all = run_with_slots_try(scratch, nb * chunks, &task)
                .map_err(|e| format_err!("{}: {e}", self.name()))?;
            ensure!(
                all,
                "{}: a problem's views did not fit (shapes checked at planning)",
                self.name()
            );
        }
        Ok(tvec!(output.into_tvalue()))
    }

    /// Scratch for this op's shapes.
    pub fn scratch(&self) -> AttentionScratch {
        AttentionScratch::for_scores(self.lk, self.d, self.dv, self.scores)
    }
}

/// Gives every [`NexoAttention`] of `model` integer scores (the int8 network's attention,
/// [`crate::kernels::attention::int8`]); returns how many. Where the CPU has no SIMD
/// integer kernel for them ([`crate::kernels::attention::int8_scores_fast`]), it changes
/// nothing and returns 0: the portable integer loop would be slower than the f32 SIMD
/// paths.
pub fn int8_scores(model: &mut TypedModel) -> usize {
    if !crate::kernels::attention::int8_scores_fast() {
        return 0;
    }
    set_scores(model, Scores::Int8)
}

/// Sets how every [`NexoAttention`] of `model` forms its products; returns how many.
fn set_scores(model: &mut TypedModel, scores: Scores) -> usize {
    let mut n = 0;
    for node in model.nodes.iter_mut() {
        if let Some(op) = node.op.downcast_mut::<NexoAttention>() {
            op.scores = scores;
            n += 1;
        }
    }
    n
}

/// Gives every [`NexoAttention`] of `model` bf16 products
/// ([`crate::kernels::attention::bfloat16`]); returns how many. Where the CPU has no AVX-512
/// BF16 ([`crate::kernels::attention::bf16_fast`]) it changes nothing and returns 0: the
/// portable bf16 loop would be slower than the f32 SIMD paths.
pub fn bf16_products(model: &mut TypedModel) -> usize {
    if !crate::kernels::attention::bf16_fast() {
        return 0;
    }
    set_scores(model, Scores::Bf16)
}

/// Slots of the four non-batch roles in the per-role stride arrays (after the batch axes).
const QUERY: usize = MAX_BATCH_AXES;
const KEY: usize = MAX_BATCH_AXES + 1;
const DIM: usize = MAX_BATCH_AXES + 2;
const VALUE_DIM: usize = MAX_BATCH_AXES + 3;

/// Index of a role in the per-role stride arrays: batch axes first, then the four others;
/// none for [`Role::Unit`], which addresses nothing.
pub fn role_index(r: Role) -> Option<usize> {
    match r {
        Role::Batch(i) => Some(i as usize),
        Role::Query => Some(QUERY),
        Role::Key => Some(KEY),
        Role::Dim => Some(DIM),
        Role::ValueDim => Some(VALUE_DIM),
        Role::Unit => None,
    }
}

impl Op for NexoAttention {
    fn name(&self) -> StaticName {
        "NexoAttention".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "batch {:?}, Lq {}, Lk {}, d {}, dv {}, bias {}, scores {}",
            self.batch,
            self.lq,
            self.lk,
            self.d,
            self.dv,
            self.bias.is_some(),
            self.scores.name()
        )])
    }

    op_as_typed_op!();
}

impl TypedOp for NexoAttention {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        self.check_facts(inputs)?;
        Ok(tvec!(f32::fact(self.output_shape())))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let nb: usize = self.batch.iter().product();
        let fma = nb * self.lq * self.lk * (self.d + self.dv);
        Ok(tvec!((Cost::FMA(f32::datum_type()), fma.into())))
    }

    as_op!();
}

impl super::thread_scratch::ThreadScratch for NexoAttention {
    type Scratch = AttentionScratch;

    fn thread_scratch(&self) -> AttentionScratch {
        NexoAttention::scratch(self)
    }

    fn run_with(
        &self,
        inputs: &[TValue],
        scratch: &mut [AttentionScratch],
    ) -> TractResult<TVec<TValue>> {
        self.run(inputs, scratch)
    }
}

impl EvalOp for NexoAttention {
    op_out_of_plan!();

    /// Out of a plan (constant folding, tests): scratch for this one call.
    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        super::thread_scratch::eval_once(self, &inputs)
    }

    fn state(&self, _ctx: &EvalContext) -> TractResult<Option<Box<dyn OpState>>> {
        super::thread_scratch::state(self)
    }
}

/// One attention problem as tract's unfused subgraph, `EinSum(q, k) [+ bias] →
/// Softmax(axis) → EinSum(·, v)` with the given einsum expressions and input shapes: what
/// [`super::passes::fused_attention`] matches, and the reference the fused op is tested and
/// benchmarked against.
pub fn reference_subgraph(
    shapes: [&[usize]; 3],
    bias: Option<&[usize]>,
    qk: &str,
    pv: &str,
    axis: usize,
) -> TractResult<TypedModel> {
    use tract_onnx::tract_core::ops::einsum::EinSum;
    use tract_onnx::tract_core::ops::math::add;
    use tract_onnx::tract_core::ops::nn::{Softmax, SoftmaxKind};
    let mut m = TypedModel::default();
    let q = m.add_source("q", f32::fact(shapes[0]))?;
    let k = m.add_source("k", f32::fact(shapes[1]))?;
    let v = m.add_source("v", f32::fact(shapes[2]))?;
    let mut s = m.wire_node("qk", EinSum::new(qk.parse()?, f32::datum_type()), &[q, k])?[0];
    if let Some(b) = bias {
        let b = m.add_source("bias", f32::fact(b))?;
        s = m.wire_node("add", add(), &[s, b])?[0];
    }
    let a = m.wire_node(
        "softmax",
        Softmax::new(tvec![axis], None, SoftmaxKind::Softmax),
        &[s],
    )?[0];
    let o = m.wire_node("pv", EinSum::new(pv.parse()?, f32::datum_type()), &[a, v])?[0];
    m.select_output_outlets(&[o])?;
    Ok(m)
}
