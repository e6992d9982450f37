//! nexo's fused attention vs tract's EinSum → Softmax → EinSum, side by side in one process
//! (interleaved, so that the noise of a shared machine hits both alike):
//!
//! 1. per attention kind of the shipped model, at its shapes for 6 cameras: one node, each
//!    way, as a one-node tract plan;
//! 2. the whole network (tract inference only, 6 cameras, fixed inputs), with the fused op
//!    and without.
//!
//! `cargo bench --bench attention [-- --rounds N] [--kernels-only]` (`--kernels-only`: nexo's
//! kernel paths alone, at each kind's shapes). Prints medians and the min, in ms.

mod common;
use common::{median, rand};
use std::time::Instant;

use nexo::model::attention::reference_subgraph;
use nexo::model::passes::fused_attention;
use nexo::model::{embedded_network, Network, PlanOptions, Precision};
use tract_onnx::prelude::*;

struct Kind {
    name: &'static str,
    q: Vec<usize>,
    k: Vec<usize>,
    bias: Option<Vec<usize>>,
    qk: &'static str,
    pv: &'static str,
    axis: usize,
    nodes: usize,
}

fn model(p: &Kind) -> TractResult<TypedModel> {
    reference_subgraph([&p.q, &p.k, &p.k], p.bias.as_deref(), p.qk, p.pv, p.axis)
}

fn time<F: FnMut()>(mut f: F) -> f64 {
    let t = Instant::now();
    f();
    t.elapsed().as_secs_f64() * 1e3
}

/// The kernel alone on its AVX2 and AVX-512 paths, with f32 products, integer scores
/// (`Scores::Int8`) and, where the CPU has AVX-512 BF16, bf16 products (`Scores::Bf16`),
/// interleaved, on each kind's (batch, head) problems as dense matrices.
fn kernel_paths(kinds: &[Kind], rounds: usize) {
    use nexo::kernels::attention::{
        attention_with, bf16_fast, AttentionScratch, KernelPath, Mat, MatMut, Scores,
    };
    if !KernelPath::Avx2.supported() {
        println!("kernel paths: this CPU has no AVX2; skipped");
        return;
    }
    // Without AVX-512 the AVX2 path is timed alone (what an AVX2-only host runs).
    let mut ways = vec![
        ("AVX2", KernelPath::Avx2, Scores::F32),
        ("AVX2 int8", KernelPath::Avx2, Scores::Int8),
    ];
    if KernelPath::Avx512.supported() {
        ways.push(("AVX-512", KernelPath::Avx512, Scores::F32));
        ways.push(("AVX-512 int8", KernelPath::Avx512, Scores::Int8));
    }
    if bf16_fast() {
        ways.push(("AVX-512 bf16", KernelPath::Avx512, Scores::Bf16));
    }
    let mut sums = vec![0f64; ways.len()];
    for kind in kinds {
        let rank = kind.q.len();
        let (lq, lk, d) = (kind.q[rank - 3], kind.k[rank - 3], kind.q[rank - 1]);
        let problems: usize = kind.q.iter().product::<usize>() / (lq * d);
        let mut seed = 3u64;
        let q = rand(lq * d, &mut seed, 1.5);
        let k = rand(lk * d, &mut seed, 1.5);
        let v = rand(lk * d, &mut seed, 1.0);
        let b = kind.bias.as_ref().map(|_| rand(lq * lk, &mut seed, 3.0));
        let mut out = vec![0f32; lq * d];
        let mut scratch = [
            AttentionScratch::new(lk, d, d),
            AttentionScratch::for_scores(lk, d, d, Scores::Int8),
            AttentionScratch::for_scores(lk, d, d, Scores::Bf16),
        ];
        let mut run = |path: KernelPath, scores: Scores| {
            let i = match scores {
                Scores::F32 => 0,
                Scores::Int8 => 1,
                Scores::Bf16 => 2,
            };
            let scratch = &mut scratch[i];
            time(|| {
                for _ in 0..problems {
                    attention_with(
                        path,
                        scores,
                        Mat::dense(&q, lq, d),
                        Mat::dense(&k, lk, d),
                        Mat::dense(&v, lk, d),
                        b.as_deref().map(|b| Mat::dense(b, lq, lk)),
                        &mut MatMut::dense(&mut out, lq, d),
                        scratch,
                    )
                    .unwrap();
                }
            })
        };
        let mut t: Vec<Vec<f64>> = vec![vec![]; ways.len()];
        for _ in 0..rounds.max(3) * 4 {
            for (i, (_, path, scores)) in ways.iter().enumerate() {
                t[i].push(run(*path, *scores));
            }
        }
        let mut line = format!("{:<42} kernel", kind.name);
        for (i, (name, _, _)) in ways.iter().enumerate() {
            let m = median(&mut t[i]);
            sums[i] += m * kind.nodes as f64;
            line += &format!("  {name} {m:7.3} ({:7.3})", t[i][0]);
        }
        println!("{line}");
    }
    let mut line = "kernel, all attention nodes of a frame:".to_string();
    for (i, (name, _, _)) in ways.iter().enumerate() {
        line += &format!("  {name} {:.2} ms", sums[i]);
    }
    println!("{line}");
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
    println!(
        "AVX2+FMA kernels: {}; {rounds} interleaved rounds; median (min) ms",
        nexo::kernels::attention::uses_avx2()
    );
    let kernels_only = args.iter().any(|a| a == "--kernels-only");
    let kinds = [
        Kind {
            name: "local  (6x2 heads, Lq=Lk=180)",
            q: vec![6, 180, 2, 32],
            k: vec![6, 180, 2, 32],
            bias: None,
            qk: "ambk,anbk->abmn",
            pv: "abmk,akbn->ambn",
            axis: 3,
            nodes: 4,
        },
        Kind {
            name: "cross  (6x2 heads, Lq=180, Lk=540)",
            q: vec![6, 180, 2, 32],
            k: vec![6, 540, 2, 32],
            bias: None,
            qk: "ambk,anbk->abmn",
            pv: "abmk,akbn->ambn",
            axis: 3,
            nodes: 2,
        },
        Kind {
            name: "SMA    (6x2 heads, Lq=180, Lk=256, bias)",
            q: vec![6, 180, 2, 32],
            k: vec![6, 256, 2, 32],
            bias: Some(vec![6, 1, 180, 256]),
            qk: "ambk,anbk->abmn",
            pv: "abmk,akbn->ambn",
            axis: 3,
            nodes: 2,
        },
        Kind {
            name: "global (2 heads, Lq=Lk=1080)",
            q: vec![1080, 2, 32],
            k: vec![1080, 2, 32],
            bias: None,
            qk: "mbk,nbk->bmn",
            pv: "bmk,kbn->mbn",
            axis: 2,
            nodes: 2,
        },
    ];
    if kernels_only {
        kernel_paths(&kinds, rounds);
        return;
    }
    let (mut sum_t, mut sum_f) = (0.0, 0.0);
    for kind in &kinds {
        let m = model(kind).unwrap();
        let tract = m.clone().into_optimized().unwrap().into_runnable().unwrap();
        let mut fm = m.into_decluttered().unwrap();
        assert_eq!(fused_attention(&mut fm).unwrap(), 1);
        let fused = fm.into_optimized().unwrap().into_runnable().unwrap();
        let mut seed = 1u64;
        let mut x: TVec<TValue> = tvec![];
        for shape in [&kind.q, &kind.k, &kind.k] {
            let n = shape.iter().product();
            x.push(
                Tensor::from_shape(shape, &rand(n, &mut seed, 1.5))
                    .unwrap()
                    .into(),
            );
        }
        if let Some(b) = &kind.bias {
            let n = b.iter().product();
            x.push(
                Tensor::from_shape(b, &rand(n, &mut seed, 3.0))
                    .unwrap()
                    .into(),
            );
        }
        let mut st = tract.spawn().unwrap();
        let mut sf = fused.spawn().unwrap();
        let (mut tt, mut tf) = (vec![], vec![]);
        for _ in 0..rounds.max(3) * 4 {
            tt.push(time(|| drop(st.run(x.clone()).unwrap())));
            tf.push(time(|| drop(sf.run(x.clone()).unwrap())));
        }
        let (mt, mf) = (median(&mut tt), median(&mut tf));
        sum_t += mt * kind.nodes as f64;
        sum_f += mf * kind.nodes as f64;
        println!(
            "{:<42} tract {:7.3} ({:7.3})  fused {:7.3} ({:7.3})  x{:.2}  [{} nodes in the model]",
            kind.name,
            mt,
            tt[0],
            mf,
            tf[0],
            mt / mf,
            kind.nodes
        );
    }
    println!(
        "attention nodes of one 6-camera frame: tract {sum_t:.2} ms, fused {sum_f:.2} ms (x{:.2})",
        sum_t / sum_f
    );

    kernel_paths(&kinds, rounds);

    // The whole network, tract inference only.
    let net = Network::decode(
        "nexo-small.onnx",
        &embedded_network(Precision::F32).unwrap(),
    )
    .unwrap();
    let c = &net.contract;
    let (h, w, n, ch, a) = (
        c.height as usize,
        c.width as usize,
        c.tokens(),
        c.channels,
        c.anchors,
    );
    let v = 6;
    let mut seed = 7u64;
    let mask: Vec<f32> = (0..v * a).map(|i| ((i % 3) != 0) as u8 as f32).collect();
    let anchors: Vec<f32> = rand(v * a * 3, &mut seed, 1.0)
        .chunks(3)
        .flat_map(|p| [p[0].abs(), p[1].abs(), 2.0 + 30.0 * p[2].abs()])
        .collect();
    let inputs: TVec<TValue> = tvec![
        Tensor::from_shape(&[v, 3, h, w], &rand(v * 3 * h * w, &mut seed, 1.0))
            .unwrap()
            .into(),
        Tensor::from_shape(&[v, n, ch], &rand(v * n * ch, &mut seed, 0.5))
            .unwrap()
            .into(),
        Tensor::from_shape(&[v, a, 3], &anchors).unwrap().into(),
        Tensor::from_shape(&[v, a], &mask).unwrap().into(),
    ];
    let mut plans: Vec<_> = [false, true]
        .iter()
        .map(|&f| {
            net.plan_with(
                v,
                None,
                &PlanOptions {
                    fused_attention: f,
                    fused_prior: false,
                    fused_conv: false,
                    fused_linear: false,
                    int8_scores: false,
                    bf16_attention: Some(false),
                },
            )
            .unwrap()
        })
        .collect();
    let mut times = [vec![], vec![]];
    for _ in 0..2 {
        for p in plans.iter_mut() {
            drop(p.state.run(inputs.clone()).unwrap());
        }
    }
    for _ in 0..rounds {
        for (p, t) in plans.iter_mut().zip(times.iter_mut()) {
            t.push(time(|| drop(p.state.run(inputs.clone()).unwrap())));
        }
    }
    let m0 = median(&mut times[0]);
    let m1 = median(&mut times[1]);
    println!(
        "whole network, {v} cameras, 1 thread: tract {m0:.1} ({:.1})  fused {m1:.1} ({:.1})  x{:.2}  [{} nodes fused]",
        times[0][0],
        times[1][0],
        m0 / m1,
        plans[1].fused_attention
    );

    // tract's time per operator kind, both plans, interleaved.
    let mut profiles: [Vec<nexo::model::OpProfile>; 2] = [vec![], vec![]];
    for _ in 0..3 {
        for (p, acc) in plans.iter_mut().zip(profiles.iter_mut()) {
            for op in p.profile(&inputs, 1).unwrap() {
                match acc.iter_mut().find(|a| a.op == op.op) {
                    Some(a) => a.total_ns += op.total_ns,
                    None => acc.push(op),
                }
            }
        }
    }
    for (name, prof) in ["tract", "fused"].iter().zip(profiles.iter_mut()) {
        prof.sort_by_key(|p| std::cmp::Reverse(p.total_ns));
        let total: u64 = prof.iter().map(|p| p.total_ns).sum();
        println!(
            "profile, {name} plan ({:.1} ms per run):",
            total as f64 / 3e6
        );
        for p in prof.iter().take(8) {
            println!(
                "  {:<24} {:>4} nodes {:8.2} ms",
                p.op,
                p.nodes,
                p.total_ns as f64 / 3e6
            );
        }
    }
}
