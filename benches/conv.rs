//! nexo's convolution ops vs tract's own plan of the same convolution, side by side in one
//! process (interleaved, so that the noise of a shared machine hits both alike), at the
//! shapes of the shipped model for 6 cameras: each 1×1 convolution of the depth head
//! (`NexoPointwiseConv` vs EinSum + bias Add), `stem2` (`NexoConv` vs Im2col + matmul) and
//! the head's two depthwise 3×3 convolutions (`NexoDepthwise` vs `DepthWiseConv`).
//!
//! `cargo bench --bench conv [-- --rounds N]`. Prints medians and the min, in ms.

mod common;
use common::{median, rand};
use std::time::Instant;

use nexo::model::{conv, depthwise, pointwise};
use tract_onnx::prelude::*;

/// Median (and min) ms of tract's plan and of the fused one, interleaved.
fn compare(
    reference: TypedModel,
    fuse: fn(&mut TypedModel) -> TractResult<usize>,
    rounds: usize,
) -> [(f64, f64); 2] {
    let x: Vec<usize> = reference
        .input_fact(0)
        .unwrap()
        .shape
        .as_concrete()
        .unwrap()
        .to_vec();
    let mut seed = 5u64;
    let input: TValue = Tensor::from_shape(&x, &rand(x.iter().product(), &mut seed, 1.0))
        .unwrap()
        .into();
    let tract = reference
        .clone()
        .into_optimized()
        .unwrap()
        .into_runnable()
        .unwrap();
    let mut fused = reference.into_decluttered().unwrap();
    assert_eq!(fuse(&mut fused).unwrap(), 1);
    let fused = fused.into_optimized().unwrap().into_runnable().unwrap();
    let (mut st, mut sf) = (tract.spawn().unwrap(), fused.spawn().unwrap());
    let (mut tt, mut tf) = (vec![], vec![]);
    for _ in 0..rounds.max(3) * 4 {
        for (state, times) in [(&mut st, &mut tt), (&mut sf, &mut tf)] {
            let t = Instant::now();
            drop(state.run(tvec![input.clone()]).unwrap());
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    let (mt, mf) = (min(&tt), min(&tf));
    [(median(&mut tt), mt), (median(&mut tf), mf)]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let rounds = args
        .iter()
        .position(|a| a == "--rounds")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(15usize);
    nexo::kernels::cpu::set_ftz_daz();
    println!("{rounds} interleaved rounds; median (min) ms; 6 cameras");
    let mut seed = 1u64;
    // (name, input shape, output channels) of the head's 1×1 convolutions.
    let pointwise_convs: [(&str, [usize; 4], usize); 7] = [
        ("conv8.pw  48→48 at 1/8", [6, 48, 20, 36], 48),
        ("skip4     32→32 at 1/4", [6, 32, 40, 72], 32),
        ("prior4     2→32 at 1/4", [6, 2, 40, 72], 32),
        ("conv4.pw  32→32 at 1/4", [6, 32, 40, 72], 32),
        ("skip2     16→16 at 1/2", [6, 16, 80, 144], 16),
        ("conv2     16→16 at 1/2", [6, 16, 80, 144], 16),
        ("out       16→8  at 1/2", [6, 16, 80, 144], 8),
    ];
    let (mut sum_t, mut sum_f) = (0.0, 0.0);
    let mut row = |name: &str, [(mt, nt), (mf, nf)]: [(f64, f64); 2]| {
        sum_t += mt;
        sum_f += mf;
        println!(
            "{name:<28} tract {mt:7.3} ({nt:7.3})  nexo {mf:7.3} ({nf:7.3})  x{:.2}",
            mt / mf
        );
    };
    for (name, x, o) in pointwise_convs {
        let w = rand(o * x[1], &mut seed, 1.0);
        let b = rand(o, &mut seed, 1.0);
        let m = pointwise::reference_subgraph(&x, &w, Some(&b)).unwrap();
        row(name, compare(m, pointwise::fused_pointwise, rounds));
    }
    let w = Tensor::from_shape(&[32, 16, 3, 3], &rand(32 * 16 * 9, &mut seed, 1.0)).unwrap();
    let m = conv::reference_subgraph(
        [6, 16, 80, 144],
        &w,
        &rand(32, &mut seed, 1.0),
        [2, 2],
        [1, 1, 1, 1],
    )
    .unwrap();
    row(
        "stem2 3×3/2 16→32 at 1/2",
        compare(m, conv::fused_conv, rounds),
    );
    for (name, x) in [
        ("conv8.dw 3×3 48 at 1/8", [6, 48, 20, 36]),
        ("conv4.dw 3×3 32 at 1/4", [6, 32, 40, 72]),
    ] {
        let c = x[1];
        let w = Tensor::from_shape(&[c, 1, 3, 3], &rand(c * 9, &mut seed, 1.0)).unwrap();
        let m =
            depthwise::reference_subgraph(x, &w, &rand(c, &mut seed, 1.0), [1, 1], [1, 1, 1, 1])
                .unwrap();
        row(name, compare(m, depthwise::fused_depthwise, rounds));
    }
    println!(
        "all ten convolutions of a frame: tract {sum_t:.2} ms, nexo {sum_f:.2} ms (x{:.2})",
        sum_t / sum_f
    );
    kernel_rate(&mut seed);
}

/// The 1×1 kernel alone on operands that stay in L1/L2 (stem2's product for one band of
/// 144 pixels: 32 outputs × 144 inputs), in GFLOP/s: the figure to compare with the
/// roofline probe's matmul peak, free of the convolutions' memory traffic.
fn kernel_rate(seed: &mut u64) {
    use nexo::kernels::pointwise::{pointwise, PointwiseWeights};
    let (o, i, p) = (32, 144, 144);
    let w = PointwiseWeights::new(&rand(o * i, seed, 1.0), o, i, None).unwrap();
    let x = rand(i * p, seed, 1.0);
    let mut out = vec![0f32; o * p];
    let reps = 2000;
    let mut best = f64::INFINITY;
    for _ in 0..7 {
        let t = Instant::now();
        for _ in 0..reps {
            pointwise(&w, &x, p, &mut out).unwrap();
            std::hint::black_box(&mut out);
        }
        best = best.min(t.elapsed().as_secs_f64());
    }
    let flop = 2.0 * (o * i * p * reps) as f64;
    println!(
        "1×1 kernel {o}×{i} on {p} pixels in cache ({:?}): {:.1} GFLOP/s (best of 7)",
        nexo::kernels::cpu::KernelPath::detect(),
        flop / best / 1e9
    );
}
