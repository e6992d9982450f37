//! Depth metrics of the paper (Eigen et al.): AbsRel, SqRel, RMSE, RMSElog and the
//! threshold accuracies δ < 1.25ᵏ, on pixels whose reference depth lies in
//! (min, max]; predictions are clamped to [min, max] first, as in
//! `python/nexo_model/metrics.py`, so that a prediction of 0 or ∞ cannot produce NaN.
//!
//! Averaging follows the Python reference too: metrics are computed per image, then the
//! per-image values are averaged ([`MeanMetrics`]) — an image with few valid pixels weighs
//! as much as a dense one.

use serde_json::{json, Value};

/// The depth range that counts (metres): reference depth in (min, max], prediction clamped.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Caps {
    pub min: f32,
    pub max: f32,
}

impl Default for Caps {
    fn default() -> Self {
        Caps {
            min: 0.1,
            max: 80.0,
        }
    }
}

impl Caps {
    /// The caps from the command line's `--min-depth` / `--max-depth`: 0 ≤ min < max, both
    /// finite.
    pub fn new(min: f32, max: f32) -> Result<Caps, String> {
        if !(min.is_finite() && max.is_finite()) || min < 0.0 || max <= min {
            return Err(format!(
                "--min-depth {min} / --max-depth {max}: need 0 <= min < max, both finite"
            ));
        }
        Ok(Caps { min, max })
    }

    /// Whether a reference depth counts.
    #[inline]
    pub fn valid(&self, d: f32) -> bool {
        d > self.min && d <= self.max
    }

    #[inline]
    pub fn clamp(&self, d: f32) -> f32 {
        // NaN clamps to NaN; treat it as the far cap so the sums stay finite.
        if d.is_nan() {
            self.max
        } else {
            d.clamp(self.min, self.max)
        }
    }
}

/// One set of the seven metrics.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DepthMetrics {
    pub abs_rel: f64,
    pub sq_rel: f64,
    pub rmse: f64,
    pub rmse_log: f64,
    pub delta1: f64,
    pub delta2: f64,
    pub delta3: f64,
}

impl DepthMetrics {
    pub fn to_json(&self) -> Value {
        json!({
            "abs_rel": self.abs_rel,
            "sq_rel": self.sq_rel,
            "rmse": self.rmse,
            "rmse_log": self.rmse_log,
            "delta1": self.delta1,
            "delta2": self.delta2,
            "delta3": self.delta3,
        })
    }

    /// Writes the seven keys into an existing JSON object.
    pub fn extend_json(&self, obj: &mut Value) {
        if let (Some(o), Value::Object(m)) = (obj.as_object_mut(), self.to_json()) {
            o.extend(m);
        }
    }

    fn fields(&self) -> [f64; 7] {
        [
            self.abs_rel,
            self.sq_rel,
            self.rmse,
            self.rmse_log,
            self.delta1,
            self.delta2,
            self.delta3,
        ]
    }

    fn from_fields(f: [f64; 7]) -> DepthMetrics {
        DepthMetrics {
            abs_rel: f[0],
            sq_rel: f[1],
            rmse: f[2],
            rmse_log: f[3],
            delta1: f[4],
            delta2: f[5],
            delta3: f[6],
        }
    }
}

/// Sums over the pixels of one image (or one camera pair); f64 so that 10⁶ pixels sum
/// without drift.
#[derive(Debug, Clone, Copy, Default)]
pub struct PixelAccumulator {
    n: u64,
    abs_rel: f64,
    sq_rel: f64,
    sq: f64,
    sq_log: f64,
    d: [u64; 3],
}

impl PixelAccumulator {
    /// Adds one pixel: `pred` and `reference` already clamped/validated by the caller.
    #[inline]
    pub fn add(&mut self, pred: f32, reference: f32) {
        let (p, g) = (pred as f64, reference as f64);
        let e = p - g;
        self.n += 1;
        self.abs_rel += e.abs() / g;
        self.sq_rel += e * e / g;
        self.sq += e * e;
        let l = p.ln() - g.ln();
        self.sq_log += l * l;
        let ratio = (p / g).max(g / p);
        for (k, t) in [1.25f64, 1.25 * 1.25, 1.25 * 1.25 * 1.25]
            .iter()
            .enumerate()
        {
            if ratio < *t {
                self.d[k] += 1;
            }
        }
    }

    /// Adds a pixel when the reference counts, clamping the prediction.
    #[inline]
    pub fn add_capped(&mut self, pred: f32, reference: f32, caps: &Caps) {
        if caps.valid(reference) {
            self.add(caps.clamp(pred), reference);
        }
    }

    pub fn pixels(&self) -> u64 {
        self.n
    }

    /// The metrics, or `None` without pixels.
    pub fn finish(&self) -> Option<DepthMetrics> {
        if self.n == 0 {
            return None;
        }
        let n = self.n as f64;
        Some(DepthMetrics {
            abs_rel: self.abs_rel / n,
            sq_rel: self.sq_rel / n,
            rmse: (self.sq / n).sqrt(),
            rmse_log: (self.sq_log / n).sqrt(),
            delta1: self.d[0] as f64 / n,
            delta2: self.d[1] as f64 / n,
            delta3: self.d[2] as f64 / n,
        })
    }
}

/// Metrics of one image: `pred` and `gt` of the same size, GT 0 (or outside the caps) =
/// no ground truth. `None` when no pixel has ground truth.
pub fn image_metrics(pred: &[f32], gt: &[f32], caps: &Caps) -> Option<DepthMetrics> {
    let mut acc = PixelAccumulator::default();
    for (&p, &g) in pred.iter().zip(gt) {
        acc.add_capped(p, g, caps);
    }
    acc.finish()
}

/// The mean of per-image (per-pair, per-frame) metrics.
#[derive(Debug, Clone, Copy, Default)]
pub struct MeanMetrics {
    sum: [f64; 7],
    n: usize,
}

impl MeanMetrics {
    pub fn add(&mut self, m: &DepthMetrics) {
        for (s, v) in self.sum.iter_mut().zip(m.fields()) {
            *s += v;
        }
        self.n += 1;
    }

    /// Items averaged so far.
    pub fn count(&self) -> usize {
        self.n
    }

    pub fn mean(&self) -> Option<DepthMetrics> {
        if self.n == 0 {
            return None;
        }
        Some(DepthMetrics::from_fields(
            self.sum.map(|s| s / self.n as f64),
        ))
    }
}

/// Per-camera and overall means of per-image metrics, cameras keyed by name in order of
/// first appearance (so a dataset whose rig changes between frames still reports every
/// camera).
#[derive(Debug, Clone, Default)]
pub struct CameraMetrics {
    pub overall: MeanMetrics,
    pub cameras: Vec<(String, MeanMetrics)>,
}

impl CameraMetrics {
    pub fn add(&mut self, camera: &str, m: &DepthMetrics) {
        self.overall.add(m);
        match self.cameras.iter_mut().find(|(n, _)| n == camera) {
            Some((_, acc)) => acc.add(m),
            None => {
                let mut acc = MeanMetrics::default();
                acc.add(m);
                self.cameras.push((camera.to_string(), acc));
            }
        }
    }
}
