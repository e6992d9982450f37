//! Measurement helpers behind `nexo bench`: latency summaries, the onnxruntime peer, the
//! matmul roofline probe, the host's steal time and the latency plot.

pub mod host;
pub mod peer;
pub mod plot;
pub mod roofline;
pub mod steal;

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

/// Each frame's time over the median of the `2·half + 1` frames around it (the window
/// slides inward at the ends), sorted ascending. On a shared host the same work runs at
/// one speed for seconds and at another, ~20 % slower, for the next seconds (the host's
/// doing as far as traces show: it happens with the thread pinned, and every stage of the
/// frame slows down together); percentiles over a whole run mix those regimes. Against its
/// neighbours a frame shows what varies from one frame to the next — the software's own
/// spread and the host's short hiccups together, so it is an upper bound on the former.
/// Empty when there are fewer frames than one window.
pub fn local_ratios(ns: &[u64], half: usize) -> Vec<f64> {
    let w = 2 * half + 1;
    if ns.len() < w {
        return Vec::new();
    }
    let mut win = vec![0u64; w];
    let mut out: Vec<f64> = (0..ns.len())
        .map(|i| {
            let lo = i.saturating_sub(half).min(ns.len() - w);
            win.copy_from_slice(&ns[lo..lo + w]);
            win.sort_unstable();
            ns[i] as f64 / win[half].max(1) as f64
        })
        .collect();
    out.sort_by(f64::total_cmp);
    out
}

/// The value at quantile `q` of ascending `sorted` (nearest rank).
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let k = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[k - 1]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_change_of_host_speed_is_not_a_frame_to_frame_spread() {
        // 100 frames at 58 ms, then 100 at 71 ms: the run's p99.9/p50 is 1.22, yet no
        // frame differs from its neighbours.
        let ns: Vec<u64> = (0..200)
            .map(|i| if i < 100 { 58_000_000 } else { 71_000_000 })
            .collect();
        let r = local_ratios(&ns, 4);
        assert_eq!(r.len(), 200);
        assert!(
            (quantile(&r, 1.0) - 1.0).abs() < 1e-12,
            "{}",
            quantile(&r, 1.0)
        );
        assert!((quantile(&r, 0.0) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn one_slow_frame_shows_at_its_ratio() {
        let mut ns = vec![50_000_000u64; 200];
        ns[0] = 60_000_000; // at the edge the window slides inward
        ns[137] = 55_000_000;
        let r = local_ratios(&ns, 4);
        assert!((quantile(&r, 1.0) - 1.2).abs() < 1e-12);
        assert!((r[r.len() - 2] - 1.1).abs() < 1e-12);
        assert!((quantile(&r, 0.5) - 1.0).abs() < 1e-12);
        assert!(local_ratios(&ns[..8], 4).is_empty());
    }
}
