//! nexo's linear layer, f32 against int8, side by side in one process (interleaved, so that
//! the noise of a shared machine hits both alike), on the kernel path this CPU selects:
//!
//! 1. the bare product (`linear::product_on` against `linear_int8::product`, which also
//!    quantizes the activations) at the weight shapes of the shipped network for 6 cameras
//!    (1,080 token rows), at one large square shape (the kernels' own ceiling) and at the
//!    shapes of one global-attention head's QKᵀ and PV;
//! 2. the whole layer as the network runs it (`linear::linear`: the layer norm before the
//!    product, GELU or the residual after it), f32 and int8 weights of the same values.
//!
//! Prints, per shape, the median and min ms of each, the multiply-accumulates per ns of each
//! and the ratio int8 / f32 of the medians. `cargo bench --bench linear [-- --rounds N]`.

mod common;
use common::{median, rand};
use std::time::Instant;

use nexo::kernels::cpu::KernelPath;
use nexo::kernels::linear::{self, LayerNorm, Linear, LinearWeights, Step, Weights};
use nexo::kernels::linear_int8::{self, Int8Path, QuantWeights};

/// A layer of the network: name, M, K, N, whether a layer norm comes first, the steps after.
type Layer = (&'static str, usize, usize, usize, bool, &'static [Step]);

/// Median and min ms of each closure, run alternately `rounds` times.
fn interleaved(rounds: usize, a: &mut dyn FnMut(), b: &mut dyn FnMut()) -> [(f64, f64); 2] {
    let (mut ta, mut tb) = (vec![], vec![]);
    for _ in 0..3 {
        a();
        b();
    }
    for _ in 0..rounds {
        let t = Instant::now();
        a();
        ta.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        b();
        tb.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    let (ma, mb) = (min(&ta), min(&tb));
    [(median(&mut ta), ma), (median(&mut tb), mb)]
}

/// The same weights as f32 and as int8 (symmetric per column, `bits` bits, as `quantize.py
/// --weight-bits` writes them), with the activation scale of x's range.
fn weights(
    k: usize,
    n: usize,
    bias: bool,
    bits: u32,
    seed: &mut u64,
) -> (LinearWeights, QuantWeights) {
    let top = ((1i32 << (bits - 1)) - 1) as f32;
    let w = rand(k * n, seed, 0.2);
    let b = bias.then(|| rand(n, seed, 0.1));
    let f = LinearWeights::from_kn(&w, k, n, b.as_deref()).unwrap();
    let sw: Vec<f32> = (0..n)
        .map(|c| (0..k).map(|r| w[r * n + c].abs()).fold(0f32, f32::max) / top)
        .collect();
    let sx = 3.0f32 / 127.0;
    let q = |r: usize, c: usize| (w[r * n + c] / sw[c]).round().clamp(-top, top) as i8;
    let scale: Vec<f32> = sw.iter().map(|s| s * sx).collect();
    let i = QuantWeights::new(k, n, q, 1.0 / sx, &scale, b.as_deref()).unwrap();
    (f, i)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let rounds = args
        .iter()
        .position(|a| a == "--rounds")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(60);
    let (path, int8) = (KernelPath::detect(), Int8Path::detect());
    linear::prepare().unwrap();
    println!(
        "f32 kernel {:?}, int8 kernel {}, {rounds} rounds each, interleaved",
        path,
        int8.name()
    );
    let mut seed = 11u64;

    for bits in [8, 7] {
        println!("\nproduct alone, {bits}-bit weights (int8: quantize + integer product + rescale + bias)");
        println!(
            "{:<28} {:>9} {:>9} {:>9} {:>9} {:>8} {:>8} {:>7}",
            "shape M×K×N", "f32 p50", "min", "int8 p50", "min", "f32 MAC", "i8 MAC", "i8/f32"
        );
        // The last two: the global attention's products per head (QKᵀ over d = 32, PV over
        // 1,080 keys) as weight products — what int8 attention would multiply, without its
        // softmax.
        let shapes: [(&str, usize, usize, usize); 8] = [
            ("qkv 1080×64×192", 1080, 64, 192),
            ("proj 1080×64×64", 1080, 64, 64),
            ("mlp.0 1080×64×256", 1080, 64, 256),
            ("mlp.2 1080×256×64", 1080, 256, 64),
            ("SMA keys 1536×64×128", 1536, 64, 128),
            ("square 1024×512×512", 1024, 512, 512),
            ("QKᵀ-shaped 1080×32×1080", 1080, 32, 1080),
            ("PV-shaped 1080×1080×32", 1080, 1080, 32),
        ];
        for (name, m, k, n) in shapes {
            let (wf, wi) = weights(k, n, true, bits, &mut seed);
            let x = rand(m * k, &mut seed, 2.0);
            let (mut of, mut oi) = (vec![0f32; m * n], vec![0f32; m * n]);
            let r = if k * n > 100_000 {
                rounds / 4 + 3
            } else {
                rounds
            };
            let [(fp, fm), (ip, im)] = interleaved(
                r,
                &mut || linear::product_on(&wf, path, &x, m, &mut of),
                &mut || linear_int8::product(&wi, int8, &x, m, &mut oi),
            );
            let macs = (m * k * n) as f64;
            println!(
                "{name:<28} {fp:>9.3} {fm:>9.3} {ip:>9.3} {im:>9.3} {:>8.1} {:>8.1} {:>7.3}",
                macs / (fm * 1e6),
                macs / (im * 1e6),
                ip / fp
            );
        }
    }

    for bits in [8, 7] {
        println!("\nthe layer as the network runs it (layer norm before, GELU / residual after), {bits}-bit weights");
        println!(
            "{:<28} {:>9} {:>9} {:>9} {:>9} {:>7}",
            "layer", "f32 p50", "min", "int8 p50", "min", "i8/f32"
        );
        let layers: [Layer; 3] = [
            ("norm → qkv", 1080, 64, 192, true, &[]),
            ("norm → mlp.0 → GELU", 1080, 64, 256, true, &[Step::Gelu]),
            ("mlp.2 → residual", 1080, 256, 64, false, &[Step::Residual]),
        ];
        for (name, m, k, n, norm, steps) in layers {
            let (wf, wi) = weights(k, n, true, bits, &mut seed);
            let (wf, wi) = (Weights::F32(wf), Weights::Int8(wi));
            let ln = LayerNorm {
                eps: 1e-5,
                gamma: Some(rand(k, &mut seed, 1.0)),
                beta: Some(rand(k, &mut seed, 0.1)),
            };
            let x = rand(m * k, &mut seed, 2.0);
            let res = rand(m * n, &mut seed, 1.0);
            let (mut of, mut oi) = (vec![0f32; m * n], vec![0f32; m * n]);
            let lf = Linear {
                weights: &wf,
                norm: norm.then_some(&ln),
                steps,
            };
            let li = Linear {
                weights: &wi,
                norm: norm.then_some(&ln),
                steps,
            };
            let residual = steps.contains(&Step::Residual).then_some(&res[..]);
            let [(fp, fm), (ip, im)] = interleaved(
                rounds,
                &mut || linear::linear(&lf, &x, residual, m, &mut of).unwrap(),
                &mut || linear::linear(&li, &x, residual, m, &mut oi).unwrap(),
            );
            println!(
                "{name:<28} {fp:>9.3} {fm:>9.3} {ip:>9.3} {im:>9.3} {:>7.3}",
                ip / fp
            );
        }
    }
}
