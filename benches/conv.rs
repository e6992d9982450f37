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
    stems_int8(rounds, &mut seed);
}

/// The int8 network's stems, stage by stage, on one band loop over 6 images, interleaved:
/// the f32 convolution (unfold, then the 1×1 kernel), the int8 one in two steps (unfold,
/// quantize into quads, integer product) and in one (unfold straight into quads, product).
fn stems_int8(rounds: usize, seed: &mut u64) {
    use nexo::kernels::conv_int8::{pack, product, quantize_plane, unfold_pack, ConvQuantWeights};
    use nexo::kernels::linear_int8::Int8Path;
    use nexo::kernels::pointwise::{pointwise_strided, PointwiseWeights};
    use nexo::kernels::unfold::{unfold_rows, Window};
    let stems: [(&str, usize, [usize; 2], usize); 2] = [
        ("stem1 3×3/2 3→16", 3, [160, 288], 16),
        ("stem2 3×3/2 16→32", 16, [80, 144], 32),
    ];
    println!(
        "int8 stems ({}), 6 images: median (min) ms",
        Int8Path::detect().name()
    );
    for (name, c, [h, wd], o) in stems {
        let win = Window {
            kernel: [3, 3],
            stride: [2, 2],
            pad: [1, 1],
            input: [h, wd],
            output: [h / 2, wd / 2],
        };
        let k = c * 9;
        let [oh, ow] = win.output;
        let band = (256 / ow).max(1);
        let x = rand(6 * c * h * wd, seed, 1.0);
        let wf = rand(o * k, seed, 0.3);
        let pw = PointwiseWeights::new(&wf, o, k, Some(&rand(o, seed, 0.1))).unwrap();
        let wq: Vec<i8> = wf.iter().map(|v| (v / 0.3 * 63.0).round() as i8).collect();
        let qw =
            ConvQuantWeights::new(o, k, &wq, 127.0 / 1.0, &vec![1e-4; o], &vec![0.0; o]).unwrap();
        let mut cols = vec![0f32; k * band * ow];
        let mut quads = vec![0u32; qw.groups() * band * ow];
        let mut out = vec![0f32; 6 * o * oh * ow];
        let mut plane = vec![0u8; c * h * wd];
        let path = Int8Path::detect();
        let mut stages = |mode: usize| {
            for i in 0..6 {
                let xs = &x[i * c * h * wd..(i + 1) * c * h * wd];
                let ys = &mut out[i * o * oh * ow..(i + 1) * o * oh * ow];
                if mode == 2 || mode == 6 {
                    quantize_plane(&qw, xs, &mut plane).unwrap();
                }
                for oy in (0..oh).step_by(band) {
                    let rows = oy..(oy + band).min(oh);
                    let n = rows.len() * ow;
                    let (cols, quads) = (&mut cols[..k * n], &mut quads[..qw.groups() * n]);
                    match mode {
                        0 => {
                            unfold_rows(xs, c, &win, rows, cols).unwrap();
                            pointwise_strided(&pw, cols, n, &mut ys[oy * ow..], oh * ow).unwrap();
                        }
                        1 => {
                            unfold_rows(xs, c, &win, rows, cols).unwrap();
                            pack(&qw, cols, n, quads).unwrap();
                            product(&qw, path, quads, n, &mut ys[oy * ow..], oh * ow).unwrap();
                        }
                        3 => {
                            unfold_pack(&qw, &plane, c, &win, rows.clone(), quads).unwrap();
                        }
                        6 => {}
                        4 => {
                            product(&qw, path, quads, n, &mut ys[oy * ow..], oh * ow).unwrap();
                        }
                        5 => {
                            unfold_rows(xs, c, &win, rows, cols).unwrap();
                        }
                        _ => {
                            if !unfold_pack(&qw, &plane, c, &win, rows.clone(), quads).unwrap() {
                                unfold_rows(xs, c, &win, rows, cols).unwrap();
                                pack(&qw, cols, n, quads).unwrap();
                            }
                            product(&qw, path, quads, n, &mut ys[oy * ow..], oh * ow).unwrap();
                        }
                    }
                }
            }
        };
        let mut t = [vec![], vec![], vec![], vec![], vec![], vec![], vec![]];
        for r in 0..rounds + 3 {
            for (mode, v) in t.iter_mut().enumerate() {
                let t0 = Instant::now();
                stages(mode);
                if r >= 3 {
                    v.push(t0.elapsed().as_secs_f64() * 1e3);
                }
            }
        }
        let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
        let [a, b, cc, d, e, f, qp] = t.map(|mut v| (min(&v), median(&mut v)));
        println!(
            "   parts: quantize the image {:.3} ({:.3}), unfold it into quads {:.3} ({:.3}), integer product {:.3} ({:.3}), f32 unfold {:.3} ({:.3})",
            qp.1, qp.0, d.1, d.0, e.1, e.0, f.1, f.0
        );
        println!(
            "{name:<22} f32 {:7.3} ({:7.3})  int8 two steps {:7.3} ({:7.3})  int8 one pass {:7.3} ({:7.3})",
            a.1, a.0, b.1, b.0, cc.1, cc.0
        );
    }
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
