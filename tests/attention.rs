//! nexo's fused attention: the kernel against a straightforward f64 reference, the tract op
//! (found by the pass) against tract's own EinSum → Softmax → EinSum subgraph, allocations
//! per call, and the whole shipped network with and without the fused op on the parity
//! vectors.

mod common;

use nexo::kernels::workers::{Workers, DEFAULT_SPIN};

use common::EMBEDDED_F32;
use nexo::kernels::attention::{
    attention, attention_with, AttentionScratch, KernelPath, Mat, MatMut, Scores, BLOCK_K, PANEL,
    ROWS,
};
use nexo::model::attention::reference_subgraph;
use nexo::model::attention::NexoAttention;
use nexo::model::passes::fused_attention;
use nexo::model::{Network, PlanOptions};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::nn::Softmax;

/// xorshift64*: deterministic test data without a dependency.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        let x = self.0.wrapping_mul(0x2545_f491_4f6c_dd1d);
        (x >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
    }

    fn vec(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| self.next() * scale).collect()
    }
}

fn f32s(t: &TValue) -> &[f32] {
    t.try_as_plain_ram()
        .and_then(|v| v.as_slice::<f32>())
        .unwrap()
}

/// max |a − b| / max |b|: the error relative to the output's scale.
fn rel_err(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let scale = b
        .iter()
        .fold(0f32, |m, x| m.max(x.abs()))
        .max(f32::MIN_POSITIVE);
    let d = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(d.is_finite(), "non-finite difference");
    d / scale
}

/// How the reference forms the q·k dots.
#[derive(Clone, Copy)]
enum Dots {
    /// In f64, rounded once.
    Exact,
    /// f32 fused multiply-adds in order of d (every kernel path, as tract's kernels).
    Fused,
}

/// Straightforward attention on dense row-major inputs: the scores rounded to f32 and the
/// bias added in f32, as the graph does, the rest in f64. With a −1e4 bias the f32 sum
/// keeps only ~1e-3 of the score (one ulp of 1e4), for every f32 implementation alike, so
/// a last-bit difference in a dot product can move a weight by ~1e-3: `dots` then forms
/// the dots as the kernel paths do (sequential fused f32 multiply-adds) so that the
/// comparison measures the softmax and PV parts, not that rounding.
fn reference(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    bias: Option<&[f32]>,
    (lq, lk, d, dv): (usize, usize, usize, usize),
    dots: Dots,
) -> Vec<f32> {
    let mut out = vec![0f32; lq * dv];
    for i in 0..lq {
        let s: Vec<f64> = (0..lk)
            .map(|j| {
                let (qi, kj) = (&q[i * d..(i + 1) * d], &k[j * d..(j + 1) * d]);
                let dot = match dots {
                    Dots::Fused => (0..d).fold(0f32, |acc, t| qi[t].mul_add(kj[t], acc)),
                    Dots::Exact => (0..d).map(|t| qi[t] as f64 * kj[t] as f64).sum::<f64>() as f32,
                };
                (dot + bias.map_or(0.0, |b| b[i * lk + j])) as f64
            })
            .collect();
        let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
        let sum: f64 = e.iter().sum();
        for c in 0..dv {
            let o: f64 = (0..lk).map(|j| e[j] * v[j * dv + c] as f64).sum();
            out[i * dv + c] = (o / sum) as f32;
        }
    }
    out
}

/// Every kernel path this CPU runs.
fn paths() -> Vec<KernelPath> {
    KernelPath::all()
        .into_iter()
        .filter(|p| p.supported())
        .collect()
}

/// The kernel on every path against the f64 reference.
fn kernel_case(rng: &mut Rng, lq: usize, lk: usize, d: usize, dv: usize, bias: Option<f32>) {
    let q = rng.vec(lq * d, 1.5);
    let k = rng.vec(lk * d, 1.5);
    let v = rng.vec(lk * dv, 1.0);
    let b = bias.map(|level| {
        let mut b = rng.vec(lq * lk, 3.0);
        b.iter_mut().for_each(|x| *x += level);
        b
    });
    for path in paths() {
        // Every path forms the dots with sequential fused multiply-adds.
        let dots = match bias.is_some_and(|b| b.abs() > 100.0) {
            false => Dots::Exact,
            true => Dots::Fused,
        };
        let want = reference(&q, &k, &v, b.as_deref(), (lq, lk, d, dv), dots);
        let out = run_path(path, &q, &k, &v, b.as_deref(), (lq, lk, d, dv));
        let e = rel_err(&out, &want);
        assert!(
            e <= 1e-5,
            "{path:?}: Lq {lq} Lk {lk} d {d} dv {dv} bias {bias:?}: relative error {e:e}"
        );
    }
}

/// Q, K, V (and a bias when asked) of one random problem: scores of about ±10, a sharp
/// softmax.
fn random_problem(
    rng: &mut Rng,
    (lq, lk, d, dv): (usize, usize, usize, usize),
    bias: bool,
) -> (Vec<f32>, Vec<f32>, Vec<f32>, Option<Vec<f32>>) {
    let q = rng.vec(lq * d, 1.5);
    let k = rng.vec(lk * d, 1.5);
    let v = rng.vec(lk * dv, 1.0);
    let b = bias.then(|| rng.vec(lq * lk, 3.0));
    (q, k, v, b)
}

fn run_path(
    path: KernelPath,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    b: Option<&[f32]>,
    shape: (usize, usize, usize, usize),
) -> Vec<f32> {
    run_scored(path, Scores::F32, q, k, v, b, shape)
}

fn run_scored(
    path: KernelPath,
    scores: Scores,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    b: Option<&[f32]>,
    (lq, lk, d, dv): (usize, usize, usize, usize),
) -> Vec<f32> {
    let mut scratch = AttentionScratch::for_scores(lk, d, dv, scores);
    let mut out = vec![f32::NAN; lq * dv];
    attention_with(
        path,
        scores,
        Mat::dense(q, lq, d),
        Mat::dense(k, lk, d),
        Mat::dense(v, lk, dv),
        b.map(|b| Mat::dense(b, lq, lk)),
        &mut MatMut::dense(&mut out, lq, dv),
        &mut scratch,
    )
    .unwrap();
    out
}

#[test]
fn avx512_and_avx2_paths_agree_to_rounding() {
    if !KernelPath::Avx512.supported() {
        eprintln!("no AVX-512 on this CPU: nothing to compare");
        return;
    }
    // The same scores (same fused multiply-adds over d); the row sums reduced in another
    // order: a few ulps apart, on the model's shapes and a 16-wide value dim.
    let mut rng = Rng(11);
    for (lq, lk, d, dv, bias) in [
        (180, 540, 32, 32, false),
        (180, 256, 32, 32, true),
        (1080, 1080, 32, 32, false),
        (37, 149, 24, 48, true),
        (13, 17, 32, 16, false),
    ] {
        let shape = (lq, lk, d, dv);
        let (q, k, v, b) = random_problem(&mut rng, shape, bias);
        let a2 = run_path(KernelPath::Avx2, &q, &k, &v, b.as_deref(), shape);
        let a5 = run_path(KernelPath::Avx512, &q, &k, &v, b.as_deref(), shape);
        let e = rel_err(&a5, &a2);
        eprintln!("Lq {lq} Lk {lk} d {d} dv {dv}: AVX-512 vs AVX2 {e:e}");
        assert!(e <= 1e-6, "Lq {lq} Lk {lk} dv {dv}: {e:e}");
    }
}

/// Each SIMD path this CPU runs (AVX2, AVX-512 or NEON) against the portable loop, on the
/// model's shapes: the same dots up to the fused roundings, within 1e-5.
#[test]
fn simd_paths_agree_with_the_portable_path() {
    let mut rng = Rng(23);
    for (lq, lk, d, dv, bias) in [
        (180, 540, 32, 32, false),
        (180, 256, 32, 32, true),
        (37, 149, 24, 20, true),
        (13, 17, 32, 4, false),
    ] {
        let shape = (lq, lk, d, dv);
        let (q, k, v, b) = random_problem(&mut rng, shape, bias);
        let portable = run_path(KernelPath::Scalar, &q, &k, &v, b.as_deref(), shape);
        for path in paths().into_iter().filter(|p| *p != KernelPath::Scalar) {
            let got = run_path(path, &q, &k, &v, b.as_deref(), shape);
            let e = rel_err(&got, &portable);
            eprintln!("Lq {lq} Lk {lk} d {d} dv {dv}: {path:?} vs portable {e:e}");
            assert!(e <= 1e-5, "{path:?} Lq {lq} Lk {lk} dv {dv}: {e:e}");
        }
    }
}

/// Integer scores (8-bit queries, 7-bit smoothed keys) on every path against the f64
/// reference: within the quantization's error, on the model's shapes and odd ones, with a
/// key offset that the smoothing takes off (without it the keys' range would double), and
/// all paths within rounding of each other (the same scores, other row sums).
#[test]
fn int8_scores_match_an_f64_reference_to_their_quantization() {
    let mut rng = Rng(0x51_7cc1_b727_220a);
    for (lq, lk, d, dv, bias) in [
        (180, 180, 32, 32, false),
        (180, 256, 32, 32, true),
        (1080, 1080, 32, 32, false),
        (37, 149, 24, 40, true),
        (7, 17, 13, 8, false),
    ] {
        let q = rng.vec(lq * d, 1.5);
        let k: Vec<f32> = rng.vec(lk * d, 1.5).iter().map(|x| x + 2.0).collect();
        let v = rng.vec(lk * dv, 1.0);
        let b = bias.then(|| rng.vec(lq * lk, 3.0));
        let shape = (lq, lk, d, dv);
        let want = reference(&q, &k, &v, b.as_deref(), shape, Dots::Exact);
        let portable = run_scored(
            KernelPath::Scalar,
            Scores::Int8,
            &q,
            &k,
            &v,
            b.as_deref(),
            shape,
        );
        for path in paths() {
            let got = run_scored(path, Scores::Int8, &q, &k, &v, b.as_deref(), shape);
            let apart = rel_err(&got, &portable);
            assert!(
                apart <= 1e-5,
                "{path:?} against the portable loop: {apart:e}"
            );
            let e = rel_err(&got, &want);
            eprintln!("Lq {lq} Lk {lk} d {d} dv {dv}: {path:?} int8 scores {e:e}");
            // The worst element against the output's scale, on random problems whose
            // softmax is sharp (scores of ±10): 1.8–5.9 % here; on the shipped int8 network
            // the depth moves by 2e-5 AbsRel (docs/performance.md). A wrong shift or scale
            // is off by far more.
            assert!(e <= 0.1, "{path:?} Lq {lq} Lk {lk} dv {dv}: {e:e}");
        }
    }
}

/// Where quantization loses nothing (queries of whole multiples of their largest |q| / 127
/// that reach it, keys of a zero mean that reach ±63 of their step), integer scores are the
/// f32 scores to the last bit, so the whole output equals the f32 path's on each path.
#[test]
fn int8_scores_equal_f32_scores_where_quantization_is_exact() {
    let (lq, lk, d, dv) = (13, 40, 32, 16);
    let mut rng = Rng(77);
    let int = |x: f32, m: f32| (x * m).round().clamp(-m, m);
    let mut q: Vec<f32> = rng
        .vec(lq * d, 1.0)
        .iter()
        .map(|x| int(*x, 127.0) / 64.0)
        .collect();
    let mut k = vec![0f32; lk * d];
    for j in 0..lk / 2 {
        for t in 0..d {
            let x = int(rng.next(), 63.0) / 32.0;
            k[j * d + t] = x;
            k[(j + lk / 2) * d + t] = -x;
        }
    }
    for i in 0..lq {
        q[i * d + i % d] = 127.0 / 64.0;
    }
    for j in 0..lk / 2 {
        let t = j % d;
        k[j * d + t] = 63.0 / 32.0;
        k[(j + lk / 2) * d + t] = -63.0 / 32.0;
    }
    let v = rng.vec(lk * dv, 1.0);
    let shape = (lq, lk, d, dv);
    for path in paths() {
        // (Where a path has no integer kernel, its integer scores take another loop: the
        // f32 run takes that loop too.)
        let same = nexo::kernels::attention::int8_scores_path(path, dv);
        let f = run_path(same, &q, &k, &v, None, shape);
        let i8 = run_scored(path, Scores::Int8, &q, &k, &v, None, shape);
        let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&i8), bits(&f), "{path:?}");
    }
}

/// bf16 products (Q, K, V and P rounded to bf16, pairs summed in f32) on every path against
/// the f64 reference: within bf16's rounding, on the model's shapes and odd ones (an odd
/// head dim and key count, a 16-wide value dim); the AVX-512 BF16 loop within rounding of
/// the portable loop (the same products to the bit, the row sums in another order), with
/// contiguous rows (packed by the AVX-512 conversions) and with transposed K and V (packed
/// by the portable code).
#[test]
fn bf16_products_match_an_f64_reference_and_the_portable_loop() {
    let mut rng = Rng(0xbf16);
    for (lq, lk, d, dv, bias) in [
        (180, 180, 32, 32, false),
        (180, 256, 32, 32, true),
        (1080, 1080, 32, 32, false),
        (37, 149, 24, 48, true),
        (7, 17, 13, 16, false),
    ] {
        let shape = (lq, lk, d, dv);
        let (q, k, v, b) = random_problem(&mut rng, shape, bias);
        let want = reference(&q, &k, &v, b.as_deref(), shape, Dots::Exact);
        let portable = run_scored(
            KernelPath::Scalar,
            Scores::Bf16,
            &q,
            &k,
            &v,
            b.as_deref(),
            shape,
        );
        let e = rel_err(&portable, &want);
        eprintln!("Lq {lq} Lk {lk} d {d} dv {dv}: bf16 products {e:e}");
        // The worst element against the output's scale, on random problems with sharp
        // softmaxes (scores of ±10): bf16 keeps 8 significand bits. A product summed in the
        // wrong order or a pair out of place is off by far more.
        assert!(e <= 0.03, "Lq {lq} Lk {lk} dv {dv}: {e:e}");
        for path in paths() {
            let got = run_scored(path, Scores::Bf16, &q, &k, &v, b.as_deref(), shape);
            let apart = rel_err(&got, &portable);
            assert!(apart <= 1e-5, "{path:?} Lq {lq} Lk {lk} dv {dv}: {apart:e}");
        }
        // K and V transposed ([d, Lk] and [dv, Lk] in memory): the portable packing.
        let kt: Vec<f32> = (0..d * lk).map(|i| k[(i % lk) * d + i / lk]).collect();
        let vt: Vec<f32> = (0..dv * lk).map(|i| v[(i % lk) * dv + i / lk]).collect();
        fn col(data: &[f32], rows: usize, cols: usize) -> Mat<'_> {
            Mat {
                data,
                offset: 0,
                rows,
                cols,
                row_stride: 1,
                col_stride: rows,
            }
        }
        for path in paths() {
            let mut scratch = AttentionScratch::for_scores(lk, d, dv, Scores::Bf16);
            let mut out = vec![f32::NAN; lq * dv];
            attention_with(
                path,
                Scores::Bf16,
                Mat::dense(&q, lq, d),
                col(&kt, lk, d),
                col(&vt, lk, dv),
                b.as_deref().map(|b| Mat::dense(b, lq, lk)),
                &mut MatMut::dense(&mut out, lq, dv),
                &mut scratch,
            )
            .unwrap();
            let apart = rel_err(&out, &portable);
            assert!(apart <= 1e-5, "{path:?} transposed K, V: {apart:e}");
        }
    }
}

/// A scratch made for one way of forming the products is refused for another, before
/// anything is written.
#[test]
fn attention_refuses_a_scratch_for_other_scores() {
    let (lq, lk, d) = (6, 16, 32);
    let x = vec![0.5f32; lk * d];
    let other = |s| AttentionScratch::for_scores(lk, d, d, s);
    for (scores, scratch) in [
        (Scores::Int8, AttentionScratch::new(lk, d, d)),
        (Scores::F32, other(Scores::Int8)),
        (Scores::Bf16, other(Scores::F32)),
        (Scores::Int8, other(Scores::Bf16)),
        (Scores::F32, other(Scores::Bf16)),
    ] {
        let mut scratch = scratch;
        let mut out = vec![7f32; lq * d];
        let r = attention_with(
            KernelPath::detect(),
            scores,
            Mat::dense(&x, lq, d),
            Mat::dense(&x, lk, d),
            Mat::dense(&x, lk, d),
            None,
            &mut MatMut::dense(&mut out, lq, d),
            &mut scratch,
        );
        assert!(r.is_err(), "{scores:?}");
        assert!(out.iter().all(|v| *v == 7.0));
    }
}

#[test]
fn kernel_matches_an_f64_reference_on_random_shapes() {
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    // The model's shapes, then shapes that are not multiples of ROWS, PANEL or BLOCK_K,
    // a value dim of 8·odd (the 8-wide tail) and one that is not a multiple of 8 (scalar).
    for (lq, lk, d, dv) in [
        (180, 180, 32, 32),
        (180, 540, 32, 32),
        (180, 256, 32, 32),
        (1, 1, 32, 32),
        (7, 17, 32, 32),
        (37, 149, 24, 40),
        (ROWS + 1, BLOCK_K + 1, 16, 8),
        (13, BLOCK_K * 2 + PANEL - 3, 5, 20),
    ] {
        kernel_case(&mut rng, lq, lk, d, dv, None);
        kernel_case(&mut rng, lq, lk, d, dv, Some(0.0));
    }
}

#[test]
fn kernel_handles_an_all_masked_row_block() {
    // Every bias −1e4 (a camera with no valid anchor): the softmax is still the one of the
    // scores, shifted — not zeros or NaN.
    let mut rng = Rng(7);
    kernel_case(&mut rng, 180, 256, 32, 32, Some(-1e4));
    kernel_case(&mut rng, 11, 37, 32, 16, Some(-1e4));
}

#[test]
fn kernel_reads_strided_views() {
    // K given as [d, Lk] (what the ONNX graph's MatMul sees), q and out with padded rows,
    // a bias broadcast over the query axis (row stride 0).
    let (lq, lk, d, dv) = (19, 45, 32, 32);
    let mut rng = Rng(3);
    let q = rng.vec(lq * d, 1.0);
    let k = rng.vec(lk * d, 1.0);
    let v = rng.vec(lk * dv, 1.0);
    let brow = rng.vec(lk, 2.0);
    let bias: Vec<f32> = (0..lq).flat_map(|_| brow.iter().copied()).collect();
    let want = reference(&q, &k, &v, Some(&bias), (lq, lk, d, dv), Dots::Exact);
    let mut kt = vec![0f32; d * lk];
    for j in 0..lk {
        for t in 0..d {
            kt[t * lk + j] = k[j * d + t];
        }
    }
    let pad = 3;
    let mut qp = vec![0f32; lq * (d + pad)];
    for i in 0..lq {
        qp[i * (d + pad)..i * (d + pad) + d].copy_from_slice(&q[i * d..(i + 1) * d]);
    }
    let mut out = vec![0f32; lq * (dv + pad)];
    let mut scratch = AttentionScratch::new(lk, d, dv);
    attention(
        Mat {
            data: &qp,
            offset: 0,
            rows: lq,
            cols: d,
            row_stride: d + pad,
            col_stride: 1,
        },
        Mat {
            data: &kt,
            offset: 0,
            rows: lk,
            cols: d,
            row_stride: 1,
            col_stride: lk,
        },
        Mat::dense(&v, lk, dv),
        Some(Mat {
            data: &brow,
            offset: 0,
            rows: lq,
            cols: lk,
            row_stride: 0,
            col_stride: 1,
        }),
        &mut MatMut::strided(&mut out, 0, lq, dv, dv + pad, 1),
        &mut scratch,
    )
    .unwrap();
    let got: Vec<f32> = (0..lq)
        .flat_map(|i| out[i * (dv + pad)..i * (dv + pad) + dv].to_vec())
        .collect();
    assert!(rel_err(&got, &want) <= 1e-5);
}

#[test]
fn kernel_refuses_bad_views_and_small_scratch() {
    let x = vec![0f32; 64];
    let mut o = vec![0f32; 64];
    let mut small = AttentionScratch::new(1, 8, 8);
    let r = attention(
        Mat::dense(&x, 2, 8),
        Mat::dense(&x, 2, 8),
        Mat::dense(&x, 2, 8),
        None,
        &mut MatMut::dense(&mut o, 2, 8),
        &mut small,
    );
    assert!(r.is_err(), "scratch for 1 key accepted 2");
    let mut s = AttentionScratch::new(16, 8, 8);
    let r = attention(
        Mat::dense(&x, 2, 8),
        Mat::dense(&x, 9, 8),
        Mat::dense(&x, 9, 8),
        None,
        &mut MatMut::dense(&mut o, 2, 8),
        &mut s,
    );
    assert!(r.is_err(), "a 9 × 8 view of 64 floats was accepted");
}

#[test]
fn kernel_allocates_nothing_and_is_deterministic() {
    let (lq, lk, d, dv) = (180, 540, 32, 32);
    let mut rng = Rng(11);
    let q = rng.vec(lq * d, 1.0);
    let k = rng.vec(lk * d, 1.0);
    let v = rng.vec(lk * dv, 1.0);
    let b = rng.vec(lq * lk, 1.0);
    for scores in [Scores::F32, Scores::Int8, Scores::Bf16] {
        let mut scratch = AttentionScratch::for_scores(lk, d, dv, scores);
        let mut first = vec![0f32; lq * dv];
        let mut out = vec![0f32; lq * dv];
        let call = |out: &mut [f32], scratch: &mut AttentionScratch| {
            attention_with(
                KernelPath::detect(),
                scores,
                Mat::dense(&q, lq, d),
                Mat::dense(&k, lk, d),
                Mat::dense(&v, lk, dv),
                Some(Mat::dense(&b, lq, lk)),
                &mut MatMut::dense(out, lq, dv),
                scratch,
            )
            .unwrap()
        };
        call(&mut first, &mut scratch);
        let before = nexo::alloc::thread_counters();
        for _ in 0..20 {
            call(&mut out, &mut scratch);
        }
        let d = nexo::alloc::thread_counters().since(&before);
        assert_eq!(
            (d.own, d.tract, d.system),
            (0, 0, 0),
            "the kernel allocated ({scores:?} scores): {d:?}"
        );
        assert!(
            out.iter()
                .zip(&first)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "not bitwise deterministic ({scores:?} scores)"
        );
    }
}

/// One attention problem as a tract model: `EinSum(q, k) [+ bias] → Softmax → EinSum(·, v)`.
struct Problem {
    q: Vec<usize>,
    k: Vec<usize>,
    v: Vec<usize>,
    bias: Option<Vec<usize>>,
    qk: &'static str,
    pv: &'static str,
    axis: usize,
}

fn model(p: &Problem) -> TractResult<TypedModel> {
    reference_subgraph([&p.q, &p.k, &p.v], p.bias.as_deref(), p.qk, p.pv, p.axis)
}

fn inputs(p: &Problem, rng: &mut Rng, masked_camera: Option<usize>) -> TVec<TValue> {
    let t = |shape: &[usize], data: Vec<f32>| Tensor::from_shape(shape, &data).unwrap().into();
    let n = |s: &[usize]| s.iter().product::<usize>();
    let mut v = tvec![
        t(&p.q, rng.vec(n(&p.q), 1.5)),
        t(&p.k, rng.vec(n(&p.k), 1.5)),
        t(&p.v, rng.vec(n(&p.v), 1.0)),
    ];
    if let Some(b) = &p.bias {
        let mut data = rng.vec(n(b), 3.0);
        if let Some(cam) = masked_camera {
            let per = n(&b[1..]);
            data[cam * per..(cam + 1) * per]
                .iter_mut()
                .for_each(|x| *x -= 1e4);
        }
        v.push(t(b, data));
    }
    v
}

fn check_problem(p: &Problem, seed: u64, masked_camera: Option<usize>) {
    let m = model(p).unwrap();
    let reference = m.clone().into_optimized().unwrap().into_runnable().unwrap();
    let mut fused = m.into_decluttered().unwrap();
    assert_eq!(fused_attention(&mut fused).unwrap(), 1, "pattern not found");
    let fused = fused.into_optimized().unwrap();
    assert!(
        fused.nodes().iter().any(|n| n.op_is::<NexoAttention>()),
        "NexoAttention did not survive optimization"
    );
    assert!(
        !fused.nodes().iter().any(|n| n.op_is::<Softmax>()),
        "a Softmax is left"
    );
    let fused = fused.into_runnable().unwrap();
    let x = inputs(p, &mut Rng(seed), masked_camera);
    let want = reference.run(x.clone()).unwrap();
    let got = fused.run(x.clone()).unwrap();
    assert_eq!(got[0].shape(), want[0].shape());
    let (g, w) = (f32s(&got[0]), f32s(&want[0]));
    match masked_camera {
        None => {
            let e = rel_err(g, w);
            assert!(
                e <= 1e-5,
                "{} / {}: relative error {e:e} against tract",
                p.qk,
                p.pv
            );
        }
        Some(cam) => {
            // The output's first axis is the camera. Every other camera: as strict as
            // above. The masked camera's scores sit at −1e4, where f32 keeps ~1e-3 of them
            // (one ulp of 1e4): its weights then depend on the last bit of each q·k dot, so
            // nexo equals tract there only because both form the dots the same way. (On
            // aarch64 the portable path once summed without fusing and differed from
            // tract's NEON kernels by 1.9e-4 here; it now fuses like every other path.)
            let per = g.len() / got[0].shape()[0];
            let (gm, wm) = (
                &g[cam * per..(cam + 1) * per],
                &w[cam * per..(cam + 1) * per],
            );
            let others = |v: &[f32]| -> Vec<f32> {
                v.iter()
                    .enumerate()
                    .filter(|(i, _)| i / per != cam)
                    .map(|(_, x)| *x)
                    .collect()
            };
            let e = rel_err(&others(g), &others(w));
            assert!(
                e <= 1e-5,
                "{} / {}: relative error {e:e} against tract on the unmasked cameras",
                p.qk,
                p.pv
            );
            let em = rel_err(gm, wm);
            // Scores at −1e4 keep ~1e-3 of themselves in f32, so this holds only because
            // every kernel path forms the q·k dots as tract's kernels do (sequential fused
            // multiply-adds): a path that did not would differ by ~1e-4 here.
            assert!(
                em <= 1e-5,
                "masked camera: relative error {em:e} against tract ({:?} path)",
                KernelPath::detect()
            );
        }
    }
    // Same bits on a second run through a fresh state.
    let again = fused.run(x.clone()).unwrap();
    assert_eq!(f32s(&again[0]), g);
    // And with the problems split across worker threads (three: an uneven partition).
    for threads in [2, 3] {
        let pool = Workers::start(threads, DEFAULT_SPIN, |_| Ok(())).unwrap();
        let par = pool.enter(|| fused.run(x.clone())).unwrap();
        let same = f32s(&par[0])
            .iter()
            .zip(g)
            .all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(
            same,
            "{} / {}: {threads} threads changed the bits",
            p.qk, p.pv
        );
    }
}

#[test]
fn op_matches_tract_on_the_model_layouts() {
    // Local and cross attention as tract declutters them: q [V, Lq, h, d], k [V, Lk, h, d].
    for lk in [180, 540] {
        check_problem(
            &Problem {
                q: vec![6, 180, 2, 32],
                k: vec![6, lk, 2, 32],
                v: vec![6, lk, 2, 32],
                bias: None,
                qk: "ambk,anbk->abmn",
                pv: "abmk,akbn->ambn",
                axis: 3,
            },
            lk as u64,
            None,
        );
    }
    // Global attention: all cameras' tokens in one sequence.
    check_problem(
        &Problem {
            q: vec![1080, 2, 32],
            k: vec![1080, 2, 32],
            v: vec![1080, 2, 32],
            bias: None,
            qk: "mbk,nbk->bmn",
            pv: "bmk,kbn->mbn",
            axis: 2,
        },
        1,
        None,
    );
}

#[test]
fn op_matches_tract_on_sma_with_a_masked_camera() {
    // SMA: 180 tokens query 256 anchors, bias [V, 1, N, A] broadcast over heads; camera 2
    // has no valid anchor (every bias −1e4).
    check_problem(
        &Problem {
            q: vec![6, 180, 2, 32],
            k: vec![6, 256, 2, 32],
            v: vec![6, 256, 2, 32],
            bias: Some(vec![6, 1, 180, 256]),
            qk: "ambk,anbk->abmn",
            pv: "abmk,akbn->ambn",
            axis: 3,
        },
        2,
        Some(2),
    );
}

#[test]
fn op_matches_tract_on_odd_shapes_and_layouts() {
    // K as [B, h, d, Lk] (the ONNX MatMul layout), Lk not a multiple of the block sizes,
    // bias broadcast over the batch, dv not a multiple of 16.
    check_problem(
        &Problem {
            q: vec![3, 2, 37, 24],
            k: vec![3, 2, 24, 149],
            v: vec![3, 2, 149, 40],
            bias: Some(vec![1, 2, 37, 149]),
            qk: "abmk,abkn->abmn",
            pv: "abmk,abkn->abmn",
            axis: 3,
        },
        5,
        None,
    );
    // No batch axis, bias on both axes, dv not a multiple of 8 (the scalar path).
    check_problem(
        &Problem {
            q: vec![29, 16],
            k: vec![131, 16],
            v: vec![131, 20],
            bias: Some(vec![29, 131]),
            qk: "mk,nk->mn",
            pv: "mk,kn->mn",
            axis: 1,
        },
        6,
        None,
    );
}

#[test]
fn op_run_allocates_only_its_output() {
    let p = Problem {
        q: vec![6, 180, 2, 32],
        k: vec![6, 256, 2, 32],
        v: vec![6, 256, 2, 32],
        bias: Some(vec![6, 1, 180, 256]),
        qk: "ambk,anbk->abmn",
        pv: "abmk,akbn->ambn",
        axis: 3,
    };
    let mut m = model(&p).unwrap().into_decluttered().unwrap();
    fused_attention(&mut m).unwrap();
    let op = m
        .nodes()
        .iter()
        .find_map(|n| n.op_as::<NexoAttention>())
        .unwrap()
        .clone();
    let x = inputs(&p, &mut Rng(9), None);
    let mut scratch = vec![op.scratch()];
    let d = common::allocations_in_ten_calls(|| drop(op.run(&x, &mut scratch).unwrap()));
    // Two allocations per call, both the output: its buffer and the `Arc` of the `TValue`
    // (tract's ops each return a fresh tensor; in the runtime both come from the prefaulted
    // pool). No scratch, nothing per head.
    assert_eq!(d.own + d.tract, 20, "{d:?}");
    assert_eq!(d.system, 0);
}

// ---------------------------------------------------------------------------------------
/// `net` for `v` cameras without and with the fused op (the other passes off), run once on
/// `inputs`: the fused attention count, depth and confidence of each.
fn attention_off_and_on(
    net: &Network,
    v: usize,
    inputs: &TVec<TValue>,
) -> [(usize, Vec<f32>, Vec<f32>); 2] {
    [false, true].map(|fused| {
        let options = PlanOptions {
            fused_attention: fused,
            fused_prior: false,
            fused_conv: false,
            fused_linear: false,
            int8_scores: false,
            bf16_attention: Some(false),
        };
        let (plan, d, c) = common::run_planned(net, v, &options, inputs, 1);
        let f = |b: Vec<u32>| b.into_iter().map(f32::from_bits).collect::<Vec<f32>>();
        (plan.fused_attention, f(d), f(c))
    })
}

/// Max |Δdepth| (m) and max relative Δconfidence between two runs of the network.
fn depth_and_confidence_apart(d0: &[f32], d1: &[f32], c0: &[f32], c1: &[f32]) -> (f32, f32) {
    let dd = d0
        .iter()
        .zip(d1)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    let dc = c0
        .iter()
        .zip(c1)
        .map(|(a, b)| (a - b).abs() / b.abs().max(1.0))
        .fold(0f32, f32::max);
    (dd, dc)
}

// The shipped network with and without the fused op.

#[test]
fn whole_network_with_the_fused_op_matches_tract_within_0_1_mm() {
    let net = Network::decode("nexo-small.onnx", &EMBEDDED_F32).unwrap();
    let inputs = common::network_inputs(&net);
    let [(n0, d0, c0), (n1, d1, c1)] = attention_off_and_on(&net, 2, &inputs);
    assert_eq!(n0, 0);
    // 8 transformer blocks (local, cross, global) and the 2 SMA cross-attentions.
    assert_eq!(n1, 10, "fused attention nodes");
    let (dd, dc) = depth_and_confidence_apart(&d0, &d1, &c0, &c1);
    eprintln!("fused vs tract: max |Δdepth| {dd:e} m, max relative Δconfidence {dc:e}");
    assert!(dd <= 1e-4, "max |Δdepth| = {dd} m");
    assert!(dc <= 1e-4, "max relative Δconfidence = {dc}");
    let (_, want) = common::vectors("depth.npy");
    let vs_ort = d1
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(vs_ort <= 1e-3, "fused vs onnxruntime: {vs_ort} m");
}

/// One camera: tract's declutter leaves the camera axis of size 1 on one side of the
/// attention products only (`mbk,anbk->bmn`, `->abmn`); every attention is still taken
/// and matches tract's graph.
#[test]
fn one_camera_network_takes_every_attention() {
    let net = Network::decode("nexo-small.onnx", &EMBEDDED_F32).unwrap();
    let inputs = common::first_camera(&common::network_inputs(&net));
    let [(n0, d0, c0), (n1, d1, c1)] = attention_off_and_on(&net, 1, &inputs);
    assert_eq!((n0, n1), (0, 10), "fused attention nodes at one camera");
    let (dd, dc) = depth_and_confidence_apart(&d0, &d1, &c0, &c1);
    eprintln!("one camera, fused vs tract: max |Δdepth| {dd:e} m, max relative Δconfidence {dc:e}");
    assert!(dd <= 1e-4, "max |Δdepth| = {dd} m");
    assert!(dc <= 1e-4, "max relative Δconfidence = {dc}");
}

/// `cargo test --test attention -- --ignored --nocapture dump_nodes` (STAGE=opt for the
/// optimized graph, FUSED=1 to apply the pass): the network's node list as tract sees it.
#[test]
#[ignore]
fn dump_nodes() {
    let mut r: &[u8] = &EMBEDDED_F32;
    let mut model = tract_onnx::onnx().model_for_read(&mut r).unwrap();
    let facts: [&[usize]; 4] = [&[6, 3, 160, 288], &[6, 180, 64], &[6, 256, 3], &[6, 256]];
    for (i, s) in facts.iter().enumerate() {
        model
            .set_input_fact(i, f32::fact(s.to_vec()).into())
            .unwrap();
    }
    let mut m = model.into_typed().unwrap().into_decluttered().unwrap();
    if std::env::var("FUSED").is_ok() {
        eprintln!("fused {}", fused_attention(&mut m).unwrap());
    }
    if std::env::var("STAGE").as_deref() == Ok("opt") {
        m = m.into_optimized().unwrap();
    }
    for id in m.eval_order().unwrap() {
        let n = m.node(id);
        let f: Vec<String> = n.outputs.iter().map(|o| format!("{:?}", o.fact)).collect();
        println!(
            "{id} {} [{}] {:?} in={:?} -> {}",
            n.name,
            n.op().name(),
            n.op().info().unwrap_or_default(),
            n.inputs,
            f.join(" ")
        );
    }
}
