//! 3-D reconstruction metrics (paper, table 4): the predicted depth of every camera,
//! unprojected at the ground-truth pixels into one ego-frame cloud, is aligned to the
//! ground-truth cloud by point-to-point ICP; then Accuracy = mean distance from a predicted
//! point to its nearest ground-truth point and Completeness = mean distance from a
//! ground-truth point to its nearest predicted point (metres).

use nalgebra::{Matrix3, Rotation3, Vector3};

use super::kdtree::KdTree;

/// ICP settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpConfig {
    pub max_iterations: usize,
    /// Correspondences farther apart than this (metres) are ignored: depth errors of a few
    /// metres at long range would otherwise drag the alignment (trimmed ICP).
    pub max_distance: f32,
    /// Stop when the mean inlier distance changes by less than this (metres).
    pub tolerance: f64,
    /// At most this many source points take part in the alignment (evenly strided), which
    /// bounds the cost per frame; the final distances use every point.
    pub max_points: usize,
}

impl Default for IcpConfig {
    fn default() -> Self {
        IcpConfig {
            max_iterations: 30,
            max_distance: 1.0,
            tolerance: 1e-4,
            max_points: 8_000,
        }
    }
}

/// A rigid transform p ↦ R p + t.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rigid {
    pub rotation: Rotation3<f64>,
    pub translation: Vector3<f64>,
}

impl Rigid {
    pub fn identity() -> Rigid {
        Rigid {
            rotation: Rotation3::identity(),
            translation: Vector3::zeros(),
        }
    }

    #[inline]
    pub fn apply(&self, p: [f32; 3]) -> [f32; 3] {
        let v =
            self.rotation * Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) + self.translation;
        [v.x as f32, v.y as f32, v.z as f32]
    }

    /// `self` after `first`.
    pub fn compose(&self, first: &Rigid) -> Rigid {
        Rigid {
            rotation: self.rotation * first.rotation,
            translation: self.rotation * first.translation + self.translation,
        }
    }
}

/// The least-squares rigid transform taking `src[i]` onto `dst[i]` (Kabsch/Umeyama without
/// scale, through nalgebra's SVD). `None` for fewer than 3 pairs or a degenerate SVD.
pub fn kabsch(src: &[[f32; 3]], dst: &[[f32; 3]]) -> Option<Rigid> {
    let n = src.len().min(dst.len());
    if n < 3 {
        return None;
    }
    let v = |p: &[f32; 3]| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    let (mut cs, mut cd) = (Vector3::zeros(), Vector3::zeros());
    for i in 0..n {
        cs += v(&src[i]);
        cd += v(&dst[i]);
    }
    cs /= n as f64;
    cd /= n as f64;
    let mut h = Matrix3::zeros();
    for i in 0..n {
        h += (v(&src[i]) - cs) * (v(&dst[i]) - cd).transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    // Reflection guard: flip the axis of the smallest singular value when det < 0.
    let d = (vt.transpose() * u.transpose()).determinant().signum();
    let r = vt.transpose() * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    if !r.iter().all(|x| x.is_finite()) {
        return None;
    }
    let rotation = Rotation3::from_matrix_unchecked(r);
    Some(Rigid {
        rotation,
        translation: cd - rotation * cs,
    })
}

/// What ICP did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpResult {
    pub transform: Rigid,
    pub iterations: usize,
    /// Mean inlier correspondence distance after the last iteration (metres).
    pub mean_distance: f64,
    pub inliers: usize,
}

/// Aligns `src` onto the cloud in `target` by point-to-point ICP from the identity.
pub fn icp(src: &[[f32; 3]], target: &KdTree, cfg: &IcpConfig) -> IcpResult {
    let step = src.len().div_ceil(cfg.max_points.max(1)).max(1);
    let sample: Vec<[f32; 3]> = src.iter().step_by(step).copied().collect();
    let target_points = |i: usize| target.point(i);
    let max_d2 = cfg.max_distance * cfg.max_distance;
    let mut total = Rigid::identity();
    let mut prev = f64::INFINITY;
    let mut result = IcpResult {
        transform: total,
        iterations: 0,
        mean_distance: f64::NAN,
        inliers: 0,
    };
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for it in 0..cfg.max_iterations {
        a.clear();
        b.clear();
        let mut dist = 0.0f64;
        for p in &sample {
            let q = total.apply(*p);
            if let Some((j, d2)) = target.nearest(q) {
                if d2 <= max_d2 {
                    a.push(q);
                    b.push(target_points(j));
                    dist += (d2 as f64).sqrt();
                }
            }
        }
        let mean = dist / a.len().max(1) as f64;
        result = IcpResult {
            transform: total,
            iterations: it,
            mean_distance: mean,
            inliers: a.len(),
        };
        if (prev - mean).abs() < cfg.tolerance {
            break;
        }
        prev = mean;
        match kabsch(&a, &b) {
            Some(step) => total = step.compose(&total),
            None => break,
        }
        result.transform = total;
        result.iterations = it + 1;
    }
    result
}

/// Mean nearest-neighbour distance from every point of `from` to the cloud in `to`.
pub fn mean_nn_distance(from: &[[f32; 3]], to: &KdTree) -> Option<f64> {
    let mut sum = 0.0f64;
    let mut n = 0usize;
    for p in from {
        if let Some((_, d2)) = to.nearest(*p) {
            sum += (d2 as f64).sqrt();
            n += 1;
        }
    }
    (n > 0).then(|| sum / n as f64)
}

/// Accuracy and completeness of one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReconMetrics {
    pub acc: f64,
    pub comp: f64,
    pub icp: IcpResult,
}

/// Aligns `pred` to `gt` with ICP and measures both directions; `gt_tree` is `gt`'s tree
/// (built once per frame, shared by the methods).
pub fn reconstruct(
    pred: &[[f32; 3]],
    gt: &[[f32; 3]],
    gt_tree: &KdTree,
    cfg: &IcpConfig,
) -> Option<ReconMetrics> {
    if pred.len() < 3 || gt.len() < 3 {
        return None;
    }
    let fit = icp(pred, gt_tree, cfg);
    let aligned: Vec<[f32; 3]> = pred.iter().map(|p| fit.transform.apply(*p)).collect();
    let acc = mean_nn_distance(&aligned, gt_tree)?;
    let comp = mean_nn_distance(gt, &KdTree::new(&aligned))?;
    Some(ReconMetrics {
        acc,
        comp,
        icp: fit,
    })
}
