//! Shared by the integration tests that run the shipped network on the committed parity
//! vectors (`tests/data/model_parity/`, written by `python/parity.py --write`).
#![allow(dead_code)] // each test binary uses its own subset

use std::path::PathBuf;
use std::sync::LazyLock;

use nexo::model::{embedded_network, has_embedded_network, Network, Precision};
use tract_onnx::prelude::*;

/// The shipped f32 network's ONNX bytes, inflated once per test binary.
pub static EMBEDDED_F32: LazyLock<Vec<u8>> =
    LazyLock::new(|| embedded_network(Precision::F32).unwrap());
/// The shipped int8 network's ONNX bytes; empty where the build has none.
pub static EMBEDDED_INT8: LazyLock<Vec<u8>> = LazyLock::new(|| {
    if has_embedded_network(Precision::Int8) {
        embedded_network(Precision::Int8).unwrap()
    } else {
        Vec::new()
    }
});

fn parity_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/model_parity")
        .join(name)
}

/// An f32 parity array: (shape, data).
pub fn vectors(name: &str) -> (Vec<usize>, Vec<f32>) {
    let p = parity_path(name);
    nexo::npy::load::<f32>(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

pub fn tensor(name: &str) -> Tensor {
    let (shape, data) = vectors(name);
    Tensor::from_shape(&shape, &data).unwrap()
}

/// The model's `images` input from `images_u8.npy`: ((x/255) − mean)/std, HWC → CHW.
pub fn normalized_images(net: &Network) -> Tensor {
    let p = parity_path("images_u8.npy");
    let (shape, px) = nexo::npy::load::<u8>(&p).unwrap();
    let (v, h, w) = (shape[0], shape[1], shape[2]);
    let (mean, std) = (net.contract.mean, net.contract.std);
    let mut out = vec![0f32; v * 3 * h * w];
    for cam in 0..v {
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    let s = px[((cam * h + y) * w + x) * 3 + c] as f32 / 255.0;
                    out[((cam * 3 + c) * h + y) * w + x] = (s - mean[c]) / std[c];
                }
            }
        }
    }
    Tensor::from_shape(&[v, 3, h, w], &out).unwrap()
}

/// The four network inputs of the parity frame, `erpe` from onnxruntime's table.
pub fn network_inputs(net: &Network) -> TVec<TValue> {
    tvec![
        normalized_images(net).into(),
        tensor("erpe.npy").into(),
        tensor("anchors.npy").into(),
        tensor("anchor_mask.npy").into(),
    ]
}

/// A tensor's f32 contents.
pub fn f32s(t: &Tensor) -> Vec<f32> {
    t.try_as_plain_ram()
        .and_then(|v| v.as_slice::<f32>().map(|s| s.to_vec()))
        .unwrap()
}

/// Allocations of `f` on this thread over 10 calls, after one warm-up call: for checking
/// that an operator allocates only its output.
pub fn allocations_in_ten_calls(mut f: impl FnMut()) -> nexo::alloc::ThreadCounters {
    f();
    let before = nexo::alloc::thread_counters();
    for _ in 0..10 {
        f();
    }
    nexo::alloc::thread_counters().since(&before)
}

/// The network's decluttered typed graph for `v` cameras (what the load-time passes see).
pub fn decluttered(bytes: &[u8], v: usize) -> (Network, TypedModel) {
    let net = Network::decode("model.onnx", bytes).unwrap();
    let c = &net.contract;
    let (w, h, a) = (c.width as usize, c.height as usize, c.anchors);
    let facts: [Vec<usize>; 4] = [
        vec![v, 3, h, w],
        vec![v, c.tokens(), c.channels],
        vec![v, a, 3],
        vec![v, a],
    ];
    let mut r = bytes;
    let mut model = tract_onnx::onnx().model_for_read(&mut r).unwrap();
    for (i, s) in facts.iter().enumerate() {
        model.set_input_fact(i, f32::fact(s).into()).unwrap();
    }
    let typed = model.into_typed().unwrap().into_decluttered().unwrap();
    (net, typed)
}

/// A pass applied to the decluttered graph of each embedded network (f32, int8) for 2
/// cameras leaves the network's outputs tract's bits: `pass` returns how many nodes it
/// took, which must be `want`.
#[allow(dead_code)]
pub fn pass_keeps_tracts_bits(pass: impl Fn(&mut TypedModel) -> usize, want: usize) {
    let bits = |model: TypedModel, inputs: &TVec<TValue>| -> Vec<u32> {
        let out = model.into_runnable().unwrap().run(inputs.clone()).unwrap();
        out.iter()
            .flat_map(|t| f32s(t).into_iter().map(f32::to_bits).collect::<Vec<_>>())
            .collect()
    };
    for bytes in [&*EMBEDDED_F32, &*EMBEDDED_INT8] {
        if bytes.is_empty() {
            continue;
        }
        let (net, model) = decluttered(bytes, 2);
        let inputs = network_inputs(&net);
        let mut fused = model.clone();
        assert_eq!(pass(&mut fused), want, "nodes taken");
        let (before, after) = (bits(model, &inputs), bits(fused, &inputs));
        let changed = before.iter().zip(&after).filter(|(a, b)| a != b).count();
        assert!(
            before == after,
            "the pass changed {changed} of {} outputs",
            before.len()
        );
    }
}

/// `net` planned for 2 cameras with `fused_linear` on or off (every other option at its
/// default), run once on `inputs` on a pool of `threads`: the plan (for its counters) and
/// the bits of depth and confidence.
#[allow(dead_code)]
pub fn run_two_cameras(
    net: &Network,
    inputs: &TVec<TValue>,
    fused_linear: bool,
    threads: usize,
) -> (nexo::model::NetworkPlan, Vec<u32>, Vec<u32>) {
    // The attention's f32 scores: what tract's graph computes.
    let options = nexo::model::PlanOptions {
        fused_linear,
        int8_scores: false,
        bf16_attention: Some(false),
        ..Default::default()
    };
    run_planned(net, 2, &options, inputs, threads)
}

/// The first camera of each of the parity inputs (each has the camera axis first).
#[allow(dead_code)]
pub fn first_camera(inputs: &TVec<TValue>) -> TVec<TValue> {
    inputs
        .iter()
        .map(|t| t.slice(0, 0, 1).unwrap().into_tvalue())
        .collect()
}

/// `net` planned for `v` cameras with `options`, run once on `inputs` on a pool of
/// `threads`: the plan (for its counters) and the bits of depth and confidence.
#[allow(dead_code)]
pub fn run_planned(
    net: &Network,
    v: usize,
    options: &nexo::model::PlanOptions,
    inputs: &TVec<TValue>,
    threads: usize,
) -> (nexo::model::NetworkPlan, Vec<u32>, Vec<u32>) {
    let mut plan = net.plan_with(v, None, options).unwrap();
    let pool = nexo::kernels::workers::Workers::start(
        threads,
        nexo::kernels::workers::DEFAULT_SPIN,
        |_| Ok(()),
    )
    .unwrap();
    let out = pool.enter(|| plan.state.run(inputs.clone())).unwrap();
    let bits = |t: &Tensor| f32s(t).iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let (d, c) = (bits(&out[0]), bits(&out[1]));
    (plan, d, c)
}
