//! The cell body of the anchor prior on AVX-512, two cells of a row at once: lanes 0–7 hold
//! the first cell's eight lane sums, lanes 8–15 the second's, over the same candidates
//! (loaded once, duplicated into both halves). Each half does what the AVX2 body does for
//! its cell — the same multiplies and adds (no fused multiply-add), the same `exp`
//! polynomial, the same halving reductions of its eight lanes — so every cell gets the
//! bits of the AVX2 and the portable bodies. Twice the lanes per instruction: the
//! polynomial, the prior's cost, runs on 16.

use std::arch::x86_64::*;

use super::{Candidates, PriorGeometry, LANES, SKIP_BELOW_MAX};
use crate::kernels::expf::{
    EXP_HI, EXP_LO, LN2_HI, LN2_LO, LOG2E, P0, P1, P2, P3, P4, P5, SHIFTER,
};

/// The high half's lanes.
const HIGH: __mmask16 = 0xff00;

/// `avx2::exp8` on sixteen lanes, operation for operation.
#[inline]
#[target_feature(enable = "avx512f")]
fn exp16(x: __m512) -> __m512 {
    let keep = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(x, _mm512_set1_ps(EXP_LO));
    let x = _mm512_maskz_mov_ps(keep, _mm512_min_ps(x, _mm512_set1_ps(EXP_HI)));
    let fx = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
        _mm512_mul_ps(x, _mm512_set1_ps(LOG2E)),
    );
    let r = _mm512_sub_ps(x, _mm512_mul_ps(fx, _mm512_set1_ps(LN2_HI)));
    let r = _mm512_sub_ps(r, _mm512_mul_ps(fx, _mm512_set1_ps(LN2_LO)));
    let r2 = _mm512_mul_ps(r, r);
    let mut y = _mm512_set1_ps(P0);
    for p in [P1, P2, P3, P4, P5] {
        y = _mm512_add_ps(_mm512_mul_ps(y, r), _mm512_set1_ps(p));
    }
    y = _mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(y, r2), r), _mm512_set1_ps(1.0));
    let n = _mm512_sub_epi32(
        _mm512_castps_si512(_mm512_add_ps(fx, _mm512_set1_ps(SHIFTER))),
        _mm512_set1_epi32(SHIFTER.to_bits() as i32),
    );
    let scale = _mm512_slli_epi32::<23>(_mm512_add_epi32(n, _mm512_set1_epi32(127)));
    _mm512_maskz_mov_ps(keep, _mm512_mul_ps(y, _mm512_castsi512_ps(scale)))
}

/// Eight floats in both halves.
///
/// # Safety
/// `p` points at eight readable floats.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn both_halves(p: *const f32) -> __m512 {
    // SAFETY: the caller's contract.
    let z = _mm512_castps256_ps512(unsafe { _mm256_loadu_ps(p) });
    _mm512_shuffle_f32x4::<0b01_00_01_00>(z, z)
}

/// The low and the high eight lanes.
#[inline]
#[target_feature(enable = "avx512f")]
fn halves(v: __m512) -> [__m256; 2] {
    [
        _mm512_castps512_ps256(v),
        _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(v))),
    ]
}

/// `a` in the low half, `b` in the high one.
#[inline]
#[target_feature(enable = "avx512f")]
fn pair(a: f32, b: f32) -> __m512 {
    _mm512_mask_blend_ps(HIGH, _mm512_set1_ps(a), _mm512_set1_ps(b))
}

/// The cells at (`qx[0]`, `qy`) and (`qx[1]`, `qy`): what `avx2::cell_prior` gives each.
///
/// # Safety
/// The CPU must support AVX-512F and AVX2. (Slice lengths are checked: every candidate
/// slice holds the same whole number of chunks and `logits` twice that, or the function
/// returns NaN.)
#[target_feature(enable = "avx512f,avx2")]
pub(super) unsafe fn cell_pair(
    qx: [f32; 2],
    qy: f32,
    g: &PriorGeometry,
    gate: f32,
    c: &Candidates<'_>,
    logits: &mut [f32],
) -> [(f32, f32); 2] {
    let n = c.u.len();
    if !n.is_multiple_of(LANES)
        || [c.v.len(), c.bias.len(), c.log_depth.len()]
            .iter()
            .any(|&l| l != n)
        || logits.len() < 2 * n
    {
        return [(f32::NAN, f32::NAN); 2];
    }
    let (qxv, qyv) = (pair(qx[0], qx[1]), _mm512_set1_ps(qy));
    let (tc, tr) = (_mm512_set1_ps(g.token_cols), _mm512_set1_ps(g.token_rows));
    let k = _mm512_set1_ps(g.neg_inv_two_sigma2);
    let mut lane_max = _mm512_set1_ps(f32::NEG_INFINITY);
    for i in (0..n).step_by(LANES) {
        // SAFETY: i + LANES ≤ n, the length of every candidate slice; logits holds 2n, and
        // chunk i takes its 16 floats from 2i.
        unsafe {
            let du = _mm512_mul_ps(_mm512_sub_ps(qxv, both_halves(c.u.as_ptr().add(i))), tc);
            let dv = _mm512_mul_ps(_mm512_sub_ps(qyv, both_halves(c.v.as_ptr().add(i))), tr);
            let d2 = _mm512_add_ps(_mm512_mul_ps(du, du), _mm512_mul_ps(dv, dv));
            let x = _mm512_add_ps(_mm512_mul_ps(d2, k), both_halves(c.bias.as_ptr().add(i)));
            // `x > max ? x : max`, the AVX2 body's select.
            let gt = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(x, lane_max);
            lane_max = _mm512_mask_blend_ps(gt, lane_max, x);
            _mm512_storeu_ps(logits.as_mut_ptr().add(2 * i), x);
        }
    }
    // (The closures inherit this function's features: the AVX2 reductions are safe calls.)
    let max = halves(lane_max).map(|h| super::avx2::hmax(h));
    let near = max.map(|m| (0.1 * m).exp());
    if gate == 0.0 {
        return [(0.0, near[0]), (0.0, near[1])];
    }
    let floor = pair(max[0] - SKIP_BELOW_MAX, max[1] - SKIP_BELOW_MAX);
    let (maxv, minus_inf) = (pair(max[0], max[1]), _mm512_set1_ps(f32::NEG_INFINITY));
    let (mut sum, mut weighted) = (_mm512_setzero_ps(), _mm512_setzero_ps());
    for i in (0..n).step_by(LANES) {
        // SAFETY: as above.
        unsafe {
            let l = _mm512_loadu_ps(logits.as_ptr().add(2 * i));
            let above = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(l, floor);
            let x = _mm512_mask_blend_ps(above, minus_inf, _mm512_sub_ps(l, maxv));
            let e = exp16(x);
            sum = _mm512_add_ps(sum, e);
            weighted = _mm512_add_ps(
                weighted,
                _mm512_mul_ps(e, both_halves(c.log_depth.as_ptr().add(i))),
            );
        }
    }
    let (s, w) = (halves(sum), halves(weighted));
    let hsum = |v| crate::kernels::attention::avx2::hsum(v);
    [0, 1].map(|h| (hsum(w[h]) / hsum(s[h]) * gate, near[h]))
}

/// `tile_candidates` (the portable loop in the parent module) 16 anchors at a time: the
/// same element-wise bounds, the exact maximum, and the candidates written by compressing
/// stores in anchor order. Rust's `f32::max` ignores a NaN operand; `vmaxps` returns its
/// second operand when either is NaN, so each maximum below puts the operand that may be
/// NaN first (a NaN anchor coordinate makes both operands NaN where it could matter).
///
/// # Safety
/// The CPU must support AVX-512F; `a` ≤ the scratch's capacity.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn tile_candidates(
    s: &mut super::PriorScratch,
    a: usize,
    [x0, x1, y0, y1]: [f32; 4],
    g: &PriorGeometry,
) -> usize {
    let k = _mm512_set1_ps(g.neg_inv_two_sigma2);
    let (cx, cy) = (_mm512_set1_ps(g.token_cols), _mm512_set1_ps(g.token_rows));
    let (x0v, x1v, y0v, y1v) = (
        _mm512_set1_ps(x0),
        _mm512_set1_ps(x1),
        _mm512_set1_ps(y0),
        _mm512_set1_ps(y1),
    );
    let zero = _mm512_setzero_ps();
    let lanes = |i: usize| -> __mmask16 {
        let left = a - i;
        if left >= 16 {
            0xffff
        } else {
            (1u16 << left) - 1
        }
    };
    let mut lowest = _mm512_set1_ps(f32::NEG_INFINITY);
    // SAFETY: every load and store is masked to anchors i < a ≤ the capacity of the
    // scratch's vectors (all of that length).
    unsafe {
        for i in (0..a).step_by(16) {
            let m = lanes(i);
            let u = _mm512_maskz_loadu_ps(m, s.u.as_ptr().add(i));
            let v = _mm512_maskz_loadu_ps(m, s.v.as_ptr().add(i));
            let b = _mm512_maskz_loadu_ps(m, s.bias.as_ptr().add(i));
            let far_x = _mm512_mul_ps(
                _mm512_max_ps(
                    _mm512_abs_ps(_mm512_sub_ps(u, x1v)),
                    _mm512_abs_ps(_mm512_sub_ps(u, x0v)),
                ),
                cx,
            );
            let far_y = _mm512_mul_ps(
                _mm512_max_ps(
                    _mm512_abs_ps(_mm512_sub_ps(v, y1v)),
                    _mm512_abs_ps(_mm512_sub_ps(v, y0v)),
                ),
                cy,
            );
            let low = _mm512_add_ps(
                _mm512_mul_ps(
                    _mm512_add_ps(_mm512_mul_ps(far_x, far_x), _mm512_mul_ps(far_y, far_y)),
                    k,
                ),
                b,
            );
            // Lanes past a keep the running maximum.
            lowest = _mm512_mask_max_ps(lowest, m, low, lowest);
            let near_x = _mm512_mul_ps(
                _mm512_max_ps(
                    _mm512_max_ps(_mm512_sub_ps(u, x1v), _mm512_sub_ps(x0v, u)),
                    zero,
                ),
                cx,
            );
            let near_y = _mm512_mul_ps(
                _mm512_max_ps(
                    _mm512_max_ps(_mm512_sub_ps(v, y1v), _mm512_sub_ps(y0v, v)),
                    zero,
                ),
                cy,
            );
            let up = _mm512_add_ps(
                _mm512_mul_ps(
                    _mm512_add_ps(_mm512_mul_ps(near_x, near_x), _mm512_mul_ps(near_y, near_y)),
                    k,
                ),
                b,
            );
            _mm512_mask_storeu_ps(s.upper.as_mut_ptr().add(i), m, up);
        }
        let cut =
            _mm512_set1_ps(_mm512_reduce_max_ps(lowest) - SKIP_BELOW_MAX - super::BOUND_MARGIN);
        let mut n = 0usize;
        for i in (0..a).step_by(16) {
            let m = lanes(i);
            let up = _mm512_maskz_loadu_ps(m, s.upper.as_ptr().add(i));
            let keep = _mm512_mask_cmp_ps_mask::<_CMP_GT_OQ>(m, up, cut);
            for (src, dst) in [
                (s.u.as_ptr(), s.cu.as_mut_ptr()),
                (s.v.as_ptr(), s.cv.as_mut_ptr()),
                (s.bias.as_ptr(), s.cb.as_mut_ptr()),
                (s.log_depth.as_ptr(), s.cd.as_mut_ptr()),
            ] {
                let x = _mm512_maskz_loadu_ps(m, src.add(i));
                _mm512_mask_compressstoreu_ps(dst.add(n) as *mut _, keep, x);
            }
            n += keep.count_ones() as usize;
        }
        n
    }
}
