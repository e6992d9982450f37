//! The machine's matmul peaks: one large f32 MatMul planned and run by tract on this CPU, and
//! one large integer product on nexo's int8 kernel (`kernels::linear_int8`, what an int8
//! network's quantized products run; tract's own i8 matmul is not in an int8 frame). With
//! `threads` > 1 each thread runs its own product at the same time and the throughputs add
//! up: nexo's threads split its own operators, and the library is built without tract's
//! executor threads.

use std::time::Instant;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::einsum::EinSum;

fn plan(n: usize) -> TractResult<(Arc<TypedSimplePlan>, TValue)> {
    let mut m = TypedModel::default();
    let a = m.add_source("a", f32::fact([n, n]))?;
    let b = m.add_const("b", Tensor::zero::<f32>(&[n, n])?)?;
    let axes: tract_onnx::tract_core::axes::AxesMapping = "mk,kn->mn".parse()?;
    let c = m.wire_node("mm", EinSum::new(axes, f32::datum_type()), &[a, b])?;
    m.select_output_outlets(&c)?;
    let plan = m.into_optimized()?.into_runnable()?;
    let mut input = Tensor::zero::<f32>(&[n, n])?;
    input
        .try_as_plain_ram_mut()?
        .as_slice_mut::<f32>()?
        .iter_mut()
        .enumerate()
        .for_each(|(i, x)| *x = (i % 7) as f32);
    Ok((plan, input.into_tvalue()))
}

/// Best-of-`reps` seconds of one n×n×n product on this thread.
fn best_seconds(plan: &Arc<TypedSimplePlan>, input: &TValue, reps: usize) -> TractResult<f64> {
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t = Instant::now();
        plan.run(tvec![input.clone()])?;
        best = best.min(t.elapsed().as_secs_f64());
    }
    Ok(best)
}

fn run_peak(n: usize, threads: usize, reps: usize) -> TractResult<f64> {
    let ops = 2.0 * (n * n * n) as f64;
    let plans = (0..threads.max(1))
        .map(|_| plan(n))
        .collect::<TractResult<Vec<_>>>()?;
    let seconds: Vec<f64> = std::thread::scope(|s| {
        let handles: Vec<_> = plans
            .iter()
            .map(|(p, x)| s.spawn(move || best_seconds(p, x, reps)))
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("probe thread panicked")))
            })
            .collect::<TractResult<Vec<f64>>>()
    })?;
    Ok(seconds.iter().map(|s| ops / s / 1e9).sum())
}

/// Best-of-`reps` GFLOP/s of an n×n×n f32 matmul (summed over `threads` at once).
pub fn f32_peak_gflops(threads: usize) -> Option<f64> {
    run_peak(512, threads, 12).ok()
}

/// Best-of-`reps` GOP/s of an n×n×n integer product on nexo's int8 kernel for this CPU
/// (activations quantized in its prologue, the rescale in its epilogue), with weights of
/// `weight_bits` (7 or 8: AVX2 runs the two differently), summed over `threads` at once.
pub fn int8_peak_gops(threads: usize, weight_bits: u32) -> Option<f64> {
    use crate::kernels::linear_int8::{product, Int8Path, QuantWeights};
    let n = 512;
    let top = (1i32 << (weight_bits.clamp(2, 8) - 1)) - 1;
    let w = QuantWeights::new(
        n,
        n,
        |k, c| ((k * 31 + c * 17) as i32 % (2 * top + 1) - top) as i8,
        1.0,
        &vec![1e-3; n],
        None,
    )
    .ok()?;
    let x: Vec<f32> = (0..n * n).map(|i| (i % 255) as f32 - 127.0).collect();
    let path = Int8Path::detect();
    let ops = 2.0 * (n * n * n) as f64;
    let best = || {
        let mut out = vec![0f32; n * n];
        let mut best = f64::INFINITY;
        for _ in 0..12 {
            let t = Instant::now();
            product(&w, path, &x, n, &mut out);
            best = best.min(t.elapsed().as_secs_f64());
        }
        best
    };
    let seconds: Option<Vec<f64>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads.max(1)).map(|_| s.spawn(best)).collect();
        handles.into_iter().map(|h| h.join().ok()).collect()
    });
    let seconds = seconds?;
    Some(seconds.iter().map(|s| ops / s / 1e9).sum())
}
