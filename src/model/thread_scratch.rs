//! The state of nexo's ops that run with one scratch per thread of the worker pool.
//!
//! Why one type: six ops kept the same state by hand — a vector of scratches, grown on
//! the first run in a larger pool (the warm-up frames, so that the frame loop allocates
//! nothing), a fresh set for a call out of a plan (constant folding, tests), nothing carried
//! from one turn to the next.

use std::fmt::Debug;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

use crate::kernels::workers::current_threads;

/// An op that runs with one scratch per thread of the current worker pool.
pub trait ThreadScratch: Op + Sized {
    type Scratch: Debug + Clone + Send + 'static;

    /// One thread's scratch.
    fn thread_scratch(&self) -> Self::Scratch;

    /// Runs the op with `scratch[t]` for thread t of the current pool.
    fn run_with(
        &self,
        inputs: &[TValue],
        scratch: &mut [Self::Scratch],
    ) -> TractResult<TVec<TValue>>;
}

/// The plan's state of a [`ThreadScratch`] op: reserved when tract spawns the state, grown
/// on the first run in a larger pool.
pub struct ScratchState<O: ThreadScratch> {
    scratch: Vec<O::Scratch>,
}

// By hand: derived ones would ask the op itself to be `Clone` / `Debug` too.
impl<O: ThreadScratch> Clone for ScratchState<O> {
    fn clone(&self) -> Self {
        ScratchState {
            scratch: self.scratch.clone(),
        }
    }
}

impl<O: ThreadScratch> Debug for ScratchState<O> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ScratchState")
            .field("op", &std::any::type_name::<O>())
            .field("threads", &self.scratch.len())
            .finish()
    }
}

impl<O: ThreadScratch + 'static> OpState for ScratchState<O> {
    fn eval(
        &mut self,
        _ctx: &EvalContext,
        op: &dyn Op,
        inputs: TVec<TValue>,
    ) -> TractResult<TVec<TValue>> {
        let op = op
            .downcast_ref::<O>()
            .with_context(|| format!("{}'s state with another op", std::any::type_name::<O>()))?;
        let threads = current_threads();
        if self.scratch.len() < threads {
            self.scratch.resize_with(threads, || op.thread_scratch());
        }
        op.run_with(&inputs, &mut self.scratch)
    }

    fn reset_lanes(&mut self, _lanes: &[LaneId]) -> TractResult<()> {
        // Scratch only: nothing is carried from one turn to the next.
        Ok(())
    }
}

/// `EvalOp::state` of a [`ThreadScratch`] op.
pub fn state<O: ThreadScratch + 'static>(op: &O) -> TractResult<Option<Box<dyn OpState>>> {
    Ok(Some(Box::new(ScratchState::<O> {
        scratch: vec![op.thread_scratch()],
    })))
}

/// `EvalOp::eval` of a [`ThreadScratch`] op out of a plan: scratch for this one call.
pub fn eval_once<O: ThreadScratch>(op: &O, inputs: &[TValue]) -> TractResult<TVec<TValue>> {
    let mut scratch: Vec<O::Scratch> = (0..current_threads())
        .map(|_| op.thread_scratch())
        .collect();
    op.run_with(inputs, &mut scratch)
}
