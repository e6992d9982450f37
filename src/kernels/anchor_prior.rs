//! The dense anchor prior of the depth head in one pass per cell: for every cell of a
//! camera's 1/4-resolution grid, a softmax over the camera's anchors of
//! `−‖cell − anchor‖² / 2σ² + (mask − 1)·bias` (distances in token units) weights the
//! anchors' log depths, and the largest logit gives the "closeness" channel. This is what
//! the exported model computes as `[V, Q, A]` tensors (logits, max, exp, sum, divide, a
//! matmul: ~70 ms a frame in tract for 6 cameras); here it is a few hundred kilobytes of
//! reads and no `Q × A` tensor.
//!
//! Exact up to rounding: a logit more than [`SKIP_BELOW_MAX`] below the cell's maximum has a
//! softmax weight below e⁻⁴⁰ ≈ 4·10⁻¹⁸ of the largest one, so its `exp` is not evaluated
//! (at most A such terms: far below f32 resolution). Summation order is fixed (anchor
//! order), so results are deterministic and identical on every dispatch path (no FMA
//! contraction is done by the compiler; the max reduction is order-independent).

/// Logits further than this below the cell's maximum are not exponentiated (see module).
pub(crate) const SKIP_BELOW_MAX: f32 = 40.0;

/// Widest reduction the logit pass is written for (the compiler maps it to AVX2 lanes).
const LANES: usize = 8;

/// Shape and constants of one prior (see `python/nexo_model/model.py`, `AnchorPrior`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PriorGeometry {
    /// The 1/4-resolution grid: cells per row and rows.
    pub cols: usize,
    pub rows: usize,
    /// Token grid size: normalized coordinates × these = token units.
    pub token_cols: f32,
    pub token_rows: f32,
    /// `−1 / 2σ²` (σ in tokens).
    pub neg_inv_two_sigma2: f32,
    /// Logit penalty of an invalid anchor (mask 0): `(mask − 1) · mask_bias`.
    pub mask_bias: f32,
    /// Depths are clamped below at this before the log (metres).
    pub depth_min: f32,
    /// Subtracted from the log depth (log of the reference depth).
    pub log_d0: f32,
}

impl PriorGeometry {
    /// Cells per camera.
    pub fn cells(&self) -> usize {
        self.cols * self.rows
    }
}

/// Per-anchor precomputation and the logit row, reserved for `anchors` anchors.
#[derive(Debug, Clone)]
pub struct PriorScratch {
    u: Vec<f32>,
    v: Vec<f32>,
    bias: Vec<f32>,
    log_depth: Vec<f32>,
    logits: Vec<f32>,
}

impl PriorScratch {
    pub fn new(anchors: usize) -> PriorScratch {
        let n = anchors.next_multiple_of(LANES).max(LANES);
        PriorScratch {
            u: vec![0.0; n],
            v: vec![0.0; n],
            bias: vec![f32::NEG_INFINITY; n],
            log_depth: vec![0.0; n],
            logits: vec![f32::NEG_INFINITY; n],
        }
    }

    /// Anchors this scratch holds.
    pub fn capacity(&self) -> usize {
        self.u.len()
    }
}

/// Why the kernel refused its arguments.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PriorError {
    #[error("{what} has {got} values, expected {want}")]
    Length {
        what: &'static str,
        got: usize,
        want: usize,
    },
    #[error("{0} anchors do not fit a scratch of {1}")]
    Scratch(usize, usize),
    #[error("no anchors")]
    Empty,
}

fn check(what: &'static str, got: usize, want: usize) -> Result<(), PriorError> {
    if got == want {
        Ok(())
    } else {
        Err(PriorError::Length { what, got, want })
    }
}

/// One camera: `anchors` is `[A, 3]` (u/W, v/H, depth), `mask` `[A]`; writes `prior[cell]`
/// (gated log-depth prior) and `near[cell]` (`exp(0.1 · max logit)`), cells row-major.
pub fn anchor_prior(
    g: &PriorGeometry,
    anchors: &[f32],
    mask: &[f32],
    scratch: &mut PriorScratch,
    prior: &mut [f32],
    near: &mut [f32],
) -> Result<(), PriorError> {
    let a = mask.len();
    if a == 0 {
        return Err(PriorError::Empty);
    }
    check("anchors", anchors.len(), 3 * a)?;
    check("prior", prior.len(), g.cells())?;
    check("near", near.len(), g.cells())?;
    if a > scratch.capacity() {
        return Err(PriorError::Scratch(a, scratch.capacity()));
    }
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2 (checked just above); the body is safe code.
        unsafe { prior_avx2(g, anchors, mask, scratch, prior, near) };
        return Ok(());
    }
    prior_body(g, anchors, mask, scratch, prior, near);
    Ok(())
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn prior_avx2(
    g: &PriorGeometry,
    anchors: &[f32],
    mask: &[f32],
    s: &mut PriorScratch,
    prior: &mut [f32],
    near: &mut [f32],
) {
    prior_body(g, anchors, mask, s, prior, near)
}

#[inline(always)]
fn prior_body(
    g: &PriorGeometry,
    anchors: &[f32],
    mask: &[f32],
    s: &mut PriorScratch,
    prior: &mut [f32],
    near: &mut [f32],
) {
    let a = mask.len();
    let mut gate = f32::NEG_INFINITY;
    for i in 0..a {
        s.u[i] = anchors[3 * i];
        s.v[i] = anchors[3 * i + 1];
        s.bias[i] = (mask[i] - 1.0) * g.mask_bias;
        s.log_depth[i] = anchors[3 * i + 2].max(g.depth_min).ln() - g.log_d0;
        gate = gate.max(mask[i]);
    }
    // Padding lanes: logit −inf, never the max, never summed.
    let n = a.next_multiple_of(LANES);
    for i in a..n {
        s.u[i] = 0.0;
        s.v[i] = 0.0;
        s.bias[i] = f32::NEG_INFINITY;
    }
    // Fixed-size chunks, so that the compiler maps each to one vector register.
    let (u, _) = s.u[..n].as_chunks::<LANES>();
    let (v, _) = s.v[..n].as_chunks::<LANES>();
    let (bias, _) = s.bias[..n].as_chunks::<LANES>();
    let (log_depth, _) = s.log_depth[..n].as_chunks::<LANES>();
    let (logits, _) = s.logits[..n].as_chunks_mut::<LANES>();
    for row in 0..g.rows {
        let qy = (row as f32 + 0.5) / g.rows as f32;
        for col in 0..g.cols {
            let qx = (col as f32 + 0.5) / g.cols as f32;
            // Pass 1: logits and their maximum, LANES at a time. The same expression
            // order as the exported graph: ((qx − u)·C)² + ((qy − v)·R)², × −1/2σ², + bias.
            let mut lane_max = [f32::NEG_INFINITY; LANES];
            for (((l, u), v), b) in logits.iter_mut().zip(u).zip(v).zip(bias) {
                // Computed in a local array (no aliasing with the inputs), then stored.
                let mut x = [0f32; LANES];
                for k in 0..LANES {
                    let du = (qx - u[k]) * g.token_cols;
                    let dv = (qy - v[k]) * g.token_rows;
                    x[k] = (du * du + dv * dv) * g.neg_inv_two_sigma2 + b[k];
                }
                for k in 0..LANES {
                    lane_max[k] = if x[k] > lane_max[k] {
                        x[k]
                    } else {
                        lane_max[k]
                    };
                }
                *l = x;
            }
            let max = lane_max.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x));
            let cell = row * g.cols + col;
            near[cell] = (0.1 * max).exp();
            if gate == 0.0 {
                // No valid anchor: the prior is gated to 0 whatever the weights (all
                // logits are then within a few units of each other, so pass 2 would
                // exponentiate every anchor for nothing).
                prior[cell] = 0.0;
                continue;
            }
            // Pass 2: the softmax-weighted log depth over the anchors near the maximum; a
            // chunk with none of them is skipped after one vector compare. Padding lanes
            // are −inf and never pass.
            let floor = max - SKIP_BELOW_MAX;
            let (mut sum, mut weighted) = (0.0f32, 0.0f32);
            for (l, d) in logits.iter().zip(log_depth) {
                if !l.iter().fold(false, |any, &x| any | (x > floor)) {
                    continue;
                }
                for k in 0..LANES {
                    if l[k] > floor {
                        let e = (l[k] - max).exp();
                        sum += e;
                        weighted += e * d[k];
                    }
                }
            }
            // sum ≥ 1 (the maximum's own term), so the quotient is finite.
            prior[cell] = weighted / sum * gate;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geometry() -> PriorGeometry {
        PriorGeometry {
            cols: 9,
            rows: 5,
            token_cols: 4.0,
            token_rows: 2.0,
            neg_inv_two_sigma2: -0.5 / 0.09,
            mask_bias: 1e4,
            depth_min: 0.1,
            log_d0: 10f32.ln(),
        }
    }

    /// Straightforward f64 softmax over every anchor.
    fn reference(g: &PriorGeometry, anchors: &[f32], mask: &[f32]) -> (Vec<f64>, Vec<f64>) {
        let a = mask.len();
        let gate = mask.iter().fold(f64::NEG_INFINITY, |m, &x| m.max(x as f64));
        let (mut p, mut n) = (vec![], vec![]);
        for row in 0..g.rows {
            for col in 0..g.cols {
                let qx = (col as f64 + 0.5) / g.cols as f64;
                let qy = (row as f64 + 0.5) / g.rows as f64;
                let l: Vec<f64> = (0..a)
                    .map(|i| {
                        let du = (qx - anchors[3 * i] as f64) * g.token_cols as f64;
                        let dv = (qy - anchors[3 * i + 1] as f64) * g.token_rows as f64;
                        (du * du + dv * dv) * g.neg_inv_two_sigma2 as f64
                            + (mask[i] as f64 - 1.0) * g.mask_bias as f64
                    })
                    .collect();
                let m = l.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let w: Vec<f64> = l.iter().map(|x| (x - m).exp()).collect();
                let s: f64 = w.iter().sum();
                let ld = (0..a)
                    .map(|i| (anchors[3 * i + 2].max(g.depth_min) as f64).ln() - g.log_d0 as f64);
                p.push(w.iter().zip(ld).map(|(w, d)| w * d).sum::<f64>() / s * gate);
                n.push((0.1 * m).exp());
            }
        }
        (p, n)
    }

    #[test]
    fn matches_a_full_softmax_including_masked_and_tiny_sets() {
        let g = geometry();
        let mut seed = 7u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 40) as f32 / (1u64 << 24) as f32
        };
        for (a, valid) in [(1, 1.0), (5, 0.7), (37, 0.5), (64, 0.0), (64, 1.0)] {
            let anchors: Vec<f32> = (0..a)
                .flat_map(|_| [rnd(), rnd(), 0.05 + 80.0 * rnd()])
                .collect();
            let mask: Vec<f32> = (0..a).map(|_| (rnd() < valid) as u8 as f32).collect();
            let mut s = PriorScratch::new(64);
            let (mut p, mut n) = (vec![9.0; 45], vec![9.0; 45]);
            anchor_prior(&g, &anchors, &mask, &mut s, &mut p, &mut n).unwrap();
            let (rp, rn) = reference(&g, &anchors, &mask);
            for c in 0..45 {
                assert!(
                    (p[c] as f64 - rp[c]).abs() <= 1e-5 * rp[c].abs().max(1.0),
                    "{a} {c}"
                );
                assert!(
                    (n[c] as f64 - rn[c]).abs() <= 1e-5 * rn[c].abs().max(1e-30),
                    "{a} {c}"
                );
                assert!(p[c].is_finite() && n[c].is_finite());
            }
            if valid == 0.0 {
                assert!(p.iter().all(|&x| x == 0.0) && n.iter().all(|&x| x == 0.0));
            }
        }
    }

    /// The AVX2 build of the body and the baseline one give the same bits (no FMA
    /// contraction; the max is order-independent), as the module promises.
    #[test]
    fn dispatch_paths_agree_bitwise() {
        let g = geometry();
        let anchors: Vec<f32> = (0..50)
            .flat_map(|i| {
                [
                    (i as f32 * 0.37) % 1.0,
                    (i as f32 * 0.61) % 1.0,
                    1.0 + i as f32,
                ]
            })
            .collect();
        let mask: Vec<f32> = (0..50).map(|i| (i % 3 != 0) as u8 as f32).collect();
        let (mut s, mut p0, mut n0) = (PriorScratch::new(50), vec![0.0; 45], vec![0.0; 45]);
        prior_body(&g, &anchors, &mask, &mut s, &mut p0, &mut n0);
        let (mut p1, mut n1) = (vec![0.0; 45], vec![0.0; 45]);
        anchor_prior(&g, &anchors, &mask, &mut s, &mut p1, &mut n1).unwrap();
        assert_eq!((p0, n0), (p1, n1));
    }

    #[test]
    fn refuses_wrong_lengths_without_writing() {
        let g = geometry();
        let mut s = PriorScratch::new(4);
        let (mut p, mut n) = (vec![7.0; 45], vec![7.0; 45]);
        let e = anchor_prior(&g, &[0.0; 5], &[1.0; 2], &mut s, &mut p, &mut n).unwrap_err();
        assert!(matches!(
            e,
            PriorError::Length {
                what: "anchors",
                ..
            }
        ));
        let e = anchor_prior(&g, &[0.0; 27], &[1.0; 9], &mut s, &mut p, &mut n).unwrap_err();
        assert_eq!(e, PriorError::Scratch(9, 8));
        let e = anchor_prior(&g, &[], &[], &mut s, &mut p, &mut n).unwrap_err();
        assert_eq!(e, PriorError::Empty);
        assert!(p.iter().chain(&n).all(|&x| x == 7.0));
    }
}
