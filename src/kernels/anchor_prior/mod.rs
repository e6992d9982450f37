//! The dense anchor prior of the depth head in one pass per cell: for every cell of a
//! camera's 1/4-resolution grid, a softmax over the camera's anchors of
//! `−‖cell − anchor‖² / 2σ² + (mask − 1)·bias` (distances in token units) weights the
//! anchors' log depths, and the largest logit gives the "closeness" channel. This is what
//! the exported model computes as `[V, Q, A]` tensors (logits, max, exp, sum, divide, a
//! matmul: ~70 ms a frame in tract for 6 cameras); here it is a few hundred kilobytes of
//! reads and no `Q × A` tensor.
//!
//! Exact up to rounding: a logit more than [`SKIP_BELOW_MAX`] below the cell's maximum has a
//! softmax weight below e⁻⁴⁰ ≈ 4·10⁻¹⁸ of the largest one, so it is not summed (at most A
//! such terms: far below f32 resolution). `exp` is the shared polynomial ([`super::expf`],
//! within 2 ulp), eight anchors at a time.
//!
//! **Candidate lists.** Cells are taken in tiles of [`TILE`]² cells. For each anchor the
//! tile gets its largest possible logit (at the tile's nearest cell centre) and its smallest
//! (at the farthest); the largest of the smallest is a lower bound of every cell's maximum.
//! An anchor whose largest possible logit lies more than `SKIP_BELOW_MAX` (plus a margin for
//! the bounds' rounding) below that bound is below the floor of every cell of the tile and
//! is left out; the anchor that gives a cell its maximum is never left out. So each cell sees
//! the same maximum and sums the same terms as over all anchors, at about a quarter of the
//! work on the network's grid (~65 candidates of 256 for 8 × 8 cells).
//!
//! Summation order is fixed (eight lane sums in candidate order, then the lanes halving), so
//! results are deterministic and the same bits on every dispatch path: the portable body
//! and its AVX2 twin (`avx2.rs`) do the same multiplies and adds (no FMA contraction; the
//! compiler does none), the same `exp` and the same halving reductions.

use super::expf::exp_lanes;

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;

use super::cpu::KernelPath;

/// Logits further than this below the cell's maximum are not exponentiated (see module).
pub(crate) const SKIP_BELOW_MAX: f32 = 40.0;

/// Cells per side of the tiles that share a candidate list (see the module).
const TILE: usize = 8;

/// Logits the candidate bound keeps beyond what exact arithmetic needs, for the rounding of
/// the bounds (a candidate too many is filtered by the cells' own test).
const BOUND_MARGIN: f32 = 1.0;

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

/// Per-anchor precomputation, a tile's candidates and the logit row, reserved for
/// `anchors` anchors.
#[derive(Debug, Clone)]
pub struct PriorScratch {
    u: Vec<f32>,
    v: Vec<f32>,
    bias: Vec<f32>,
    log_depth: Vec<f32>,
    /// Each anchor's largest possible logit over the current tile.
    upper: Vec<f32>,
    /// The tile's candidates: u, v, bias, log depth.
    cu: Vec<f32>,
    cv: Vec<f32>,
    cb: Vec<f32>,
    cd: Vec<f32>,
    logits: Vec<f32>,
}

impl PriorScratch {
    pub fn new(anchors: usize) -> PriorScratch {
        let n = anchors.next_multiple_of(LANES).max(LANES);
        let v = |x: f32| vec![x; n];
        PriorScratch {
            u: v(0.0),
            v: v(0.0),
            bias: v(f32::NEG_INFINITY),
            log_depth: v(0.0),
            upper: v(f32::NEG_INFINITY),
            cu: v(0.0),
            cv: v(0.0),
            cb: v(f32::NEG_INFINITY),
            cd: v(0.0),
            // Two cells' logits, chunk by chunk (the AVX-512 body's pairs).
            logits: vec![f32::NEG_INFINITY; 2 * n],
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
    anchor_prior_on(KernelPath::detect(), g, anchors, mask, scratch, prior, near)
}

/// [`anchor_prior`] on the body of `path` (AVX-512: two cells at once; AVX2; the portable
/// body elsewhere and where the CPU lacks the path): every body gives the same bits.
pub fn anchor_prior_on(
    path: KernelPath,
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
    let path = if path.supported() {
        path
    } else {
        KernelPath::Scalar
    };
    match path {
        #[cfg(target_arch = "x86_64")]
        KernelPath::Avx512 => {
            // SAFETY: the CPU supports AVX-512F and AVX2 (`supported`); the body is safe code.
            unsafe { prior_avx512(g, anchors, mask, scratch, prior, near) };
        }
        #[cfg(target_arch = "x86_64")]
        KernelPath::Avx2 => {
            // SAFETY: the CPU supports AVX2 (`supported`); the body is safe code.
            unsafe { prior_avx2(g, anchors, mask, scratch, prior, near) };
        }
        _ => prior_body(
            g,
            anchors,
            mask,
            scratch,
            prior,
            near,
            cell_prior,
            no_pairs,
            tile_candidates,
        ),
    }
    Ok(())
}

/// The portable and AVX2 bodies take one cell at a time.
#[inline(always)]
fn no_pairs(
    _: [f32; 2],
    _: f32,
    _: &PriorGeometry,
    _: f32,
    _: &Candidates<'_>,
    _: &mut [f32],
) -> Option<[(f32, f32); 2]> {
    None
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2")]
fn prior_avx512(
    g: &PriorGeometry,
    anchors: &[f32],
    mask: &[f32],
    s: &mut PriorScratch,
    prior: &mut [f32],
    near: &mut [f32],
) {
    prior_body(
        g,
        anchors,
        mask,
        s,
        prior,
        near,
        |q, g, gate, c, logits| {
            // SAFETY: this function runs only where the CPU has AVX2 (checked by the
            // caller); the candidate slices hold whole chunks (checked in the kernel).
            unsafe { avx2::cell_prior(q, g, gate, c, logits) }
        },
        |qx, qy, g, gate, c, logits| {
            // SAFETY: AVX-512F and AVX2 present (checked by the caller); lengths checked in
            // the kernel.
            Some(unsafe { avx512::cell_pair(qx, qy, g, gate, c, logits) })
        },
        |s, a, bounds, g| {
            // SAFETY: AVX-512F present (checked by the caller); `a` ≤ the scratch's
            // capacity (checked by `anchor_prior_on`).
            unsafe { avx512::tile_candidates(s, a, bounds, g) }
        },
    )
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
    prior_body(
        g,
        anchors,
        mask,
        s,
        prior,
        near,
        |q, g, gate, c, logits| {
            // SAFETY: this function runs only where the CPU has AVX2 (checked by the
            // caller); the candidate slices hold whole chunks of LANES (checked in the
            // kernel).
            unsafe { avx2::cell_prior(q, g, gate, c, logits) }
        },
        no_pairs,
        tile_candidates,
    )
}

/// A tile's candidates, `LANES`-padded: u, v, logit bias, log depth.
struct Candidates<'a> {
    u: &'a [f32],
    v: &'a [f32],
    bias: &'a [f32],
    log_depth: &'a [f32],
}

#[inline(always)]
fn prior_body(
    g: &PriorGeometry,
    anchors: &[f32],
    mask: &[f32],
    s: &mut PriorScratch,
    prior: &mut [f32],
    near: &mut [f32],
    cell: impl Fn([f32; 2], &PriorGeometry, f32, &Candidates<'_>, &mut [f32]) -> (f32, f32),
    pair: impl Fn(
        [f32; 2],
        f32,
        &PriorGeometry,
        f32,
        &Candidates<'_>,
        &mut [f32],
    ) -> Option<[(f32, f32); 2]>,
    candidates: impl Fn(&mut PriorScratch, usize, [f32; 4], &PriorGeometry) -> usize,
) {
    let a = mask.len();
    let mut gate = f32::NEG_INFINITY;
    for i in 0..a {
        s.u[i] = anchors[3 * i];
        s.v[i] = anchors[3 * i + 1];
        s.bias[i] = (mask[i] - 1.0) * g.mask_bias;
        // Clamped above at f32::MAX too (a NaN depth becomes depth_min), so that the log is
        // finite and a lane that is not summed adds exactly 0·log depth = 0 (an infinite
        // depth would make the prior NaN).
        s.log_depth[i] = anchors[3 * i + 2].max(g.depth_min).min(f32::MAX).ln() - g.log_d0;
        gate = gate.max(mask[i]);
    }
    let centre = |i: usize, n: usize| (i as f32 + 0.5) / n as f32;
    for ty in (0..g.rows).step_by(TILE) {
        let rows = ty..(ty + TILE).min(g.rows);
        let (y0, y1) = (centre(rows.start, g.rows), centre(rows.end - 1, g.rows));
        for tx in (0..g.cols).step_by(TILE) {
            let cols = tx..(tx + TILE).min(g.cols);
            let (x0, x1) = (centre(cols.start, g.cols), centre(cols.end - 1, g.cols));
            let m = candidates(s, a, [x0, x1, y0, y1], g);
            // Padding lanes: logit −inf, never the max, never summed.
            let n = m.next_multiple_of(LANES);
            for i in m..n {
                s.cu[i] = 0.0;
                s.cv[i] = 0.0;
                s.cb[i] = f32::NEG_INFINITY;
                s.cd[i] = 0.0;
            }
            let c = Candidates {
                u: &s.cu[..n],
                v: &s.cv[..n],
                bias: &s.cb[..n],
                log_depth: &s.cd[..n],
            };
            for row in rows.clone() {
                let qy = centre(row, g.rows);
                let mut col = cols.start;
                while col < cols.end {
                    let at = row * g.cols + col;
                    if col + 1 < cols.end {
                        let qx = [centre(col, g.cols), centre(col + 1, g.cols)];
                        if let Some(two) = pair(qx, qy, g, gate, &c, &mut s.logits[..2 * n]) {
                            (prior[at], near[at]) = two[0];
                            (prior[at + 1], near[at + 1]) = two[1];
                            col += 2;
                            continue;
                        }
                    }
                    (prior[at], near[at]) =
                        cell([centre(col, g.cols), qy], g, gate, &c, &mut s.logits[..n]);
                    col += 1;
                }
            }
        }
    }
}

/// The candidates of the tile whose cell centres span `[x0, x1] × [y0, y1]` (see the
/// module), gathered into `cu`, `cv`, `cb`, `cd` in anchor order; returns their count.
/// Every anchor's logit at the tile's nearest and farthest cell centre, bounded by the box
/// of the centres. The portable loop; the AVX-512 one (`avx512::tile_candidates`) finds
/// the same candidates (the bounds are element-wise and the maximum exact).
fn tile_candidates(
    s: &mut PriorScratch,
    a: usize,
    [x0, x1, y0, y1]: [f32; 4],
    g: &PriorGeometry,
) -> usize {
    let k = g.neg_inv_two_sigma2;
    let (cx, cy) = (g.token_cols, g.token_rows);
    let mut lowest_max = f32::NEG_INFINITY;
    for i in 0..a {
        let (u, v) = (s.u[i], s.v[i]);
        let far_x = (u - x0).abs().max((u - x1).abs()) * cx;
        let far_y = (v - y0).abs().max((v - y1).abs()) * cy;
        lowest_max = lowest_max.max((far_x * far_x + far_y * far_y) * k + s.bias[i]);
        let near_x = (x0 - u).max(u - x1).max(0.0) * cx;
        let near_y = (y0 - v).max(v - y1).max(0.0) * cy;
        s.upper[i] = (near_x * near_x + near_y * near_y) * k + s.bias[i];
    }
    let cut = lowest_max - SKIP_BELOW_MAX - BOUND_MARGIN;
    // Gathered in anchor order without a branch: every slot is written, the count
    // advances for a candidate only.
    let mut m = 0;
    for i in 0..a {
        s.cu[m] = s.u[i];
        s.cv[m] = s.v[i];
        s.cb[m] = s.bias[i];
        s.cd[m] = s.log_depth[i];
        m += (s.upper[i] > cut) as usize;
    }
    m
}

/// One cell over its tile's candidates: (prior, closeness). The portable body; `avx2.rs`
/// computes the same bits with vector instructions.
fn cell_prior(
    [qx, qy]: [f32; 2],
    g: &PriorGeometry,
    gate: f32,
    c: &Candidates<'_>,
    logits: &mut [f32],
) -> (f32, f32) {
    // Fixed-size chunks, so that the compiler can map each to one vector register.
    let (u, _) = c.u.as_chunks::<LANES>();
    let (v, _) = c.v.as_chunks::<LANES>();
    let (bias, _) = c.bias.as_chunks::<LANES>();
    let (log_depth, _) = c.log_depth.as_chunks::<LANES>();
    let (logits, _) = logits.as_chunks_mut::<LANES>();
    // Pass 1: logits and their maximum, LANES at a time. The same expression order as the
    // exported graph: ((qx − u)·C)² + ((qy − v)·R)², × −1/2σ², + bias.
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
    let max = halving_max(lane_max);
    let near = (0.1 * max).exp();
    if gate == 0.0 {
        // No valid anchor: the prior is gated to 0 whatever the weights.
        return (0.0, near);
    }
    // Pass 2: the softmax-weighted log depth. Every lane through the polynomial, the ones
    // below the floor (and the padding) as −inf, whose exp is exactly +0: branch-free, so
    // it stays in vector registers; log depths are finite, so such a lane adds exactly +0
    // to both sums.
    let floor = max - SKIP_BELOW_MAX;
    let (mut sum, mut weighted) = ([0f32; LANES], [0f32; LANES]);
    for (l, d) in logits.iter().zip(log_depth) {
        let mut x = [0f32; LANES];
        for k in 0..LANES {
            x[k] = if l[k] > floor {
                l[k] - max
            } else {
                f32::NEG_INFINITY
            };
        }
        let e = exp_lanes(x);
        for k in 0..LANES {
            sum[k] += e[k];
            weighted[k] += e[k] * d[k];
        }
    }
    let (sum, weighted) = (halving_sum(sum), halving_sum(weighted));
    // sum ≥ 1 (the maximum's own term), so the quotient is finite.
    (weighted / sum * gate, near)
}

/// The lanes' maximum, halving as [`halving_sum`] does (the maximum of non-NaN lanes is the
/// same in any order; NaN never enters the lanes).
#[inline(always)]
fn halving_max(mut x: [f32; LANES]) -> f32 {
    let mut half = LANES / 2;
    while half > 0 {
        for k in 0..half {
            x[k] = if x[k + half] > x[k] {
                x[k + half]
            } else {
                x[k]
            };
        }
        half /= 2;
    }
    x[0]
}

/// The lanes' sum in a fixed order, halving the vector each step: the order of the AVX2
/// body's horizontal add, so that both bodies give the same bits.
#[inline(always)]
fn halving_sum(mut x: [f32; LANES]) -> f32 {
    let mut half = LANES / 2;
    while half > 0 {
        for k in 0..half {
            x[k] += x[k + half];
        }
        half /= 2;
    }
    x[0]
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

    /// The network's grid (72 × 40 cells, 18 × 10 tokens, 256 anchors), where the tiles'
    /// candidate lists leave most anchors out: still the full softmax, with anchors spread
    /// out, clustered in one corner (tiles far from every anchor), partly masked, with NaN
    /// and infinite entries; and every dispatch path gives the portable body's bits.
    #[test]
    fn candidate_lists_keep_every_term_that_counts() {
        let g = PriorGeometry {
            cols: 72,
            rows: 40,
            token_cols: 18.0,
            token_rows: 10.0,
            ..geometry()
        };
        let mut seed = 11u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 40) as f32 / (1u64 << 24) as f32
        };
        for case in 0..4 {
            let a = 256;
            let mut anchors: Vec<f32> = (0..a)
                .flat_map(|_| {
                    let spread = if case == 1 { 0.15 } else { 1.0 };
                    [spread * rnd(), spread * rnd(), 0.05 + 80.0 * rnd()]
                })
                .collect();
            let mask: Vec<f32> = (0..a)
                .map(|_| (case < 2 || rnd() < 0.6) as u8 as f32)
                .collect();
            if case == 3 {
                anchors[0] = f32::NAN;
                anchors[4] = f32::NAN;
                anchors[8] = f32::INFINITY;
            }
            let mut s = PriorScratch::new(a);
            let q = g.cells();
            let (mut p, mut n) = (vec![9.0; q], vec![9.0; q]);
            anchor_prior(&g, &anchors, &mask, &mut s, &mut p, &mut n).unwrap();
            let (mut p0, mut n0) = (vec![7.0; q], vec![7.0; q]);
            prior_body(
                &g,
                &anchors,
                &mask,
                &mut s,
                &mut p0,
                &mut n0,
                cell_prior,
                no_pairs,
                tile_candidates,
            );
            assert_eq!((&p, &n), (&p0, &n0), "case {case}: paths differ");
            let (rp, rn) = reference(&g, &anchors, &mask);
            for c in 0..q {
                if case == 3 && !rp[c].is_finite() {
                    // The infinite depth: the reference's prior is infinite or NaN where
                    // that anchor weighs; nexo's stays finite (its log depth is clamped).
                    assert!(p[c].is_finite(), "case {case} cell {c}");
                    continue;
                }
                // The logits are rounded to f32 (as in the exported graph), a few roundings of
                // ~6e-8 of their size each; far from every anchor (|max logit| from tens to
                // hundreds) that moves the weights, and the prior with them, by 1e-5 and
                // more. The same without the candidate lists (tried).
                let max_logit = 10.0 * rn[c].ln();
                let tol = 1e-5_f64.max(1e-6 * max_logit.abs()) * rp[c].abs().max(1.0);
                assert!(
                    (p[c] as f64 - rp[c]).abs() <= tol,
                    "case {case} cell {c}: {} vs {} (max logit {max_logit})",
                    p[c],
                    rp[c]
                );
                // Closeness far from every anchor is exp of a large negative logit, whose
                // f32 rounding (~1e-7 of it) exp turns into a relative error: compared as logs.
                if rn[c] > 1e-30 {
                    let (ln, lr) = ((n[c] as f64).ln(), rn[c].ln());
                    assert!(
                        (ln - lr).abs() <= 1e-6 * lr.abs() + 1e-5,
                        "case {case} cell {c}: closeness {} vs {}",
                        n[c],
                        rn[c]
                    );
                }
            }
        }
    }

    /// Every body this CPU runs (AVX-512 two cells at a time, AVX2, the baseline build)
    /// gives the portable body's bits (no FMA contraction; the max is order-independent),
    /// as the module promises — the candidate lists (the AVX-512 bounds and compressing
    /// stores) and the cells alike: with masked anchors, with none valid (the gate), with a
    /// NaN coordinate, with a tile row of an odd number of cells.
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
        let cells = g.cells();
        // And a NaN coordinate of a valid anchor: the paths must agree on its candidacy.
        let mut with_nan = anchors.clone();
        with_nan[3 * 4] = f32::NAN;
        with_nan[3 * 20 + 1] = f32::NAN;
        for (anchors, masked) in [
            (
                &anchors,
                (|i: usize| !i.is_multiple_of(3)) as fn(usize) -> bool,
            ),
            (&anchors, |_| false),
            (&anchors, |i: usize| i == 7),
            (&with_nan, |i: usize| !i.is_multiple_of(3)),
        ] {
            let anchors = anchors.as_slice();
            let mask: Vec<f32> = (0..50).map(|i| masked(i) as u8 as f32).collect();
            let mut s = PriorScratch::new(50);
            let (mut p0, mut n0) = (vec![0.0; cells], vec![0.0; cells]);
            prior_body(
                &g,
                anchors,
                &mask,
                &mut s,
                &mut p0,
                &mut n0,
                cell_prior,
                no_pairs,
                tile_candidates,
            );
            for path in KernelPath::all() {
                let (mut p1, mut n1) = (vec![7.0; cells], vec![7.0; cells]);
                anchor_prior_on(path, &g, anchors, &mask, &mut s, &mut p1, &mut n1).unwrap();
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!((bits(&p0), bits(&n0)), (bits(&p1), bits(&n1)), "{path:?}");
            }
        }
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
