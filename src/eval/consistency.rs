//! Cross-view consistency (paper): for each adjacent camera pair (ring order by yaw), the
//! source camera's predicted depth is warped into the target with the calibrated relative
//! pose and compared with the target's own prediction, both directions, averaged over the
//! directed pairs; the same seven metrics with the target prediction as the reference.
//!
//! Which warped pixels count:
//! - they land inside the target image (bilinear support) in front of the target camera;
//! - z-buffer occlusion test: among the source pixels landing on one target pixel, only
//!   those within 5 % of the nearest survive (the others are hidden behind it in the
//!   target view);
//! - a point can also be hidden in the target by something the source camera does not see
//!   (outside its field of view), which no z-buffer built from the source detects. With
//!   dense ground truth at the network size (synthetic data) the test of
//!   `python/evaluate.py` decides: the ground-truth point, transferred, agrees with the
//!   target's ground truth within 5 % (in log depth). Without it the target's prediction
//!   decides: a warped point more than 25 % behind the target's predicted surface is
//!   occluded. That test is one-sided, but an inconsistency is still counted in the
//!   other direction of the pair (the nearer prediction warped onto the farther one);
//! - a directed pair with fewer than 16 such pixels is left out.

use crate::calib::{Camera, Rig};

use super::metrics::{Caps, DepthMetrics, MeanMetrics, PixelAccumulator};

/// Relative z-buffer tolerance.
const ZBUF_TOL: f32 = 0.05;
/// Without ground truth, a warped point this much (relative) behind the target's predicted
/// surface counts as occluded in the target.
const OCCLUDED: f32 = 0.25;
/// Ground-truth agreement, |ln z − ln z'|.
const GT_TOL: f32 = 0.05;
const MIN_PIXELS: u64 = 16;

/// Cross-view consistency of one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CrossView {
    pub metrics: DepthMetrics,
    /// Directed pairs that had enough overlap.
    pub pairs: usize,
    pub pixels: u64,
}

/// Source camera → target camera in f32: `q = m·p + c`, then the target intrinsics; for
/// cameras with a lens model, through their unprojection and projection (f64).
struct Warp {
    m: [[f32; 3]; 3],
    c: [f32; 3],
    src: [f32; 4],
    dst: [f32; 4],
    /// The two cameras when either has a lens model.
    lenses: Option<(Camera, Camera)>,
}

impl Warp {
    fn new(s: &Camera, t: &Camera) -> Warp {
        let rt = t.rotation.inverse();
        let m = (rt * s.rotation).into_inner();
        let c = rt * (s.translation - t.translation);
        let mut mm = [[0f32; 3]; 3];
        for (r, row) in mm.iter_mut().enumerate() {
            for (k, v) in row.iter_mut().enumerate() {
                *v = m[(r, k)] as f32;
            }
        }
        let k = |c: &Camera| [c.fx as f32, c.fy as f32, c.cx as f32, c.cy as f32];
        let pinhole = |c: &Camera| c.lens.model() == crate::calib::LensModel::Pinhole;
        Warp {
            m: mm,
            c: [c.x as f32, c.y as f32, c.z as f32],
            src: k(s),
            dst: k(t),
            lenses: (!pinhole(s) || !pinhole(t)).then(|| (s.clone(), t.clone())),
        }
    }

    /// Source pixel (x, y) at depth d (the source camera's quantity) → target (u, v, depth
    /// in the target's quantity); NaN when the point has no image in the target.
    #[inline]
    fn apply(&self, x: f32, y: f32, d: f32) -> (f32, f32, f32) {
        if let Some((s, t)) = &self.lenses {
            let nan = (f32::NAN, f32::NAN, f32::NAN);
            let Some(p) = s.point_at(x as f64, y as f64, d as f64) else {
                return nan;
            };
            let q = t.ego_to_cam(&s.cam_to_ego(&p));
            return match t.project_cam(&q) {
                Some((u, v)) => (u as f32, v as f32, t.depth_of(&q) as f32),
                None => nan,
            };
        }
        let [fx, fy, cx, cy] = self.src;
        let p = [(x - cx) / fx * d, (y - cy) / fy * d, d];
        let m = &self.m;
        let q = |r: usize| m[r][0] * p[0] + m[r][1] * p[1] + m[r][2] * p[2] + self.c[r];
        let (qx, qy, qz) = (q(0), q(1), q(2));
        let [fx, fy, cx, cy] = self.dst;
        (fx * qx / qz + cx, fy * qy / qz + cy, qz)
    }
}

/// The mean over directed pairs that had at least [`MIN_PIXELS`] comparable pixels.
#[derive(Default)]
struct PairMean {
    mean: MeanMetrics,
    pixels: u64,
}

impl PairMean {
    fn add(&mut self, acc: &PixelAccumulator) {
        if acc.pixels() >= MIN_PIXELS {
            if let Some(m) = acc.finish() {
                self.mean.add(&m);
                self.pixels += acc.pixels();
            }
        }
    }

    fn finish(&self) -> Option<CrossView> {
        Some(CrossView {
            metrics: self.mean.mean()?,
            pairs: self.mean.count(),
            pixels: self.pixels,
        })
    }
}

/// Bilinear sample of `map` at (u, v) ∈ [0, W−1] × [0, H−1]; `None` when any of the four
/// taps has no depth (a depth edge or a hole).
#[inline]
fn bilinear(map: &[f32], w: usize, h: usize, u: f32, v: f32) -> Option<f32> {
    let (x0, y0) = (u.floor() as usize, v.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (u - x0 as f32, v - y0 as f32);
    let t = [
        map[y0 * w + x0],
        map[y0 * w + x1],
        map[y1 * w + x0],
        map[y1 * w + x1],
    ];
    if t.iter().any(|d| !(*d > 0.0 && d.is_finite())) {
        return None;
    }
    let top = t[0] + (t[1] - t[0]) * fx;
    let bot = t[2] + (t[3] - t[2]) * fx;
    Some(top + (bot - top) * fy)
}

/// One direction, source `i` → target `j`; depth maps at the size of the cameras.
fn directed(
    si: &Camera,
    sj: &Camera,
    pi: &[f32],
    pj: &[f32],
    gt: Option<(&[f32], &[f32])>,
    caps: &Caps,
    zbuf: &mut Vec<f32>,
) -> PixelAccumulator {
    let (w, h) = (sj.width as usize, sj.height as usize);
    let (sw, sh) = (si.width as usize, si.height as usize);
    let warp = Warp::new(si, sj);
    let inside =
        |u: f32, v: f32| u >= 0.0 && v >= 0.0 && u <= (w - 1) as f32 && v <= (h - 1) as f32;
    let gt_visible = |x: usize, y: usize| -> bool {
        let Some((gi, gj)) = gt else { return true };
        let g = gi[y * sw + x];
        if !caps.valid(g) {
            return false;
        }
        let (u, v, z) = warp.apply(x as f32, y as f32, g);
        if !(z > caps.min && inside(u, v)) {
            return false;
        }
        let r = gj[(v.round() as usize) * w + u.round() as usize];
        caps.valid(r) && (z.ln() - r.ln()).abs() < GT_TOL
    };
    // Pass 1: the nearest warped depth per target pixel.
    zbuf.clear();
    zbuf.resize(w * h, f32::INFINITY);
    let mut warped = Vec::new();
    for y in 0..sh {
        for x in 0..sw {
            let d = pi[y * sw + x];
            if !caps.valid(d) {
                continue;
            }
            let (u, v, z) = warp.apply(x as f32, y as f32, d);
            if !(z > caps.min && inside(u, v)) {
                continue;
            }
            let k = (v.round() as usize) * w + u.round() as usize;
            zbuf[k] = zbuf[k].min(z);
            warped.push((x, y, u, v, z, k));
        }
    }
    // Pass 2: compare the survivors with the target's prediction.
    let mut acc = PixelAccumulator::default();
    for (x, y, u, v, z, k) in warped {
        if z > zbuf[k] * (1.0 + ZBUF_TOL) || !gt_visible(x, y) {
            continue;
        }
        let Some(r) = bilinear(pj, w, h, u, v) else {
            continue;
        };
        // Without ground truth the target's own prediction is the occlusion test: a point
        // well behind the surface the target sees there is hidden from it.
        if gt.is_none() && z > r * (1.0 + OCCLUDED) {
            continue;
        }
        acc.add(caps.clamp(z), caps.clamp(r));
    }
    acc
}

/// Cross-view consistency of the depth maps `depth` ([V, H, W], rig order, every camera of
/// `rig` at that size). `gt`, when given, is dense ground truth of the same layout and
/// enables the ground-truth visibility test. `None` without a pair that overlaps.
pub fn cross_view(rig: &Rig, depth: &[f32], gt: Option<&[f32]>, caps: &Caps) -> Option<CrossView> {
    let plane = |c: usize| {
        let cam = &rig.cameras[c];
        (cam.width * cam.height) as usize
    };
    let offsets: Vec<usize> = (0..rig.len())
        .scan(0, |o, c| {
            let here = *o;
            *o += plane(c);
            Some(here)
        })
        .collect();
    let span = |c: usize| offsets[c]..offsets[c] + plane(c);
    let mut pairs = PairMean::default();
    let mut zbuf = Vec::new();
    for (a, b) in rig.adjacent_pairs() {
        for (i, j) in [(a, b), (b, a)] {
            let acc = directed(
                &rig.cameras[i],
                &rig.cameras[j],
                &depth[span(i)],
                &depth[span(j)],
                gt.map(|g| (&g[span(i)], &g[span(j)])),
                caps,
                &mut zbuf,
            );
            pairs.add(&acc);
        }
    }
    pairs.finish()
}

/// `cam` (camera → one ego frame) expressed in another ego frame, `p_other = r·p + t`.
fn moved(cam: &Camera, r: &nalgebra::Rotation3<f64>, t: &nalgebra::Vector3<f64>) -> Camera {
    let mut c = cam.clone();
    c.rotation = r * cam.rotation;
    c.translation = r * cam.translation + t;
    c
}

/// Temporal consistency: each camera's depth at t warped into the same camera at t−1
/// with the ego motion, and back, compared as [`cross_view`] compares neighbours (same
/// visibility tests; with dense ground truth, moving objects drop out because their
/// ground truth does not transfer). `now_to_past` maps the current ego frame into the
/// previous one (`p_past = r·p_now + t`); `rig` and `past` share their layout, the maps
/// are [V, H, W] at the cameras' sizes. `None` without a camera that overlaps.
#[allow(clippy::too_many_arguments)]
pub fn temporal(
    rig: &Rig,
    past: &Rig,
    now_to_past: (nalgebra::Rotation3<f64>, nalgebra::Vector3<f64>),
    depth: &[f32],
    past_depth: &[f32],
    gt: Option<(&[f32], &[f32])>,
    caps: &Caps,
) -> Option<CrossView> {
    let (r, t) = now_to_past;
    let (ri, ti) = (r.inverse(), -(r.inverse() * t));
    let mut pairs = PairMean::default();
    let mut zbuf = Vec::new();
    let mut off = 0usize;
    for (now, then) in rig.cameras.iter().zip(&past.cameras) {
        let n = (now.width * now.height) as usize;
        let span = off..off + n;
        off += n;
        let dirs = [
            (moved(now, &r, &t), then.clone(), depth, past_depth, false),
            (moved(then, &ri, &ti), now.clone(), past_depth, depth, true),
        ];
        for (src, dst, ps, pd, back) in &dirs {
            let g = gt.map(|(a, b)| {
                let (a, b) = (&a[span.clone()], &b[span.clone()]);
                if *back {
                    (b, a)
                } else {
                    (a, b)
                }
            });
            let acc = directed(
                src,
                dst,
                &ps[span.clone()],
                &pd[span.clone()],
                g,
                caps,
                &mut zbuf,
            );
            pairs.add(&acc);
        }
    }
    pairs.finish()
}
