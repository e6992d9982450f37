//! Measurement helpers behind `nexo bench`: latency summaries, the onnxruntime peer, the
//! matmul roofline probe and the latency plot.

pub mod host;
pub mod peer;
pub mod plot;
pub mod roofline;

use hdrhistogram::Histogram;

/// Latency percentiles of one histogram (recorded in nanoseconds), in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Summary {
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub p999_ms: f64,
    pub max_ms: f64,
    pub mean_ms: f64,
    pub count: u64,
}

/// A histogram for 1 µs .. 100 s in nanoseconds at 3 significant digits.
pub fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1_000, 100_000_000_000, 3).expect("static bounds are valid")
}

pub fn record(h: &mut Histogram<u64>, ns: u64) {
    h.saturating_record(ns.clamp(1_000, 100_000_000_000));
}

pub fn summary(h: &Histogram<u64>) -> Summary {
    let ms = |v: u64| v as f64 / 1e6;
    Summary {
        p50_ms: ms(h.value_at_quantile(0.5)),
        p99_ms: ms(h.value_at_quantile(0.99)),
        p999_ms: ms(h.value_at_quantile(0.999)),
        max_ms: ms(h.max()),
        mean_ms: h.mean() / 1e6,
        count: h.len(),
    }
}
