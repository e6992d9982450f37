//! The machine's matmul peaks: one large f32 MatMul planned and run by tract on this CPU, and
//! one large integer product on nexo's int8 kernel (`kernels::linear_int8`, what an int8
//! network's quantized products run; tract's own i8 matmul is not in an int8 frame). With
//! `threads` > 1 each thread runs its own product at the same time and the throughputs add
//! up: nexo's threads split its own operators, and the library is built without tract's
//! executor threads.
//!
//! The peak is sampled again after every block of timed frames, not once before them: on a
//! shared host the speed of a core moves within a run, and a peak probed in one quiet moment
//! over frames timed in a slow one (or the reverse) made the roofline fraction read anywhere
//! from 0.5 to 1.1 for the same build. The median of the samples spans the same minutes as
//! the frames' p50.

use std::time::Instant;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::einsum::EinSum;

use super::quantile;
use crate::kernels::linear_int8::{product, Int8Path, QuantWeights};

/// Side of the probe's square products: large enough to run at the kernels' peak, small
/// enough (~1.5 ms at 180 GFLOP/s) to sample between blocks of frames.
const N: usize = 512;

fn plan() -> TractResult<(Arc<TypedSimplePlan>, TValue)> {
    let mut m = TypedModel::default();
    let a = m.add_source("a", f32::fact([N, N]))?;
    let b = m.add_const("b", Tensor::zero::<f32>(&[N, N])?)?;
    let axes: tract_onnx::tract_core::axes::AxesMapping = "mk,kn->mn".parse()?;
    let c = m.wire_node("mm", EinSum::new(axes, f32::datum_type()), &[a, b])?;
    m.select_output_outlets(&c)?;
    let plan = m.into_optimized()?.into_runnable()?;
    let mut input = Tensor::zero::<f32>(&[N, N])?;
    input
        .try_as_plain_ram_mut()?
        .as_slice_mut::<f32>()?
        .iter_mut()
        .enumerate()
        .for_each(|(i, x)| *x = (i % 7) as f32);
    Ok((plan, input.into_tvalue()))
}

/// One thread's integer product: the activations and its own output.
struct Int8Lane {
    x: Vec<f32>,
    out: Vec<f32>,
}

struct Int8Probe {
    weights: QuantWeights,
    path: Int8Path,
    lanes: Vec<Int8Lane>,
}

/// Least, median and largest of a probe's samples (GFLOP/s or GOP/s, summed over threads).
#[derive(Clone, Copy, Debug)]
pub struct Spread {
    /// The sample taken before the frames (what the probe read when it ran once).
    pub first: f64,
    pub min: f64,
    pub median: f64,
    pub max: f64,
    pub samples: usize,
}

fn spread(v: &[f64]) -> Option<Spread> {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    Some(Spread {
        first: *v.first()?,
        min: s[0],
        // The frames' p50 is a nearest-rank quantile too.
        median: quantile(&s, 0.5),
        max: s[s.len() - 1],
        samples: s.len(),
    })
}

/// GFLOP/s (or GOP/s) of one N³ product on each item's own thread at once, each thread's
/// best of `reps` runs, summed over the threads.
fn sample_threads<T: Send>(
    items: &mut [T],
    reps: usize,
    run: impl Fn(&mut T) -> TractResult<()> + Sync,
) -> TractResult<f64> {
    let ops = 2.0 * (N * N * N) as f64;
    let run = &run;
    std::thread::scope(|s| {
        let handles: Vec<_> = items
            .iter_mut()
            .map(|item| {
                s.spawn(move || -> TractResult<f64> {
                    let mut best = f64::INFINITY;
                    for _ in 0..reps.max(1) {
                        let t = Instant::now();
                        run(item)?;
                        best = best.min(t.elapsed().as_secs_f64());
                    }
                    Ok(ops / best / 1e9)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("probe thread panicked")))
            })
            .sum()
    })
}

/// Repetitions in one sample; the sample is the best of them.
pub const REPS: usize = 6;

/// The peaks of this host, sampled as often as the bench asks. Everything it runs is planned
/// and allocated in [`PeakProbe::new`]; tract's run allocates its output, so sample it
/// between timed frames, never inside one.
pub struct PeakProbe {
    f32_plans: Vec<(Arc<TypedSimplePlan>, TValue)>,
    int8: Option<Int8Probe>,
    f32_samples: Vec<f64>,
    int8_samples: Vec<f64>,
}

impl PeakProbe {
    /// A probe for `threads` threads at once; `int8_bits` (7 or 8: AVX2 runs the two
    /// differently) adds nexo's integer kernel with weights of that width.
    pub fn new(threads: usize, int8_bits: Option<u32>) -> TractResult<PeakProbe> {
        let threads = threads.max(1);
        let f32_plans = (0..threads).map(|_| plan()).collect::<TractResult<_>>()?;
        let int8 = match int8_bits {
            None => None,
            Some(bits) => {
                let top = (1i32 << (bits.clamp(2, 8) - 1)) - 1;
                let weights = QuantWeights::new(
                    N,
                    N,
                    |k, c| ((k * 31 + c * 17) as i32 % (2 * top + 1) - top) as i8,
                    1.0,
                    &vec![1e-3; N],
                    None,
                )
                .map_err(|e| anyhow::anyhow!("{e}"))?;
                let lanes = (0..threads)
                    .map(|_| Int8Lane {
                        x: (0..N * N).map(|i| (i % 255) as f32 - 127.0).collect(),
                        out: vec![0f32; N * N],
                    })
                    .collect();
                Some(Int8Probe {
                    weights,
                    path: Int8Path::detect(),
                    lanes,
                })
            }
        };
        Ok(PeakProbe {
            f32_plans,
            int8,
            f32_samples: Vec::new(),
            int8_samples: Vec::new(),
        })
    }

    /// Takes one sample of each peak: every thread runs its product `reps` times at once,
    /// and each thread's best time counts.
    pub fn sample(&mut self, reps: usize) -> TractResult<()> {
        let f32_peak = sample_threads(&mut self.f32_plans, reps, |(p, x)| {
            p.run(tvec![x.clone()]).map(|_| ())
        })?;
        self.f32_samples.push(f32_peak);
        if let Some(p) = self.int8.as_mut() {
            let (w, path) = (&p.weights, p.path);
            let int8_peak = sample_threads(&mut p.lanes, reps, |lane| {
                product(w, path, &lane.x, N, &mut lane.out);
                Ok(())
            })?;
            self.int8_samples.push(int8_peak);
        }
        Ok(())
    }

    /// The f32 matmul peak (tract), GFLOP/s summed over the threads, over the samples taken.
    pub fn f32_peak(&self) -> Option<Spread> {
        spread(&self.f32_samples)
    }

    /// nexo's integer kernel's peak, GOP/s, where the probe has one.
    pub fn int8_peak(&self) -> Option<Spread> {
        spread(&self.int8_samples)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_is_the_samples_order_statistics() {
        assert!(spread(&[]).is_none());
        let s = spread(&[3.0, 1.0, 2.0]).unwrap();
        assert_eq!((s.min, s.median, s.max, s.samples), (1.0, 2.0, 3.0, 3));
        assert_eq!(s.first, 3.0);
        // Nearest rank, as the frames' p50: the lower middle of an even count.
        let s = spread(&[4.0, 1.0, 2.0, 3.0]).unwrap();
        assert_eq!((s.min, s.median, s.max, s.samples), (1.0, 2.0, 4.0, 4));
    }

    #[test]
    fn every_sample_reads_a_peak_of_each_kernel() {
        let mut p = PeakProbe::new(2, Some(8)).unwrap();
        p.sample(1).unwrap();
        p.sample(1).unwrap();
        let f = p.f32_peak().unwrap();
        let i = p.int8_peak().unwrap();
        assert_eq!((f.samples, i.samples), (2, 2));
        assert!(f.min > 0.0 && f.min.is_finite() && f.min <= f.median && f.median <= f.max);
        assert!(i.min > 0.0 && i.min.is_finite());
        let f32_only = PeakProbe::new(1, None).unwrap();
        assert!(f32_only.f32_peak().is_none() && f32_only.int8_peak().is_none());
    }
}
