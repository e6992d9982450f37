//! The classical LiDAR-densification baseline: inverse-distance weighting of the same
//! anchors the network is given, per camera, at the network resolution (then resampled to
//! the native size exactly like the network's output). As in
//! `python/nexo_model/metrics.py::idw_densify`: each pixel takes its k = 8 nearest anchors
//! in pixel distance with weights 1 / distᵖ, p = 2; a camera without anchors gets a
//! constant 10 m.
//!
//! Anchor (u/W, v/H) are normalized with the pixel-centre convention, so the anchor sits at
//! pixel `u·W − 0.5` (the Python reference compares against `u·W`, half a pixel off, which
//! likely explains most of the 1–4 % difference in AbsRel; see docs/evaluation.md).

use crate::anchors::Anchor;

/// IDW settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IdwConfig {
    pub k: usize,
    pub power: f32,
    /// Depth of a camera that has no anchors (metres).
    pub fill: f32,
}

impl Default for IdwConfig {
    fn default() -> Self {
        IdwConfig {
            k: 8,
            power: 2.0,
            fill: 10.0,
        }
    }
}

const MAX_K: usize = 32;

/// Densifies one camera's anchors into a `width × height` depth map (row-major).
pub fn idw_densify(anchors: &[Anchor], width: u32, height: u32, cfg: &IdwConfig) -> Vec<f32> {
    let (w, h) = (width as usize, height as usize);
    let pts: Vec<[f32; 3]> = anchors
        .iter()
        .filter(|a| a.depth.is_finite() && a.depth > 0.0)
        .map(|a| [a.u * width as f32 - 0.5, a.v * height as f32 - 0.5, a.depth])
        .collect();
    if pts.is_empty() {
        return vec![cfg.fill; w * h];
    }
    let k = cfg.k.clamp(1, MAX_K).min(pts.len());
    let mut out = vec![0f32; w * h];
    // The k smallest squared distances so far, ascending; ties keep the earlier anchor, so
    // the map does not depend on anything but the anchor order.
    let mut best_d = [f32::INFINITY; MAX_K];
    let mut best_z = [0f32; MAX_K];
    for y in 0..h {
        for x in 0..w {
            best_d[..k].fill(f32::INFINITY);
            let (px, py) = (x as f32, y as f32);
            for p in &pts {
                let d2 = (p[0] - px) * (p[0] - px) + (p[1] - py) * (p[1] - py);
                if d2 < best_d[k - 1] {
                    let mut i = k - 1;
                    while i > 0 && best_d[i - 1] > d2 {
                        best_d[i] = best_d[i - 1];
                        best_z[i] = best_z[i - 1];
                        i -= 1;
                    }
                    best_d[i] = d2;
                    best_z[i] = p[2];
                }
            }
            let (mut num, mut den) = (0f64, 0f64);
            for i in 0..k {
                let dist = best_d[i].sqrt().max(1e-3);
                let wgt = 1.0 / (dist as f64).powf(cfg.power as f64);
                num += wgt * best_z[i] as f64;
                den += wgt;
            }
            out[y * w + x] = (num / den) as f32;
        }
    }
    out
}
