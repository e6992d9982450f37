//! The machine's matmul peak as tract reaches it: one large MatMul (f32, and i8×i8→i32),
//! planned and run by tract on this CPU with the same thread count as the model.

use std::time::Instant;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::einsum::EinSum;

fn run_peak(dt: DatumType, n: usize, threads: usize, reps: usize) -> TractResult<f64> {
    let mut m = TypedModel::default();
    let a = m.add_source("a", dt.fact([n, n]))?;
    let b = Tensor::zero_dt(dt, &[n, n])?;
    let b = m.add_const("b", b)?;
    let operating = if dt == f32::datum_type() {
        f32::datum_type()
    } else {
        i32::datum_type()
    };
    let axes: tract_onnx::tract_core::axes::AxesMapping = "mk,kn->mn".parse()?;
    let c = m.wire_node("mm", EinSum::new(axes, operating), &[a, b])?;
    m.select_output_outlets(&c)?;
    let executor = (threads > 1)
        .then(|| tract_onnx::tract_core::tract_linalg::multithread::Executor::multithread(threads));
    let plan = m
        .into_optimized()?
        .into_runnable_with_options(&RunOptions {
            executor,
            ..Default::default()
        })?;
    let mut input = Tensor::zero_dt(dt, &[n, n])?;
    if dt == f32::datum_type() {
        input
            .try_as_plain_ram_mut()?
            .as_slice_mut::<f32>()?
            .iter_mut()
            .enumerate()
            .for_each(|(i, x)| *x = (i % 7) as f32);
    }
    let input = input.into_tvalue();
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t = Instant::now();
        plan.run(tvec![input.clone()])?;
        best = best.min(t.elapsed().as_secs_f64());
    }
    Ok(2.0 * (n * n * n) as f64 / best / 1e9)
}

/// Best-of-`reps` GFLOP/s of an n×n×n f32 matmul.
pub fn f32_peak_gflops(threads: usize) -> Option<f64> {
    run_peak(f32::datum_type(), 512, threads, 12).ok()
}

/// Best-of-`reps` GOP/s of an n×n×n i8 matmul accumulating in i32 (`None` when tract
/// cannot plan it on this build).
pub fn int8_peak_gops(threads: usize) -> Option<f64> {
    run_peak(i8::datum_type(), 512, threads, 12).ok()
}
