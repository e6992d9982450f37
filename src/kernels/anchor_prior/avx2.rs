//! The cell body of the anchor prior with AVX2 instructions: the same operations in the same
//! order as the portable `cell_prior` (multiplies and adds, no fused multiply-add; the same
//! `exp` polynomial; the same halving reductions), so both give the same bits. Written out
//! because the compiler vectorizes the portable body only in some builds of it.

use std::arch::x86_64::*;

use super::{Candidates, PriorGeometry, LANES, SKIP_BELOW_MAX};
// The attention's horizontal sum adds the lanes in `halving_sum`'s order.
use crate::kernels::attention::avx2::hsum;
use crate::kernels::expf::{
    EXP_HI, EXP_LO, LN2_HI, LN2_LO, LOG2E, P0, P1, P2, P3, P4, P5, SHIFTER,
};

/// [`crate::kernels::expf::exp_lanes`] of eight lanes.
#[inline]
#[target_feature(enable = "avx2")]
fn exp8(x: __m256) -> __m256 {
    let keep = _mm256_cmp_ps::<_CMP_GE_OQ>(x, _mm256_set1_ps(EXP_LO));
    let x = _mm256_and_ps(_mm256_min_ps(x, _mm256_set1_ps(EXP_HI)), keep);
    let fx = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(
        x,
        _mm256_set1_ps(LOG2E),
    ));
    let r = _mm256_sub_ps(x, _mm256_mul_ps(fx, _mm256_set1_ps(LN2_HI)));
    let r = _mm256_sub_ps(r, _mm256_mul_ps(fx, _mm256_set1_ps(LN2_LO)));
    let r2 = _mm256_mul_ps(r, r);
    let mut y = _mm256_set1_ps(P0);
    for p in [P1, P2, P3, P4, P5] {
        y = _mm256_add_ps(_mm256_mul_ps(y, r), _mm256_set1_ps(p));
    }
    y = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(y, r2), r), _mm256_set1_ps(1.0));
    let n = _mm256_sub_epi32(
        _mm256_castps_si256(_mm256_add_ps(fx, _mm256_set1_ps(SHIFTER))),
        _mm256_set1_epi32(SHIFTER.to_bits() as i32),
    );
    let scale = _mm256_slli_epi32::<23>(_mm256_add_epi32(n, _mm256_set1_epi32(127)));
    _mm256_and_ps(_mm256_mul_ps(y, _mm256_castsi256_ps(scale)), keep)
}

/// Lane k of the result is `a[k] > b[k] ? a[k] : b[k]`, the portable body's select.
#[inline]
#[target_feature(enable = "avx2")]
fn select_greater(a: __m256, b: __m256) -> __m256 {
    _mm256_blendv_ps(b, a, _mm256_cmp_ps::<_CMP_GT_OQ>(a, b))
}

/// `halving_max` of the eight lanes.
#[inline]
#[target_feature(enable = "avx2")]
pub(super) fn hmax(v: __m256) -> f32 {
    let lo = _mm256_castps256_ps128(v);
    let hi = _mm256_extractf128_ps::<1>(v);
    let s = _mm_blendv_ps(lo, hi, _mm_cmpgt_ps(hi, lo));
    let t = _mm_movehl_ps(s, s);
    let s = _mm_blendv_ps(s, t, _mm_cmpgt_ps(t, s));
    let t = _mm_movehdup_ps(s);
    let s = _mm_blendv_ps(s, t, _mm_cmpgt_ps(t, s));
    _mm_cvtss_f32(s)
}

/// The portable `cell_prior` with AVX2 instructions.
///
/// # Safety
/// The CPU must support AVX2. (Slice lengths are checked: every candidate slice and
/// `logits` hold the same whole number of chunks, or the function returns NaN.)
#[target_feature(enable = "avx2")]
pub(super) unsafe fn cell_prior(
    [qx, qy]: [f32; 2],
    g: &PriorGeometry,
    gate: f32,
    c: &Candidates<'_>,
    logits: &mut [f32],
) -> (f32, f32) {
    let n = c.u.len();
    if !n.is_multiple_of(LANES)
        || [c.v.len(), c.bias.len(), c.log_depth.len()]
            .iter()
            .any(|&l| l != n)
        || logits.len() < n
    {
        return (f32::NAN, f32::NAN);
    }
    let (qx, qy) = (_mm256_set1_ps(qx), _mm256_set1_ps(qy));
    let (tc, tr) = (_mm256_set1_ps(g.token_cols), _mm256_set1_ps(g.token_rows));
    let k = _mm256_set1_ps(g.neg_inv_two_sigma2);
    let mut lane_max = _mm256_set1_ps(f32::NEG_INFINITY);
    for i in (0..n).step_by(LANES) {
        // SAFETY: i + LANES ≤ n, the length of every slice read and written (checked above).
        unsafe {
            let du = _mm256_mul_ps(_mm256_sub_ps(qx, _mm256_loadu_ps(c.u.as_ptr().add(i))), tc);
            let dv = _mm256_mul_ps(_mm256_sub_ps(qy, _mm256_loadu_ps(c.v.as_ptr().add(i))), tr);
            let d2 = _mm256_add_ps(_mm256_mul_ps(du, du), _mm256_mul_ps(dv, dv));
            let x = _mm256_add_ps(
                _mm256_mul_ps(d2, k),
                _mm256_loadu_ps(c.bias.as_ptr().add(i)),
            );
            lane_max = select_greater(x, lane_max);
            _mm256_storeu_ps(logits.as_mut_ptr().add(i), x);
        }
    }
    let max = hmax(lane_max);
    let near = (0.1 * max).exp();
    if gate == 0.0 {
        return (0.0, near);
    }
    let floor = _mm256_set1_ps(max - SKIP_BELOW_MAX);
    let (maxv, minus_inf) = (_mm256_set1_ps(max), _mm256_set1_ps(f32::NEG_INFINITY));
    let (mut sum, mut weighted) = (_mm256_setzero_ps(), _mm256_setzero_ps());
    for i in (0..n).step_by(LANES) {
        // SAFETY: as above.
        unsafe {
            let l = _mm256_loadu_ps(logits.as_ptr().add(i));
            let x = _mm256_blendv_ps(
                minus_inf,
                _mm256_sub_ps(l, maxv),
                _mm256_cmp_ps::<_CMP_GT_OQ>(l, floor),
            );
            let e = exp8(x);
            sum = _mm256_add_ps(sum, e);
            weighted = _mm256_add_ps(
                weighted,
                _mm256_mul_ps(e, _mm256_loadu_ps(c.log_depth.as_ptr().add(i))),
            );
        }
    }
    (hsum(weighted) / hsum(sum) * gate, near)
}
